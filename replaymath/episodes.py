"""Episode returns counted from rows as they arrive: a learner's ``mean_return_100`` from its
on-policy batches, or the replay server's from the chunks it stores (SAC, whose learner sees
only uniform draws). Pure bookkeeping over numpy rows, shared by both processes.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np


class EpisodeReturns:
    """Returns of the episodes that end in the rows seen, per (actor, episode id). Rows of an
    episode can arrive in several batches or chunks; an episode whose start was never seen
    (before a resume, or in a lost chunk) counts from its first row seen."""

    def __init__(self, window: int = 100, max_open: int = 4096) -> None:
        self.returns: deque[float] = deque(maxlen=window)
        self.total = 0
        self.max_open = max_open
        self._open: dict[str, float] = {}

    def add(
        self,
        actors: list[str],
        actor_index: np.ndarray,
        episode_id: np.ndarray,
        rewards: np.ndarray,
        done: np.ndarray,
    ) -> None:
        for a, e, r, d in zip(
            actor_index.tolist(), episode_id.tolist(), rewards.tolist(), done.tolist(), strict=True
        ):
            key = f"{actors[a]}/{e}"
            ret = self._open.pop(key, 0.0) + r
            if d:
                self.returns.append(ret)
                self.total += 1
            else:
                self._open[key] = ret  # re-inserted last: the dict stays oldest-first
        while len(self._open) > self.max_open:
            self._open.pop(next(iter(self._open)))

    def mean(self) -> float:
        return float(np.mean(self.returns)) if self.returns else float("nan")

    def state_dict(self) -> dict[str, Any]:
        return {"returns": list(self.returns), "total": self.total, "open": dict(self._open)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.returns.clear()
        self.returns.extend(float(x) for x in state["returns"])
        self.total = int(state["total"])
        self._open = {str(k): float(v) for k, v in state["open"].items()}
