"""``ppor experiment --eval-episodes N``: every run's final policy on one fixed set of episodes.

A training curve's last point is the mean of the last 100 training episodes, whose goals
come from the env's seed: runs of different variants with the same seed meet the same goals
in the same order, and on UR5-sim one policy's episode returns spread by about 100, so "the
return at 150k" moves with the goals drawn (docs/results/replay-ratio-study.md, "The late
decline"). Here each run's final checkpoint plays the same N episodes (episode seeds
``seed .. seed+N-1``), stochastic and deterministic, and variants are compared episode by
episode against the reference: the difference of two policies on the same goals, with its
standard error.

Each run's result is kept in its folder (``final-eval-<episodes>-<seed>.json``), tied to
the checkpoint it read (size and mtime), so a repeated command evaluates only what changed.
SB3 peers keep no ppor checkpoint; they are listed as not evaluated.

Runs trained with ``--keep-every`` also kept their policy along the way. Then the same
episodes are played (stochastic, as in training) by the first policy kept at or after each
``--at`` step, and the report gives the transitions until the seeds' mean reaches each
``--levels`` return on those episodes: the training curve's reading without its two
blurs, the goals drawn and the 100-episode window (on UR5-sim 10k transitions, so the
curve at N is the policies of N - 10k to N). Kept in ``kept-eval-<episodes>-<seed>.json``,
each policy tied to its own file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ppor.errors import PporError
from ppor.finite_json import json_text

MODES = ("stochastic", "deterministic")


def _file_stamp(path: Path) -> dict | None:
    if not path.is_file():
        return None
    st = path.stat()
    return {"checkpoint_bytes": st.st_size, "checkpoint_mtime_ns": st.st_mtime_ns}


def _kept_returns(cache: Path, stamp: dict) -> dict[str, list[float]] | None:
    """A kept result of the same checkpoint; a missing, stale or unreadable file is None (it
    is only a cache: the run is evaluated again and the file rewritten)."""
    try:
        saved = json.loads(cache.read_text())
        returns = saved["returns"]
        ok = saved["stamp"] == stamp and all(isinstance(returns[m], list) for m in MODES)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return returns if ok else None


def evaluate_final(folder: Path, episodes: int, seed: int) -> dict[str, list[float]] | None:
    """The run's per-episode returns in each mode, or None where it has no ppor checkpoint."""
    from ppor.experiments.evaluate import evaluate

    stamp = _file_stamp(folder / "checkpoint.pt")
    if stamp is None:
        return None
    cache = folder / f"final-eval-{episodes}-{seed}.json"
    kept = _kept_returns(cache, stamp)
    if kept is not None:
        return kept
    returns = {
        mode: evaluate(folder, episodes, deterministic=mode == "deterministic", seed=seed).returns
        for mode in MODES
    }
    body = {"episodes": episodes, "seed": seed, "stamp": stamp, "returns": returns}
    cache.write_text(json_text(body) + "\n")
    return returns


def summarise_final(
    out: Path, variants: list[str], seeds: list[int], reference: str, episodes: int, seed: int
) -> dict:
    """Per variant and mode: each seed's mean over the episodes, their mean and std, and the
    per-episode difference from the reference on the same seed and episodes."""
    if episodes < 1:
        raise PporError(f"--eval-episodes must be >= 1, got {episodes}")
    got = {
        v: {s: evaluate_final(out / f"{v}-s{s}", episodes, seed) for s in seeds} for v in variants
    }
    table: dict = {"episodes": episodes, "seed": seed, "reference": reference, "variants": {}}
    ref_runs = got.get(reference, {})
    for v in variants:
        runs = {s: r for s, r in got[v].items() if r is not None}
        entry: dict = {"seeds": sorted(runs), "not_evaluated": sorted(set(seeds) - set(runs))}
        for mode in MODES:
            per_seed = [float(np.mean(runs[s][mode])) for s in sorted(runs)]
            diffs = [
                np.asarray(runs[s][mode]) - np.asarray(ref_runs[s][mode])
                for s in sorted(runs)
                if ref_runs.get(s) is not None
            ]
            d = np.concatenate(diffs) if diffs else np.array([])
            se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else math.nan
            entry[mode] = {
                "per_seed": per_seed,
                "mean": float(np.mean(per_seed)) if per_seed else math.nan,
                "std": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else math.nan,
                "vs_reference": float(d.mean()) if d.size else math.nan,
                "vs_reference_se": se,
                "pairs": int(d.size),
            }
        table["variants"][v] = entry
    return table


def _num(x: float, digits: int = 2) -> str:
    return "–" if not math.isfinite(x) else f"{x:.{digits}f}"


def final_markdown(table: dict) -> str:
    """The report's section: one row per variant."""
    ref = table["reference"]
    lines = [
        "",
        f"Final policies on {table['episodes']} fixed episodes (episode seeds {table['seed']}"
        f"..{table['seed'] + table['episodes'] - 1}, the same for every run); the difference "
        f"from {ref} is per episode on the same seed and episodes (± its standard error):",
        "",
        "| variant | stochastic, per seed | mean ± std | vs reference | deterministic mean ± std "
        "| vs reference |",
        "|---|---|---|---|---|---|",
    ]
    for v, e in table["variants"].items():
        if not e["seeds"]:
            lines.append(f"| {v} | not evaluated (no ppor checkpoint) | – | – | – | – |")
            continue
        sto, det = e["stochastic"], e["deterministic"]
        cells = [
            ", ".join(_num(x, 1) for x in sto["per_seed"]),
            f"{_num(sto['mean'])} ± {_num(sto['std'])}",
            f"{_num(sto['vs_reference'])} ± {_num(sto['vs_reference_se'])}",
            f"{_num(det['mean'])} ± {_num(det['std'])}",
            f"{_num(det['vs_reference'])} ± {_num(det['vs_reference_se'])}",
        ]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _kept_cache(cache: Path) -> dict:
    try:
        saved = json.loads(cache.read_text())
        return saved["policies"] if isinstance(saved["policies"], dict) else {}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def evaluate_kept(folder: Path, at: list[int], episodes: int, seed: int) -> dict[int, dict]:
    """Per ``at`` step that the run kept a policy for (the first at or after it): that
    policy's transitions and its stochastic per-episode returns. Empty where none was kept."""
    from ppor.experiments.evaluate import evaluate, kept_policy_at

    cache = folder / f"kept-eval-{episodes}-{seed}.json"
    kept = _kept_cache(cache)
    out: dict[int, dict] = {}
    changed = False
    for step in at:
        try:
            n, path = kept_policy_at(folder, step)
        except PporError:
            continue  # nothing kept that late (or at all): this step is not evaluated
        stamp, entry = _file_stamp(path), kept.get(str(n))
        if not (isinstance(entry, dict) and entry.get("stamp") == stamp
                and isinstance(entry.get("returns"), list)):  # fmt: skip
            res = evaluate(folder, episodes, seed=seed, policy_at=n)
            entry = kept[str(n)] = {"stamp": stamp, "returns": res.returns}
            changed = True
        out[step] = {"policy_steps": n, "returns": entry["returns"]}
    if changed:
        body = {"episodes": episodes, "seed": seed, "policies": kept}
        cache.write_text(json_text(body) + "\n")
    return out


def summarise_kept(
    out: Path, variants: list[str], seeds: list[int], at: list[int], levels: list[float],
    episodes: int, seed: int,
) -> dict:  # fmt: skip
    """Per variant: at each ``at`` step the seeds' mean on the fixed episodes (and each
    seed's, with the policy's own transitions), and per level the first ``at`` step where
    that mean reaches it, and each seed's first."""
    table: dict = {"episodes": episodes, "seed": seed, "at": at, "levels": levels,
                   "variants": {}}  # fmt: skip
    for v in variants:
        runs = {s: evaluate_kept(out / f"{v}-s{s}", at, episodes, seed) for s in seeds}
        runs = {s: r for s, r in runs.items() if r}
        if not runs:
            continue
        rows = []
        for step in at:
            per_seed = {s: float(np.mean(r[step]["returns"])) for s, r in runs.items()
                        if step in r}  # fmt: skip
            rows.append({
                "at": step,
                "per_seed": per_seed,
                "policy_steps": {s: r[step]["policy_steps"] for s, r in runs.items() if step in r},
                # the mean only where every seed has a policy: a partial mean is not the curve
                "mean": float(np.mean(list(per_seed.values())))
                if len(per_seed) == len(runs) else math.nan,
            })  # fmt: skip
        reach = {}
        for level in levels:
            curve = next((r["at"] for r in rows if r["mean"] >= level), math.nan)
            each = [next((r["at"] for r in rows if r["per_seed"].get(s, -math.inf) >= level),
                         math.nan) for s in sorted(runs)]  # fmt: skip
            reach[f"{level:g}"] = {"curve": curve, "per_seed": each}
        table["variants"][v] = {"seeds": sorted(runs), "rows": rows, "levels": reach}
    return table


def kept_markdown(table: dict) -> str:
    """The report's section: the fixed-episode curve and the transitions to each level."""
    if not table["variants"]:
        return ""
    at = table["at"]
    lines = [
        "",
        f"Kept policies (`--keep-every`) on {table['episodes']} fixed episodes (episode seeds "
        f"{table['seed']}..{table['seed'] + table['episodes'] - 1}, stochastic), the mean of "
        "the seeds; each step's policy is the first kept at or after it:",
        "",
        "| variant | " + " | ".join(f"{s / 1000:g}k" for s in at) + " |",
        "|---" * (len(at) + 1) + "|",
    ]
    for v, e in table["variants"].items():
        lines.append(f"| {v} | " + " | ".join(_num(r["mean"], 1) for r in e["rows"]) + " |")
    if table["levels"]:
        head = [f"to {level:g}" for level in table["levels"]]
        lines += ["", "Transitions until the seeds' mean on those episodes reaches a return "
                  "(each seed's in brackets):", "",
                  "| variant | " + " | ".join(head) + " |",
                  "|---" * (len(head) + 1) + "|"]  # fmt: skip
        for v, e in table["variants"].items():
            cells = []
            for level in table["levels"]:
                st = e["levels"][f"{level:g}"]
                each = ", ".join("–" if not math.isfinite(x) else f"{x / 1000:g}k"
                                 for x in st["per_seed"])  # fmt: skip
                first = st["curve"]
                curve = f"{first / 1000:g}k" if math.isfinite(first) else "not reached"
                cells.append(f"{curve} ({each})")
            lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
