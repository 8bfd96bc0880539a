"""Running mean/std observation normaliser, part of the policy's state.

It lives inside the agent module as buffers, so it travels with every checkpoint and weights
message; the actor normalises with exactly the statistics the learner trained with.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class ObsNormalizer(nn.Module):
    """(x − mean) / sqrt(var + eps), clipped to ±clip; statistics merged batch by batch."""

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        super().__init__()
        self.clip = float(clip)
        self.eps = float(eps)
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        # float32 copies for the hot path, rebuilt whenever the statistics change.
        self.register_buffer("_shift", torch.zeros(dim), persistent=False)
        self.register_buffer("_scale", torch.ones(dim), persistent=False)

    def update(self, x: np.ndarray) -> None:
        """Merge a batch of raw observations (Chan et al. parallel variance)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.mean.shape[0])
        if x.shape[0] == 0:
            return
        b_mean = torch.from_numpy(x.mean(axis=0))
        b_var = torch.from_numpy(x.var(axis=0))
        b_n = float(x.shape[0])
        n = float(self.count)
        tot = n + b_n
        delta = b_mean - self.mean
        new_mean = self.mean + delta * (b_n / tot)
        m2 = self.var * n + b_var * b_n + delta.square() * (n * b_n / tot)
        self.mean.copy_(new_mean)
        self.var.copy_(m2 / tot)
        self.count.fill_(tot)
        self._refresh()

    def _refresh(self) -> None:
        self._shift.copy_(self.mean.float())
        self._scale.copy_((1.0 / torch.sqrt(self.var + self.eps)).float())

    def _load_from_state_dict(self, *args, **kwargs) -> None:  # type: ignore[override]
        super()._load_from_state_dict(*args, **kwargs)
        self._refresh()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.clamp((x - self._shift) * self._scale, -self.clip, self.clip)

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The statistics as plain arrays, for weights messages."""
        return {
            "mean": self.mean.numpy().copy(),
            "var": self.var.numpy().copy(),
            "count": np.array(float(self.count)),
        }

    def load_arrays(self, mean: np.ndarray, var: np.ndarray, count: float) -> None:
        """Adopt statistics received in a weights message."""
        with torch.no_grad():
            self.mean.copy_(torch.from_numpy(np.array(mean, dtype=np.float64)))
            self.var.copy_(torch.from_numpy(np.array(var, dtype=np.float64)))
            self.count.fill_(float(count))
        self._refresh()
