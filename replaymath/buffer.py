"""The replay buffer R: a FIFO of whole on-policy batches, with a capacity in transitions.

It stores raw observations and the behaviour log-probs μ(a|s); everything derived from the
current policy (ρ, λ'-returns, V-trace targets) is recomputed over the whole buffer by
``replay.recompute``. Whole batches are kept so that a batch's age, and with it its λ_i, is
well defined.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class Batch:
    """N transitions, time-ordered within contiguous pieces.

    ``seg_end[t]`` marks rows whose successor is not row t+1 (episode end or piece end); the
    last row always is one. Inside a segment ``next_obs[t]`` equals ``obs[t+1]``.
    """

    obs: np.ndarray  # (N, obs_dim) float32, raw (not normalised)
    next_obs: np.ndarray  # (N, obs_dim) float32, the true next observation
    actions: np.ndarray  # (N, act_dim) float32, as sampled (before clipping to the env's box)
    rewards: np.ndarray  # (N,) float32
    terminated: np.ndarray  # (N,) bool: cuts the return, no bootstrap
    truncated: np.ndarray  # (N,) bool: time limit, bootstrapped with V(next_obs)
    seg_end: np.ndarray  # (N,) bool
    logp_mu: np.ndarray  # (N,) float32: log μ(a|s) of the policy version that acted
    policy_version: np.ndarray  # (N,) int64

    def __post_init__(self) -> None:
        n = self.rewards.shape[0]
        if n == 0:
            raise ValueError("a batch needs at least one transition")
        for f in fields(self):
            arr = getattr(self, f.name)
            if arr.shape[0] != n:
                raise ValueError(f"batch field {f.name} has {arr.shape[0]} rows, expected {n}")
        if not self.seg_end[-1]:
            raise ValueError("the last row of a batch must be a segment end")
        if not np.all(self.seg_end[self.terminated | self.truncated]):
            raise ValueError("every terminated or truncated row must be a segment end")

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @staticmethod
    def concatenate(batches: list[Batch]) -> Batch:
        """One batch of the rows of several, in order."""
        return Batch(
            **{f.name: np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(Batch)}
        )


class ReplayBuffer:
    """FIFO of whole batches; adding a batch evicts the oldest ones beyond ``capacity`` rows.

    The newest batch is always kept, even if it alone exceeds the capacity.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1 transition, got {capacity}")
        self.capacity = int(capacity)
        self._batches: deque[Batch] = deque()
        self._size = 0
        self._flat: Batch | None = None
        self._ages: np.ndarray | None = None

    def add(self, batch: Batch) -> None:
        self._batches.append(batch)
        self._size += len(batch)
        while self._size > self.capacity and len(self._batches) > 1:
            self._size -= len(self._batches.popleft())
        self._flat = None
        self._ages = None

    def __len__(self) -> int:
        return self._size

    @property
    def num_batches(self) -> int:
        return len(self._batches)

    def batches(self) -> list[Batch]:
        """Oldest first."""
        return list(self._batches)

    def flat(self) -> Batch:
        """All rows, oldest batch first, concatenated once per change."""
        if self._flat is None:
            if not self._batches:
                raise ValueError("the replay buffer is empty")
            self._flat = Batch.concatenate(list(self._batches))
        return self._flat

    def ages(self, every: int | None = None) -> np.ndarray:
        """Per row, the age of its batch: 0 for the newest, k-1 for the oldest of k; with
        ``every``, the transitions in the batches newer than its own, in units of ``every``."""
        if self._ages is None:
            k = len(self._batches)
            self._ages = np.concatenate(
                [np.full(len(b), k - 1 - i, dtype=np.int64) for i, b in enumerate(self._batches)]
            )
        if every is None:
            return self._ages
        sizes = np.array([len(b) for b in self._batches], dtype=np.float64)
        newer = np.concatenate([np.cumsum(sizes[::-1])[::-1][1:], [0.0]])  # per batch
        return np.repeat(newer, sizes.astype(np.int64)) / float(every)

    def clear(self) -> None:
        self._batches.clear()
        self._size = 0
        self._flat = None
        self._ages = None
