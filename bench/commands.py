"""``ppor bench ...``: every benchmark registers here, so no process package imports one."""

from __future__ import annotations

import json

import typer


def bench_env(
    env: str = typer.Option("ur5-sim", "--env", help="Environment to time: ur5-sim."),
    mode: str = typer.Option("fast", "--mode", help="fast (steps/s) or realtime (jitter)."),
    cycles: int | None = typer.Option(
        None, "--cycles", help="Env steps to time (default 20000 fast, 1000 realtime)."
    ),
    load: bool = typer.Option(
        False, "--load", help="Spin a busy process on another core during the run."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the env and the random actions."),
    rt_priority: int = typer.Option(
        10, "--rt-priority", help="SCHED_FIFO priority of the paced loop (0: off)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON line."),
) -> None:
    """Time the simulated UR5 reacher: steps/s and reset cost, or realtime jitter."""
    from ppor.bench.env import render_table, run_env_bench

    result = run_env_bench(env, mode, cycles, load=load, seed=seed, rt_priority=rt_priority)
    if as_json:
        print(json.dumps(result))
        return
    from rich.console import Console

    Console().print(render_table(result))


def bench_ur5_link(
    ticks: int = typer.Option(10_000, "--ticks", help="Controller ticks (8 ms) to measure."),
    firmware: float = typer.Option(3.5, "--firmware", help="Emulated controller firmware."),
    in_process: bool = typer.Option(
        False, "--in-process", help="Run the emulator in this process (shares the GIL)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON line."),
) -> None:
    """Run the communicator against a local emulator: command-stream gaps and stop latency."""
    from ppor.bench.ur5_link import render, run_ur5_link_bench

    result = run_ur5_link_bench(ticks, firmware=firmware, in_process=in_process)
    render(result, as_json)


def register(bench: typer.Typer) -> None:
    """Add every benchmark to the ``bench`` group."""
    from ppor.bench import ess, learner, recompute, service

    bench.command("recompute", help="Time the full recompute of ρ, λ'-returns and V-trace.")(
        recompute.command
    )
    bench.command("ess", help="ESS of the IR samplers vs the trajectory-ratio horizon.")(
        ess.command
    )
    bench.command("learner", help="Time one PPO iteration and the off-policy stage (vs SB3).")(
        learner.command
    )
    bench.command("service", help="The three processes on loopback: actor real time.")(
        service.command
    )
    bench.command("env")(bench_env)
    bench.command("ur5-link")(bench_ur5_link)
