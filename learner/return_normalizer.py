"""Reward scaling by the running std of the discounted return (baselines' VecNormalize)."""

from __future__ import annotations

import numpy as np

from ppor.replaymath.returns import discounted_returns


class ReturnNormalizer:
    """Running variance of the discounted return; rewards are divided by its std.

    VecNormalize's reward scaling, kept in the learner: the replay buffer holds raw rewards,
    and every recompute scales the whole buffer by the current factor, so old and new
    batches are in the same units as the value function.
    """

    def __init__(self, gamma: float, eps: float = 1e-8) -> None:
        self.gamma = float(gamma)
        self.eps = float(eps)
        self.mean = 0.0
        self.var = 1.0
        self.count = 1e-4

    def update(self, rewards: np.ndarray, seg_end: np.ndarray) -> None:
        """Merge the discounted returns of one batch (Chan et al. parallel variance)."""
        g = discounted_returns(rewards, seg_end, self.gamma)
        if g.size == 0:
            return
        b_mean, b_var, b_n = float(g.mean()), float(g.var()), float(g.size)
        tot = self.count + b_n
        delta = b_mean - self.mean
        m2 = self.var * self.count + b_var * b_n + delta * delta * self.count * b_n / tot
        self.mean += delta * b_n / tot
        self.var = m2 / tot
        self.count = tot

    @property
    def scale(self) -> float:
        """The factor rewards are multiplied by."""
        return float(1.0 / np.sqrt(self.var + self.eps))

    def state_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict[str, float]) -> None:
        self.mean = float(state["mean"])
        self.var = float(state["var"])
        self.count = float(state["count"])
