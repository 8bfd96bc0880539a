"""``ppor experiment``: run the paper's comparison and write its curves and tables;
``ppor eval``: evaluate (and film) a run's policy; ``ppor plot``: curves of any runs."""

from __future__ import annotations

from pathlib import Path

import typer

from ppor.errors import PporError


def _ints(text: str, what: str) -> list[int]:
    try:
        return [int(float(x)) for x in text.split(",") if x.strip()]
    except ValueError:
        raise PporError(f"{what} must be a comma-separated list of numbers, got {text!r}") from None


def experiment(
    env: str = typer.Option("fetchreach-dense", help="env of every run"),
    variants: str = typer.Option(
        "ppo10,ppo30,replay",
        help="comma list of ppo10, ppo30, replay, sac, sb3-ppo, sb3-sac, or LABEL=BASE FLAGS "
        "(extra train flags)",
    ),
    seeds: str = typer.Option("0,1,2", help="comma list of seeds"),
    steps: int = typer.Option(150_000, min=1, help="transitions per run"),
    out: Path = typer.Option(Path("runs/experiment"), help="experiment folder"),
    jobs: int = typer.Option(2, min=1, help="runs in parallel (one core each)"),
    at: str = typer.Option("", help="report returns at these steps (default: thirds of --steps)"),
    threshold: float | None = typer.Option(
        None, help="return threshold (default: the reference variant's final mean)"
    ),
    reference: str | None = typer.Option(
        None, help="variant whose final return is the threshold (default ppo10, or the first)"
    ),
    report_only: bool = typer.Option(False, help="only summarise runs already in --out"),
    levels: str = typer.Option(
        "", help="also report the transitions to each of these returns, e.g. 250,300"
    ),
    eval_episodes: int = typer.Option(
        0, min=0, help="also play every run's final policy on N fixed episodes (0: off)"
    ),
    eval_seed: int = typer.Option(5000, help="seed of the first fixed episode (then +1, ...)"),
    keep_every: int = typer.Option(
        0,
        min=0,
        help="ppor runs keep their policy every N transitions; with --eval-episodes, the "
        "policies at --at play the fixed episodes too (0: off)",
    ),
) -> None:
    """Run PPO-10, PPO-30 and PPO-replay for several seeds; write curves.png and results.md."""
    from ppor.experiments.report import write_report
    from ppor.experiments.runner import parse_variants, run_all

    specs = parse_variants(variants)
    vs = [v.label for v in specs]
    ss = _ints(seeds, "--seeds")
    at_steps = _ints(at, "--at") if at else [steps // 3, 2 * steps // 3, steps]
    if report_only:
        if not out.is_dir():
            raise PporError(f"nothing to report: {out} does not exist")
        found = [v.label for v in specs for s in ss if (out / f"{v.label}-s{s}").is_dir()]
        if not found:
            raise PporError(f"nothing to report: no run of {', '.join(vs)} in {out}")
    else:
        out.mkdir(parents=True, exist_ok=True)
        run_all(env, specs, ss, steps, out, jobs, keep_every)
    try:
        level_list = [float(x) for x in levels.split(",") if x.strip()]
    except ValueError:
        raise PporError(f"--levels takes returns like 250,300, got {levels!r}") from None
    _, md = write_report(
        out, vs, ss, steps, at_steps, threshold, reference, level_list, eval_episodes, eval_seed
    )
    print(md)
    print(f"curves: {out / 'curves.png'}  table: {out / 'results.md'}")


def eval_(
    run: Path = typer.Argument(..., help="run folder (ppor train --out, or a service run dir)"),
    episodes: int = typer.Option(10, min=1, help="episodes to run"),
    deterministic: bool = typer.Option(
        False, "--deterministic", help="act with the policy's mean action"
    ),
    seed: int = typer.Option(0, help="seed of the first episode (then seed+1, ...)"),
    video: Path | None = typer.Option(None, help="write the episodes to FILE.gif or FILE.mp4"),
    width: int = typer.Option(320, min=16, help="video frame width (pixels)"),
    height: int = typer.Option(240, min=16, help="video frame height (pixels)"),
    max_steps: int | None = typer.Option(None, min=1, help="cut each episode after N steps"),
    json_out: bool = typer.Option(False, "--json", help="print one JSON line instead"),
    policy_at: int | None = typer.Option(
        None, min=0, help="the policy the run kept at N transitions (ppor train --keep-every)"
    ),
) -> None:
    """Run a trained policy for some episodes: mean return, success rate, optional video."""
    from ppor.experiments.evaluate import ensure_offscreen_gl

    ensure_offscreen_gl()  # before anything imports mujoco
    from ppor.experiments.evaluate import evaluate
    from ppor.finite_json import json_line

    res = evaluate(run, episodes, deterministic, seed, video, width, height, max_steps, policy_at)
    print(json_line(res.to_dict()) if json_out else res.summary())


def plot(
    runs: list[Path] = typer.Argument(..., help="run folders holding a progress.csv"),
    out: Path = typer.Option(..., help="image file to write (.png, .pdf, .svg)"),
    key: str = typer.Option("mean_return_100", help="progress.csv column of the first panel"),
) -> None:
    """Learning curves of one or more runs in one figure (success rate in a second panel)."""
    from ppor.experiments.plots import plot_curves

    keys = plot_curves(runs, out, key)
    print(f"plot: {out} ({len(runs)} run{'s' if len(runs) != 1 else ''}: {', '.join(keys)})")


def register(app: typer.Typer) -> None:
    app.command(help="Run the paper's comparison for several seeds: curves and tables.")(experiment)
    app.command(
        "eval", help="Evaluate a run's policy: mean return, success, optional video (gif/mp4)."
    )(eval_)
    app.command(help="Learning curves of any run folders (progress.csv) in one figure.")(plot)
