"""``ppor bench ...``: every benchmark registers here, so no process package imports one."""

from __future__ import annotations

import typer

from ppor.finite_json import json_line


def bench_env(
    env: str = typer.Option("ur5-sim", "--env", help="Environment to time: ur5-sim."),
    mode: str = typer.Option("fast", "--mode", help="fast (steps/s) or realtime (jitter)."),
    cycles: int | None = typer.Option(
        None, "--cycles", help="Env steps to time (default 20000 fast, 1000 realtime)."
    ),
    load: bool = typer.Option(
        False, "--load", help="Run a real `ppor train` on the other core during the run."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the env and the random actions."),
    rt_priority: int = typer.Option(
        10, "--rt-priority", help="SCHED_FIFO priority of the paced loop (0: off)."
    ),
    floor_s: float = typer.Option(
        10.0, "--floor-s", min=0.0, help="Realtime: first run the stall probe alone this long."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON line."),
) -> None:
    """Time the simulated UR5 reacher: steps/s and reset cost, or realtime jitter with every
    overrun attributed to the host or to us (a stall probe on the other core)."""
    from ppor.bench.env import render_table, run_env_bench
    from ppor.bench.stalls import probe_floor

    floor = probe_floor(floor_s) if mode == "realtime" and floor_s > 0 else {}
    result = run_env_bench(env, mode, cycles, load=load, seed=seed, rt_priority=rt_priority)
    result.update({f"machine_{k}": v for k, v in floor.items()})
    if as_json:
        print(json_line(result))
    else:
        from rich.console import Console

        Console().print(render_table(result))
    if result.get("overruns_unaccounted"):
        from ppor.errors import PporError

        raise PporError(f"bench env: {result['overruns_unaccounted']}")


def bench_floor(
    seconds: float = typer.Option(60.0, "--seconds", min=0.1, help="How long to probe."),
    rt_priority: int = typer.Option(10, "--rt-priority", min=1, help="The probe's priority."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON line."),
) -> None:
    """The machine's own stalls: the stall probe alone, nothing of ppor running."""
    from ppor.bench.common import report
    from ppor.bench.stalls import probe_floor

    result = probe_floor(seconds, rt_priority)
    report("ppor bench floor", [(k, str(v)) for k, v in result.items()], result, as_json)


def bench_ur5_link(
    ticks: int = typer.Option(10_000, "--ticks", help="Controller ticks (8 ms) to measure."),
    firmware: str = typer.Option(
        "3.5", "--firmware", help="Emulated controller software, e.g. 3.15 or 5.12 (500 Hz)."
    ),
    in_process: bool = typer.Option(
        False, "--in-process", help="Run the emulator in this process (shares the GIL)."
    ),
    comm: str = typer.Option(
        "process", "--comm", help="process (its own process, as the actor) or thread (in this one)."
    ),
    gil_load: bool = typer.Option(
        False, "--gil-load", help="Keep this process's GIL busy: policy forward + msgpack decode."
    ),
    rt_priority: int = typer.Option(
        11, "--rt-priority", help="SCHED_FIFO priority of the link process (0: off)."
    ),
    load: bool = typer.Option(
        False, "--load", help="Run a real `ppor train` on the other core during the run."
    ),
    floor_s: float = typer.Option(
        10.0, "--floor-s", min=0.0, help="First run the stall probe alone this long."
    ),
    state: str = typer.Option(
        "realtime", "--state", help="Where states come from: realtime (30003), rtde or auto."
    ),
    fault_repeats: int = typer.Option(
        10, "--fault-repeats", min=1, help="Injections of each recoverable fault kind."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON line."),
) -> None:
    """Run the communicator against a local emulator: command-stream gaps (each over 16 ms
    attributed to us, the host or the emulator) and the stop per fault kind, end to end.
    Exits 1 when a fault goes unanswered or the worst end-to-end stop exceeds 8 ms."""
    from ppor.bench.stalls import probe_floor
    from ppor.bench.ur5_link import render, run_ur5_link_bench

    floor = probe_floor(floor_s) if floor_s > 0 else {}
    result = run_ur5_link_bench(
        ticks,
        firmware=firmware,
        in_process=in_process,
        comm=comm,
        gil_load=gil_load,
        rt_priority=rt_priority,
        train_load=load,
        state=state,
        fault_repeats=fault_repeats,
    )
    result.update({f"machine_{k}": v for k, v in floor.items()})
    render(result, as_json)
    if not result["stop_response_within_target"]:
        raise typer.Exit(1)


def bench_safety(
    steps: int = typer.Option(10_000, "--steps", min=13, help="Env steps per path."),
    path: list[str] = typer.Option(
        ["sim", "link"], "--path", help="sim (fast clock) and/or link (emulator, real time)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the env and the bad actions."),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON line."),
) -> None:
    """A bad policy (random, extreme, NaN, bang-bang, saturated actions) through the actor's
    loop on the simulated arm and through the emulator: box excess, joint speed, command gaps,
    faults. The link path runs in real time: 10,000 steps take about 13 minutes. Exits 1
    when a safety limit is broken or a command gap is over its limit."""
    from ppor.bench.safety import render, run_safety_bench

    result = run_safety_bench(steps, tuple(path), seed)
    render(result, as_json)
    if not result["pass"]:
        raise typer.Exit(1)


def register(bench: typer.Typer) -> None:
    """Add every benchmark to the ``bench`` group."""
    from ppor.bench import chaos, ess, fleet, fuzz, learner, partition, recompute, service

    bench.command("recompute", help="Time the full recompute of ρ, λ'-returns and V-trace.")(
        recompute.command
    )
    bench.command("ess", help="ESS of the IR samplers vs the trajectory-ratio horizon.")(
        ess.command
    )
    bench.command(
        "learner", help="Time one PPO iteration, the off-policy stage, or a SAC step (vs SB3)."
    )(learner.command)
    bench.command("service", help="The three processes on loopback: actor real time.")(
        service.command
    )
    bench.command(
        "chaos", help="Kill -9 the service's processes at random; audit rows, batches, resumes."
    )(chaos.command)
    bench.command("fuzz", help="Bad input on every key of a live run: crashes, applied, refusals.")(
        fuzz.command
    )
    bench.command("partition", help="Cut the actor off its hub for a while, heal: what it cost.")(
        partition.command
    )
    bench.command(
        "fleet", help="N simulated actors on one run: throughput, weights lag, rows lost."
    )(fleet.command)
    bench.command("env")(bench_env)
    bench.command("floor")(bench_floor)
    bench.command("ur5-link")(bench_ur5_link)
    bench.command("safety")(bench_safety)
