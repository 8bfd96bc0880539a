"""``ppor experiment``: the paper's comparison for several seeds, with curves and tables.

Each (variant, seed) is one ``ppor train`` subprocess in its own run folder, so a finished
run is skipped and an interrupted one resumed when the command is repeated.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ppor.errors import PporError
from ppor.experiments.peers import PEERS, require_sb3
from ppor.learner.presets import preset_family

# Base variant -> the preset of each env family ("fetch-" or "ur5-" + this).
VARIANT_PRESETS = {
    "ppo10": "ppo10",
    "ppo30": "ppo30",
    "ppo9": "ppo9",
    "replay": "replay",
    "replay-literal": "replay-literal",
    "replay-b800-tv": "replay-b800-tv",  # the replay-ratio study's frozen preset
    "replay-b800-tv-g97": "replay-b800-tv-g97",  # and its second candidate, gamma 0.97
    "sac": "sac",  # ppor's SAC (ur5-sac, fetch-sac), beside the sb3-sac peer
}
BASES = (*VARIANT_PRESETS, *PEERS)


@dataclass(frozen=True)
class VariantSpec:
    """``label`` names the curve; ``base`` is one of BASES; ``extra`` are more ``ppor train``
    flags (e.g. ``replay-kl=replay --off-target-kl 0.05``)."""

    label: str
    base: str
    extra: tuple[str, ...] = ()


def parse_variants(text: str) -> list[VariantSpec]:
    """``LABEL=BASE FLAGS`` or ``BASE``, comma-separated. A piece that starts with a digit
    and names no label continues the flag value before it (``--vf-hidden 256,256``)."""
    tokens: list[str] = []
    for token in (t.strip() for t in text.split(",")):
        if not token:
            continue
        if tokens and "=" not in token and token[0].isdigit() and " " in tokens[-1]:
            tokens[-1] += "," + token
        else:
            tokens.append(token)
    out = []
    for token in tokens:
        label, _, rest = token.partition("=")
        words = rest.split() if rest else [label]
        out.append(VariantSpec(label.strip(), words[0], tuple(words[1:])))
    return out


@dataclass(frozen=True)
class RunPlan:
    variant: VariantSpec
    seed: int
    folder: Path

    @property
    def algo(self) -> str:
        """The ``ppor train --variant`` of this run's base."""
        if self.variant.base == "sac":
            return "sac"
        return "replay" if self.variant.base.startswith("replay") else "ppo"


def preset_for(env: str, variant: str) -> str:
    if variant not in VARIANT_PRESETS:
        raise PporError(f"unknown experiment variant {variant!r} (choose from {', '.join(BASES)})")
    return f"{preset_family(env)}-{VARIANT_PRESETS[variant]}"


def check_variant(env: str, v: VariantSpec) -> None:
    """Refuse an unknown base, a peer without SB3, or flags a peer cannot take."""
    if v.base in PEERS:
        require_sb3(v.base)
        if v.extra:
            raise PporError(f"variant {v.label}: {v.base} runs SB3's defaults and takes no flags")
    else:
        preset_for(env, v.base)


def read_progress(folder: Path) -> list[dict[str, float]]:
    path = folder / "progress.csv"
    if not path.exists():
        return []
    with open(path) as fh:
        return [
            {k: float(v) if v not in ("", None) else float("nan") for k, v in row.items()}
            for row in csv.DictReader(fh)
        ]


def _peer_command(plan: RunPlan, env: str, steps: int) -> list[str]:
    """A peer starts again from scratch: SB3 runs have no checkpoint to resume from."""
    (plan.folder / "progress.csv").unlink(missing_ok=True)
    from ppor.learner.presets import get_preset

    log_every = min(get_preset(preset_for(env, "ppo10")).batch_size, steps)
    algo = PEERS[plan.variant.base]
    return [
        sys.executable, "-m", "ppor.experiments.peers", algo, env, str(steps), str(plan.seed),
        str(plan.folder), str(log_every),
    ]  # fmt: skip


def run_one(plan: RunPlan, env: str, steps: int, log_dir: Path, keep_every: int = 0) -> int:
    """Run (or resume, or skip) one training run; returns its exit code. ``keep_every``:
    ``ppor train --keep-every`` (peers keep no policies)."""
    rows = read_progress(plan.folder)
    if rows and rows[-1]["steps"] >= steps:
        return 0
    if plan.variant.base in PEERS:
        return _run_logged(_peer_command(plan, env, steps), plan, log_dir)
    cmd = [
        sys.executable, "-m", "ppor.cli", "train", "--env", env, "--variant", plan.algo,
        "--preset", preset_for(env, plan.variant.base), "--steps", str(steps),
        "--seed", str(plan.seed), "--out", str(plan.folder), "--quiet", *plan.variant.extra,
    ]  # fmt: skip
    if keep_every:
        cmd += ["--keep-every", str(keep_every)]
    if (plan.folder / "checkpoint.pt").exists():
        cmd.append("--resume")
    return _run_logged(cmd, plan, log_dir)


def _run_logged(cmd: list[str], plan: RunPlan, log_dir: Path) -> int:
    log_dir.mkdir(parents=True, exist_ok=True)
    with open(log_dir / f"{plan.variant.label}-s{plan.seed}.log", "a") as log:
        env_vars = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env_vars).returncode


def run_all(
    env: str, variants: list[VariantSpec], seeds: list[int], steps: int, out: Path, jobs: int,
    keep_every: int = 0,
) -> list[RunPlan]:  # fmt: skip
    plans = [RunPlan(v, s, out / f"{v.label}-s{s}") for v in variants for s in seeds]
    for v in variants:
        check_variant(env, v)  # refuse bad names before starting anything
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        codes = list(pool.map(lambda p: run_one(p, env, steps, out / "logs", keep_every), plans))
    failed = [f"{p.variant.label}-s{p.seed}" for p, c in zip(plans, codes, strict=True) if c]
    if failed:
        raise PporError(f"runs failed: {', '.join(failed)} (see {out / 'logs'})")
    return plans
