"""``ppor plot``: learning curves of any run folders, side by side in one figure.

Contract: every folder must hold a ``progress.csv`` with a ``steps`` column (``ppor train``,
the service learner and the SB3 peers all write one with the same column names). The first
panel is ``key`` (default ``mean_return_100``) against transitions, one line per run labelled
by its folder name (with its parent's name where two folders share one); a second panel
shows ``success_rate_100`` when any run has a finite value of it. The figure is drawn with
matplotlib's Agg backend, so it works without a display.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from ppor.errors import PporError
from ppor.experiments.runner import read_progress

SUCCESS_KEY = "success_rate_100"
LABELS = {
    "mean_return_100": "average return (last 100 episodes)",
    SUCCESS_KEY: "success rate (last 100 episodes)",
}


def load_curves(runs: list[Path], key: str) -> list[list[dict[str, float]]]:
    """Each run's progress rows; PporError for a folder without a usable progress.csv."""
    curves: list[list[dict[str, float]]] = []
    for run in runs:
        if not run.is_dir():
            raise PporError(f"no run folder {run}")
        if not (run / "progress.csv").is_file():
            raise PporError(f"{run} has no progress.csv (not a run folder, or nothing logged)")
        try:
            rows = read_progress(run)
        except (ValueError, OSError, UnicodeDecodeError) as exc:
            raise PporError(f"cannot read {run / 'progress.csv'}: {exc}") from None
        if not rows:
            raise PporError(f"{run / 'progress.csv'} has no rows yet")
        for need in ("steps", key):
            if need not in rows[0]:
                cols = ", ".join(k for k in rows[0] if k)
                raise PporError(f"{run / 'progress.csv'} has no column {need!r} (it has {cols})")
        curves.append(rows)
    return curves


def run_labels(runs: list[Path]) -> list[str]:
    """Folder names, made unique with the parent folder where two runs share a name."""
    paths = [Path(os.path.abspath(r)) for r in runs]  # normalise "..", keep symlink names
    names = [p.name or str(p) for p in paths]
    return [
        f"{p.parent.name}/{n}" if names.count(n) > 1 else n
        for p, n in zip(paths, names, strict=True)
    ]


def plot_curves(runs: list[Path], out: Path, key: str = "mean_return_100") -> list[str]:
    """Write the figure to ``out`` (format from its suffix); the panels' keys, in order."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not runs:
        raise PporError("name at least one run folder")
    suffix = out.suffix.lower().lstrip(".")
    if suffix not in FigureCanvasAgg.get_supported_filetypes():
        raise PporError(
            f"cannot write {out}: unknown image suffix {out.suffix or '(none)'!r} "
            "(use .png, .pdf or .svg)"
        )
    curves = load_curves(runs, key)
    keys = [key]
    if key != SUCCESS_KEY and any(
        math.isfinite(r.get(SUCCESS_KEY, math.nan)) for rows in curves for r in rows
    ):
        keys.append(SUCCESS_KEY)

    fig = Figure(figsize=(6.5 * len(keys), 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    labels = run_labels(runs)
    for ax, k in zip(axes, keys, strict=True):
        for i, (rows, label) in enumerate(zip(curves, labels, strict=True)):
            pts = [(r["steps"], r.get(k, math.nan)) for r in rows]
            pts = [(x, y) for x, y in pts if math.isfinite(x) and math.isfinite(y)]
            if pts:  # one colour per run in every panel; a lone point gets a marker
                xs, ys = zip(*pts, strict=True)
                marker = "o" if len(xs) == 1 else None
                ax.plot(xs, ys, label=label, lw=1.4, color=f"C{i % 10}", marker=marker)
        ax.set_xlabel("environment transitions")
        ax.set_ylabel(LABELS.get(k, k))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    return keys
