"""CLI commands of the learning core: ``train``, ``bench recompute``, ``bench learner``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import typer

from ppor.errors import PporError
from ppor.learner.families import PRESET_NAMES, build_train_config, family_of, make_trainer
from ppor.learner.knobs import flag_of, with_train_knobs

PRESET_HELP = "hyper-parameter preset: " + ", ".join(PRESET_NAMES)


@with_train_knobs
def train(
    env: str | None = typer.Option(
        None, help="fetchreach, fetchreach-dense (default), ur5-sim or gym:<id>"
    ),
    variant: str | None = typer.Option(
        None, help="ppo (on-policy only), replay (Algorithm 2, default) or sac"
    ),
    steps: int | None = typer.Option(
        None, min=1, help="environment transitions to collect (default 150000)"
    ),
    seed: int | None = typer.Option(None, help="seed of networks, env and sampling (default 0)"),
    out: Path | None = typer.Option(None, help="run folder (default runs/ENV-VARIANT-sSEED)"),
    preset: str | None = typer.Option(None, help=PRESET_HELP),
    resume: bool = typer.Option(
        False, help="continue the run in --out; flags that differ from it are refused"
    ),
    threads: int = typer.Option(1, min=1, help="torch CPU threads"),
    quiet: bool = typer.Option(False, help="no progress bar"),
    keep_every: int | None = typer.Option(
        None,
        min=0,
        help="keep the policy in OUT/policies/ each time the run passes a multiple of N "
        "transitions, for ppor eval --policy-at (default 0: off)",
    ),
    knobs: dict | None = None,
) -> None:
    """Train in one process (serial mode, no Zenoh): PPO, PPO with Replay or SAC."""
    run_training(env, variant, steps, seed, out, preset, resume, threads, quiet, knobs, keep_every)


def run_training(
    env: str | None = None,
    variant: str | None = None,
    steps: int | None = None,
    seed: int | None = None,
    out: Path | None = None,
    preset: str | None = None,
    resume: bool = False,
    threads: int = 1,
    quiet: bool = False,
    knobs: dict | None = None,
    keep_every: int | None = None,
) -> tuple[Path, list[dict]]:
    """What ``ppor train`` does (and ``ppor.train`` from Python): the run folder and its
    progress rows. ``knobs``: the learner flags by name (``lr``, ``off_minibatches``, ...).
    ``keep_every`` is no hyper-parameter: a resumed run may start or stop keeping policies."""
    from ppor.learner.serial import RunSpec

    if keep_every is not None and keep_every < 0:
        raise PporError(f"--keep-every must be >= 0, got {keep_every}")
    if resume:
        if out is None:
            raise PporError("--resume needs --out: the run folder to continue")
        given = dict(env=env, variant=variant, seed=seed, preset=preset)
        spec = resumed_spec(Path(out), given, knobs or {}, steps)
        if keep_every is not None:
            spec = dataclasses.replace(spec, keep_every=keep_every)
    else:
        env = env or "fetchreach-dense"
        variant, name, cfg = build_train_config(env, variant, preset, knobs)
        seed = 0 if seed is None else seed
        out = Path(out) if out else Path("runs") / f"{env.replace(':', '_')}-{variant}-s{seed}"
        spec = RunSpec(env, steps or 150_000, seed, str(out), cfg, name, threads, keep_every or 0)
    trainer = make_trainer(spec, resume=resume)
    return Path(spec.out), _run_with_progress(trainer, quiet)


def resumed_spec(out: Path, given: dict, knobs: dict, steps: int | None):
    """The run saved in ``out``, moved there or not: its own settings, in this folder.

    A flag given on the command line must agree with what the run was started with: a run
    cannot change its env or hyper-parameters halfway. Only ``--steps`` may extend it.
    """
    from ppor.learner.families import run_spec_from_dict

    cfg_path = out / "config.json"
    if not cfg_path.is_file():
        raise PporError(f"nothing to resume in {out}: no config.json")
    try:
        saved = run_spec_from_dict(json.loads(cfg_path.read_text()))
    except (ValueError, KeyError, TypeError) as exc:
        raise PporError(f"{cfg_path} is not a ppor train config: {exc}") from None
    run_values = dict(env=saved.env, variant=saved.config.variant, seed=saved.seed)
    run_values["preset"] = saved.preset
    refuse_conflicts(out, run_values, {k: v for k, v in given.items() if v is not None})
    for saved_values, given_values in family_of(saved.config.variant).knob_conflicts(
        saved.config, knobs
    ):
        refuse_conflicts(out, saved_values, given_values)
    total = saved.total_steps if steps is None else steps
    return dataclasses.replace(saved, out=str(out), total_steps=total)


def refuse_conflicts(folder: Path, saved: dict, given: dict) -> None:
    """PporError naming the saved value of the first given flag that differs from it."""
    for key, value in given.items():
        old = saved.get(key)
        if isinstance(old, list):
            old = tuple(old)
        if value != old:
            flag = flag_of(key)
            raise PporError(
                f"{flag} {value!r} conflicts with the run in {folder}, which has {key}={old!r};"
                " drop the flag to continue that run, or start a new one with another --out"
            )


def _run_with_progress(trainer, quiet: bool) -> list[dict]:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    spec = trainer.spec
    console = Console(stderr=True)
    console.print(
        f"[bold]ppor train[/] env={spec.env} variant={spec.config.variant} preset={spec.preset} "
        f"seed={spec.seed} -> {spec.out}"
    )
    if quiet:
        rows = trainer.run()
    else:
        with Progress(
            TextColumn("[bold blue]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=console,
        ) as bar:
            task = bar.add_task(
                "steps", total=spec.total_steps, completed=trainer.collector.total_steps, info=""
            )

            def progress(steps: int, row: dict) -> None:
                info = f"return {row['mean_return_100']:.2f}"
                if row["success_rate_100"] == row["success_rate_100"]:
                    info += f"  success {row['success_rate_100']:.2f}"
                if "alpha" in row:
                    info += f"  alpha {row['alpha']:.4f}"
                else:
                    info += f"  kl {row.get('approx_kl', float('nan')):.4f}"
                bar.update(task, completed=steps, info=info)

            rows = trainer.run(progress)
    if rows:
        last = rows[-1]
        success = last["success_rate_100"]
        console.print(
            f"done: {last['steps']} steps, {last['episodes']} episodes, "
            f"mean return (last 100) {last['mean_return_100']:.3f}, "
            + (f"success {success:.3f}, " if success == success else "")
            + f"wall {last['wall_s']:.1f}s"
        )
    return rows


def register(app: typer.Typer) -> None:
    app.command(help="Train in one process (serial mode, no Zenoh): PPO, PPO with Replay or SAC.")(
        train
    )
