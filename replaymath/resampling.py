"""Importance resampling (Schlegel et al. 2019): draw buffer rows with probability ∝ weight.

Resampling by π/μ makes the drawn rows follow π without per-sample importance weights in the
loss, so the update's variance stays that of on-policy data. Weights are given in log space so
that trajectory ratios (long products) stay finite.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def effective_sample_size(weights: np.ndarray) -> float:
    """ESS = (Σw)² / Σw², between 1 and N; N when all weights are equal."""
    w = np.asarray(weights, dtype=np.float64)
    s2 = float(np.dot(w, w))
    if s2 == 0.0:
        return 0.0
    s = float(w.sum())
    return s * s / s2


@dataclass(frozen=True)
class WeightStats:
    """What one resampling distribution looks like: reported with every draw."""

    ess: float
    ess_fraction: float
    mean_weight: float


class ImportanceSampler:
    """Draws indices with probability proportional to exp(log_weights), in O(m log N)."""

    def __init__(self, log_weights: np.ndarray) -> None:
        lw = np.asarray(log_weights, dtype=np.float64)
        if lw.ndim != 1 or lw.size == 0:
            raise ValueError("log_weights must be a non-empty 1-D array")
        if np.isnan(lw).any() or np.isposinf(lw).any():
            raise ValueError("log_weights must not contain NaN or +inf")
        shift = float(lw.max())
        if not np.isfinite(shift):
            raise ValueError("all importance weights are zero")
        w = np.exp(lw - shift)
        self._cdf = np.cumsum(w)
        n = w.size
        ess = effective_sample_size(w)
        # Mean of the unshifted weights, for BC-IR; exp(shift) may overflow for wild ratios.
        mean_w = float(np.exp(min(shift + np.log(w.mean()), 700.0)))
        self.stats = WeightStats(ess=ess, ess_fraction=ess / n, mean_weight=mean_w)
        self.size = n

    def draw(self, m: int, rng: np.random.Generator) -> np.ndarray:
        """m indices drawn with replacement."""
        u = rng.random(m) * self._cdf[-1]
        idx = np.searchsorted(self._cdf, u, side="right")
        return np.minimum(idx, self.size - 1)

    def probabilities(self) -> np.ndarray:
        """The normalised draw probabilities (for tests and diagnostics)."""
        p = np.diff(self._cdf, prepend=0.0)
        return p / self._cdf[-1]
