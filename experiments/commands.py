"""``ppor experiment``: run the paper's comparison and write its curves and tables."""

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
        help="comma list of ppo10, ppo30, replay, or LABEL=BASE FLAGS (extra train flags)",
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
        run_all(env, specs, ss, steps, out, jobs)
    _, md = write_report(out, vs, ss, steps, at_steps, threshold, reference)
    print(md)
    print(f"curves: {out / 'curves.png'}  table: {out / 'results.md'}")


def register(app: typer.Typer) -> None:
    app.command(help="Run the paper's comparison for several seeds: curves and tables.")(experiment)
