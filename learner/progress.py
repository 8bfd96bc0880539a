"""The run folder's learning log, one format for the serial trainer and the learner process:
``progress.csv`` (one row per iteration) and TensorBoard events in ``tb/``.

The columns are fixed (``PROGRESS_FIELDS``), so `ppor plot`, `ppor experiment` and a user's
own tools read any run the same way; a value a run does not have is left empty.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from types import TracebackType
from typing import Any

PROGRESS_FIELDS = [
    "iteration", "steps", "episodes", "mean_return_100", "success_rate_100",
    "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction",
    "explained_variance", "off_policy_loss", "off_value_loss", "off_approx_kl",
    "off_clip_fraction", "ess_frac_policy", "ess_frac_value", "off_epochs_run", "log_std",
    "lr", "reward_scale", "recompute_ms", "iteration_s", "steps_per_s", "wall_s",
    "policy_steps", "value_steps", "learn_s", "tv", "off_tv", "lr_multiplier",
]  # fmt: skip
# What learning cost, cumulative over the run: gradient steps of the policy (actor) and of the
# value function (critics), and the learner's own seconds, collection left out.
COMPUTE_FIELDS = ("policy_steps", "value_steps", "learn_s")
# batch_digest: OnPolicyBatch.rows_digest of the batch learnt from; opt_steps: Adam's steps
# of the policy group after the iteration (both for bench chaos's audit of a resume)
SERVICE_FIELDS = [
    "version", "batch", "policy_lag", "policy_lag_mean", "rows_too_old", "on_policy_skipped",
    "batch_digest", "opt_steps",
]  # fmt: skip


class ProgressLog:
    """Appends iteration rows to ``progress.csv`` and TensorBoard; a new run starts the file
    afresh, a resumed one (``append``) continues it."""

    def __init__(self, out: Path, append: bool, extra_fields: list[str] | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.fields = PROGRESS_FIELDS + list(extra_fields or [])
        path = Path(out) / "progress.csv"
        new = not append or not path.exists()
        if not new:
            _widen(path, self.fields)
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


def _widen(path: Path, fields: list[str]) -> None:
    """Give a resumed run's file, written before a column was added, today's header (its
    rows keep their values; the new columns are empty in them)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
        fh.seek(0)
        header = next(csv.reader(fh), [])
    if header == fields:
        return
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v
