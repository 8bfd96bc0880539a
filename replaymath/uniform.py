"""A uniform FIFO replay of single transitions: the buffer of off-policy learners (SAC).

Contract: storage is preallocated numpy arrays of ``capacity`` rows, written in place; once
full, the oldest transition is overwritten first. ``sample`` draws row indices uniformly with
replacement over the stored rows (SB3's ``ReplayBuffer.sample``). Only ``terminated`` is kept
as the done flag: a time-limit truncation stores the true next observation and is
bootstrapped like any other step, as everywhere in ppor. Actions are stored in the policy's
own space (for SAC the squashed [-1, 1]), not the env's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FIELDS = ("obs", "next_obs", "actions", "rewards", "terminated")


@dataclass(frozen=True)
class TransitionBatch:
    """Rows of transitions: obs (n, d_obs), next_obs, actions (n, d_act), rewards (n,),
    terminated (n,) as float32 0/1 (the factor that cuts the bootstrap)."""

    obs: np.ndarray
    next_obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray


class UniformReplay:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        if capacity < 1:
            raise ValueError("replay capacity must be >= 1")
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.pos = 0  # the next row to write
        self.size = 0
        self.added = 0  # transitions ever added

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Append n transitions (arrays with a leading dimension n), overwriting the oldest."""
        n = len(rewards)
        if n > self.capacity:  # only the newest capacity rows survive
            cut = n - self.capacity
            self.added += cut
            obs, next_obs, actions = obs[cut:], next_obs[cut:], actions[cut:]
            rewards, terminated = rewards[cut:], terminated[cut:]
            n = self.capacity
        rows = (self.pos + np.arange(n)) % self.capacity
        self.obs[rows] = obs
        self.next_obs[rows] = next_obs
        self.actions[rows] = actions
        self.rewards[rows] = rewards
        self.terminated[rows] = terminated
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)
        self.added += n

    def rows(self, idx: np.ndarray) -> TransitionBatch:
        return TransitionBatch(*(getattr(self, f)[idx] for f in FIELDS))

    def sample(self, n: int, rng: np.random.Generator) -> TransitionBatch:
        """n transitions drawn uniformly, with replacement, from the stored rows."""
        if self.size == 0:
            raise ValueError("cannot sample an empty replay")
        return self.rows(rng.integers(0, self.size, n))

    def state_dict(self) -> dict:
        """The stored rows only (not the empty tail of the preallocation), and the cursor."""
        return {
            **{f: getattr(self, f)[: self.size].copy() for f in FIELDS},
            "pos": self.pos,
            "size": self.size,
            "added": self.added,
            "capacity": self.capacity,
        }

    def load_state_dict(self, state: dict) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"replay capacity {self.capacity} differs from the saved {int(state['capacity'])}"
            )
        size = int(state["size"])
        for f in FIELDS:
            getattr(self, f)[:size] = np.asarray(state[f])
        self.pos, self.size, self.added = int(state["pos"]), size, int(state["added"])
