"""Summaries of an experiment folder: returns at given steps, transitions to a threshold,
and mean ± std learning curves."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from ppor.errors import PporError
from ppor.experiments.runner import read_progress
from ppor.finite_json import json_text


def value_at(rows: list[dict[str, float]], key: str, step: float) -> float:
    """The logged value at the first iteration that reached ``step`` transitions."""
    for r in rows:
        if r["steps"] >= step:
            return r[key]
    return float("nan")


def steps_to_reach(rows: list[dict[str, float]], key: str, threshold: float) -> float:
    for r in rows:
        if r[key] >= threshold:
            return r["steps"]
    return float("nan")


SUCCESS = 0.9  # success-rate threshold of the "transitions to succeed" column


def _reached(steps: list[float]) -> dict:
    return {
        "per_seed": steps,
        "mean_of_reached": _mean_std(steps)[0],
        "reached": sum(math.isfinite(x) for x in steps),
    }


def _mean_std(xs: list[float]) -> tuple[float, float, int]:
    a = np.array([x for x in xs if math.isfinite(x)])
    if a.size == 0:
        return float("nan"), float("nan"), 0
    return float(a.mean()), float(a.std()), int(a.size)


def mean_curve(runs: list[list[dict[str, float]]], key: str, grid: np.ndarray) -> np.ndarray:
    """The seeds' mean of ``key`` on ``grid`` (NaN where a seed has no data yet)."""
    curves = []
    for rows in runs:
        if not rows:
            continue
        x = np.array([r["steps"] for r in rows])
        y = np.array([r[key] for r in rows])
        curves.append(np.interp(grid, x, y, left=np.nan, right=np.nan))
    if not curves:
        return np.full(grid.shape, np.nan)
    with warnings.catch_warnings():  # grid points no seed has reached yet are NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.array(curves), 0)


def curve_steps_to(curve: np.ndarray, grid: np.ndarray, threshold: float) -> float:
    """First grid step where the mean curve reaches ``threshold`` (NaN: never)."""
    hit = np.flatnonzero(curve >= threshold)
    return float(grid[hit[0]]) if hit.size else float("nan")


def compute_cost(rows: list[dict[str, float]]) -> dict[str, float]:
    """What a run's learning cost, from its last row: gradient steps of the policy and of the
    value function per transition, and the learner's seconds per 1000 transitions (NaN for
    a run that does not log them, such as a peer run from before they were counted)."""
    nan = float("nan")
    if not rows:
        return {"policy_steps_per_transition": nan, "value_steps_per_transition": nan,
                "learn_s_per_1000": nan}  # fmt: skip
    last = rows[-1]
    n = max(last["steps"], 1.0)
    return {
        "policy_steps_per_transition": last.get("policy_steps", nan) / n,
        "value_steps_per_transition": last.get("value_steps", nan) / n,
        "learn_s_per_1000": 1000.0 * last.get("learn_s", nan) / n,
    }


def summarise(
    out: Path,
    variants: list[str],
    seeds: list[int],
    at: list[int],
    threshold: float | None,
    reference: str | None = None,
    steps: int | None = None,
    levels: list[float] | None = None,
) -> dict:
    """Returns at ``at``, and the transitions to the threshold: the return the reference
    variant (PPO-10 unless told) ends at, per seed and on the seeds' mean curve."""
    runs = {v: {s: read_progress(out / f"{v}-s{s}") for s in seeds} for v in variants}
    ref = reference or ("ppo10" if "ppo10" in variants else variants[0])
    if ref not in runs:
        raise PporError(f"reference variant {ref!r} is not among {', '.join(variants)}")
    if threshold is None:
        # The paper's comparison: the transitions each variant needs for the return that
        # the reference reaches at the end.
        finals = [rows[-1]["mean_return_100"] for rows in runs[ref].values() if rows]
        threshold = float(np.mean(finals)) if finals else float("nan")
    last = steps or max((r[-1]["steps"] for v in runs.values() for r in v.values() if r), default=1)
    grid = curve_grid(last)
    table: dict = {"threshold": threshold, "reference": ref, "levels": levels or [], "variants": {}}
    for v in variants:
        entry: dict = {"at": {}, "steps_to_threshold": {}}
        for step in at:
            ret = [value_at(r, "mean_return_100", step) for r in runs[v].values()]
            suc = [value_at(r, "success_rate_100", step) for r in runs[v].values()]
            m, sd, n = _mean_std(ret)
            ms, sds, _ = _mean_std(suc)
            entry["at"][str(step)] = {
                "return_mean": m, "return_std": sd, "success_mean": ms, "success_std": sds,
                "seeds": n, "per_seed": ret,
            }  # fmt: skip
        reach = [steps_to_reach(r, "mean_return_100", threshold) for r in runs[v].values()]
        entry["steps_to_threshold"] = _reached(reach)
        curve = mean_curve(list(runs[v].values()), "mean_return_100", grid)
        entry["curve_steps_to_threshold"] = curve_steps_to(curve, grid, threshold)
        succ = [steps_to_reach(r, "success_rate_100", SUCCESS) for r in runs[v].values()]
        if any(math.isfinite(x) for x in succ):
            entry["steps_to_success"] = _reached(succ)
        entry["levels"] = {
            f"{level:g}": {
                "curve": curve_steps_to(curve, grid, level),
                **_reached([steps_to_reach(r, "mean_return_100", level) for r in runs[v].values()]),
            }
            for level in levels or []
        }
        costs = [compute_cost(r) for r in runs[v].values() if r]
        entry["compute"] = {
            k: _mean_std([c[k] for c in costs])[0] for k in compute_cost([]) if costs
        }
        table["variants"][v] = entry
    ref_steps = table["variants"][ref]["curve_steps_to_threshold"]
    for e in table["variants"].values():
        e["speedup"] = ref_steps / e["curve_steps_to_threshold"]  # NaN when either never
    return table


def curve_grid(steps: int) -> np.ndarray:
    """The step grid of mean curves: 150 points from steps/150 to steps."""
    return np.linspace(0, steps, 151)[1:]


def markdown(table: dict, at: list[int]) -> str:
    """The results table; success columns only for tasks that report success."""
    entries = table["variants"]
    has_success = any(
        math.isfinite(e["at"][str(s)]["success_mean"]) for e in entries.values() for s in at
    )
    head = [f"return @ {s // 1000}k" for s in at]
    if has_success:
        head += [f"success @ {s // 1000}k" for s in at]
    ref = table.get("reference", "")
    head.append(f"steps to return {table['threshold']:.3g} (per seed)")
    head.append("mean curve reaches it at")
    head.append(f"speed-up over {ref}")
    if has_success:
        head.append(f"steps to success {SUCCESS}")
    lines = ["| variant | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    for v, e in entries.items():
        cells = [_cell(e["at"][str(s)], "return") for s in at]
        if has_success:
            cells += [_cell(e["at"][str(s)], "success") for s in at]
        cells.append(_reach_cell(e.get("steps_to_threshold")))
        cs = e.get("curve_steps_to_threshold", float("nan"))
        cells.append(f"{cs / 1000:.0f}k" if math.isfinite(cs) else "not reached")
        sp = e.get("speedup", float("nan"))
        cells.append(f"{sp:.2f}×" if math.isfinite(sp) else "n/a")
        if has_success:
            cells.append(_reach_cell(e.get("steps_to_success")))
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n" + _levels_markdown(table) + _compute_markdown(table)


def _levels_markdown(table: dict) -> str:
    """Transitions until the seeds' mean curve reaches each level (per seed in brackets)."""
    levels = table.get("levels") or []
    if not levels:
        return ""
    head = [f"to {level:g}" for level in levels]
    lines = ["", "Transitions until the mean curve reaches a return (mean of the seeds that "
             "reached it, and how many did):", "",
             "| variant | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]  # fmt: skip
    for v, e in table["variants"].items():
        cells = []
        for level in levels:
            st = e["levels"][f"{level:g}"]
            curve = f"{st['curve'] / 1000:.0f}k" if math.isfinite(st["curve"]) else "not reached"
            cells.append(f"{curve} ({_reach_cell(st)})")
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _compute_markdown(table: dict) -> str:
    """What each variant's learning cost per transition (means over seeds)."""
    lines = ["", "| variant | policy steps / transition | value steps / transition | "
             "learner s / 1000 transitions |", "|---|---|---|---|"]  # fmt: skip
    for v, e in table["variants"].items():
        c = e.get("compute") or {}
        vals = [c.get(k, float("nan")) for k in compute_cost([])]
        cells = [f"{x:.2f}" if math.isfinite(x) else "n/a" for x in vals]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _cell(at: dict, key: str) -> str:
    """mean ± std over the seeds that reached this step; "(k/n)" when not all did."""
    m, sd = at[f"{key}_mean"], at[f"{key}_std"]
    if not math.isfinite(m):
        return "n/a"
    n, total = at["seeds"], len(at["per_seed"])
    return f"{m:.2f} ± {sd:.2f}" + (f" ({n}/{total})" if n < total else "")


def _reach_cell(st: dict | None) -> str:
    if st is None:
        return "n/a"
    n = len(st["per_seed"])
    if not st["reached"]:
        return f"not reached (0/{n})"
    return f"{st['mean_of_reached'] / 1000:.0f}k ({st['reached']}/{n} seeds)"


def _keys(out: Path, variants: list[str], seeds: list[int]) -> list[tuple[str, str]]:
    keys = [("mean_return_100", "average return (last 100 episodes)")]
    for v in variants:
        sample = read_progress(out / f"{v}-s{seeds[0]}")
        if sample:
            if any(math.isfinite(r["success_rate_100"]) for r in sample):
                keys.append(("success_rate_100", "success rate (last 100 episodes)"))
            break
    return keys


def plot(out: Path, variants: list[str], seeds: list[int], steps: int, path: Path) -> None:
    """Mean ± std over seeds of the 100-episode average return (and success, if any)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = _keys(out, variants, seeds)
    fig, axes = plt.subplots(1, len(keys), figsize=(6.5 * len(keys), 4.2), squeeze=False)
    grid = curve_grid(steps)
    for ax, (key, label) in zip(axes[0], keys, strict=True):
        for v in variants:
            runs = [read_progress(out / f"{v}-s{s}") for s in seeds]
            runs = [r for r in runs if r]
            if not runs:
                continue
            m = mean_curve(runs, key, grid)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                sd = np.nanstd([mean_curve([r], key, grid) for r in runs], 0)
            ax.plot(grid, m, label=f"{v} ({len(runs)} seeds)")
            ax.fill_between(grid, m - sd, m + sd, alpha=0.2)
        ax.set_xlabel("environment transitions")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_runs(out: Path, variants: list[str], seeds: list[int], steps: int, path: Path) -> None:
    """Every seed's return curve, one panel per variant (the paper's Fig. 7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(variants))
    nrows = math.ceil(len(variants) / cols)
    fig, axes = plt.subplots(
        nrows, cols, figsize=(5.0 * cols, 3.4 * nrows), squeeze=False, sharex=True, sharey=True
    )
    for ax, v in zip(axes.flat, variants, strict=False):
        for s in seeds:
            rows = read_progress(out / f"{v}-s{s}")
            if rows:
                ax.plot([r["steps"] for r in rows], [r["mean_return_100"] for r in rows],
                        label=f"seed {s}", lw=1.2)  # fmt: skip
        ax.set_title(v, fontsize=10)
        ax.set_xlim(0, steps)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    for ax in axes.flat[len(variants) :]:
        ax.set_visible(False)
    fig.supxlabel("environment transitions")
    fig.supylabel("average return (last 100 episodes)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(
    out: Path, variants: list[str], seeds: list[int], steps: int, at: list[int],
    threshold: float | None, reference: str | None = None, levels: list[float] | None = None,
    eval_episodes: int = 0, eval_seed: int = 5000,
) -> tuple[dict, str]:  # fmt: skip
    """results.json, results.md and the two plots; with ``eval_episodes``, also every run's
    final policy on that many fixed episodes, and its kept policies at the ``at`` steps
    (experiments/final_eval.py)."""
    table = summarise(out, variants, seeds, at, threshold, reference, steps, levels)
    md = markdown(table, at)
    if eval_episodes:
        from ppor.experiments.final_eval import (
            final_markdown,
            kept_markdown,
            summarise_final,
            summarise_kept,
        )

        final = summarise_final(out, variants, seeds, table["reference"], eval_episodes, eval_seed)
        table["final_eval"] = final
        md += final_markdown(final)
        kept = summarise_kept(out, variants, seeds, at, levels or [], eval_episodes, eval_seed)
        if kept["variants"]:
            table["kept_eval"] = kept
            md += kept_markdown(kept)
    (out / "results.json").write_text(json_text(table) + "\n")
    (out / "results.md").write_text(md)
    plot(out, variants, seeds, steps, out / "curves.png")
    plot_runs(out, variants, seeds, steps, out / "runs.png")
    return table, md
