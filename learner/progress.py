"""The run folder's learning log, one format for the serial trainer and the learner process:
``progress.csv`` (one row per iteration) and TensorBoard events in ``tb/``.

The columns are fixed (``PROGRESS_FIELDS``), so `ppor plot`, `ppor experiment` and a user's
own tools read any run the same way; a value a run does not have is left empty.
"""

from __future__ import annotations

import csv
import math
from collections import deque
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

PROGRESS_FIELDS = [
    "iteration", "steps", "episodes", "mean_return_100", "success_rate_100",
    "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction",
    "explained_variance", "off_policy_loss", "off_value_loss", "off_approx_kl",
    "off_clip_fraction", "ess_frac_policy", "ess_frac_value", "off_epochs_run", "log_std",
    "lr", "reward_scale", "recompute_ms", "iteration_s", "steps_per_s", "wall_s",
]  # fmt: skip
SERVICE_FIELDS = [
    "version", "batch", "policy_lag", "policy_lag_mean", "rows_too_old", "on_policy_skipped",
]  # fmt: skip


class ProgressLog:
    """Appends iteration rows to ``progress.csv`` and TensorBoard; a new run starts the file
    afresh, a resumed one (``append``) continues it."""

    def __init__(self, out: Path, append: bool, extra_fields: list[str] | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.fields = PROGRESS_FIELDS + list(extra_fields or [])
        path = Path(out) / "progress.csv"
        new = not append or not path.exists()
        self._fh = open(path, "w" if new else "a", newline="")
        self._csv = csv.DictWriter(self._fh, fieldnames=self.fields, extrasaction="ignore")
        if new:
            self._csv.writeheader()
        self._tb = SummaryWriter(str(Path(out) / "tb"))

    def write(self, row: dict[str, Any]) -> None:
        self._csv.writerow({k: _fmt(row.get(k, float("nan"))) for k in self.fields})
        self._fh.flush()
        step = int(row["steps"])
        for k, v in row.items():
            if isinstance(v, (int, float)) and math.isfinite(v) and k != "steps":
                self._tb.add_scalar(k, v, step)

    def close(self) -> None:
        self._fh.close()
        self._tb.close()

    def __enter__(self) -> ProgressLog:
        return self

    def __exit__(self, *exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        self.close()


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v


class EpisodeReturns:
    """Returns of the episodes that end in the rows of on-policy batches, per (actor,
    episode id): what the learner process reports as ``mean_return_100``. Rows of an episode
    can arrive in several batches; an episode whose start was never seen (before a resume, or
    in a lost chunk) counts from its first row seen."""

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
