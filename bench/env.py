"""``ppor bench env``: how fast the simulated UR5 reacher steps, and how well it keeps time.

``fast`` mode times only ``step()`` calls (resets are timed apart, since a reset is 437
controller ticks and would otherwise hide the step rate). ``realtime`` mode runs one long
episode on the wall-clock-paced env and reports the clock's cycle statistics, with each
overrun attributed to the host or to us by a stall probe on the other core
(``bench.stalls``); ``load`` runs a real ``ppor train`` on the other core meanwhile.
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Any

import numpy as np

from ppor.bench.common import other_cpu, training_load
from ppor.bench.stalls import (
    CORE_PROBE_THRESHOLD_S,
    StallProbe,
    attribution_report,
    probe_summary,
    unaccounted,
)
from ppor.errors import PporError

ENVS = ("ur5-sim",)


FLOOR_GOAL = 0.35  # issue 20: the env step at >= 35 % of its physics floor
BLOCKS = 20


def physics_floor(steps: int) -> float:
    """Seconds for ``steps`` env steps of bare physics: ``mj_step`` on ppor's own arm model,
    as many physics steps as the env makes (5 ticks x 2 substeps), nothing else."""
    import mujoco

    from ppor.ur5.sim.arm import SUBSTEPS
    from ppor.ur5.sim.model import load_model
    from ppor.ur5.sim.reacher import TICKS_PER_STEP

    model = load_model()
    data = mujoco.MjData(model)
    data.qvel[:] = 0.1  # a moving arm, as the env's
    step, n = mujoco.mj_step, steps * TICKS_PER_STEP * SUBSTEPS
    t0 = time.perf_counter()
    for _ in range(n):
        step(model, data)
    return time.perf_counter() - t0


def bench_fast(cycles: int, seed: int) -> dict[str, Any]:
    """Env steps per second on one core, the physics floor beside it, and a reset's cost.

    The env and the floor alternate in ``BLOCKS`` blocks, so a slow stretch of a shared
    machine slows both; the figures are the blocks' medians.
    """
    from ppor.ur5.sim.reacher import make_ur5_reacher

    env = make_ur5_reacher(seed=seed, clock="fast")
    actions = np.random.default_rng(seed).uniform(-1, 1, (cycles, 2)).astype(np.float32)
    reset_times = []
    t0 = time.perf_counter()
    env.reset()
    reset_times.append(time.perf_counter() - t0)
    bounds = np.linspace(0, cycles, min(BLOCKS, cycles) + 1).astype(int)
    rates, floors, step_time = [], [], 0.0
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        floors.append((hi - lo) / physics_floor(hi - lo))
        block = 0.0
        for i in range(lo, hi):
            t0 = time.perf_counter()
            _, _, _, truncated, _ = env.step(actions[i])
            block += time.perf_counter() - t0
            if truncated:
                t0 = time.perf_counter()
                env.reset()
                reset_times.append(time.perf_counter() - t0)
        rates.append((hi - lo) / block)
        step_time += block
    env.close()
    arm = env.unwrapped.arm
    reset_ticks = env.unwrapped.last_reset_ticks
    ratios = [r / f for r, f in zip(rates, floors, strict=True)]
    return {
        "env": "ur5-sim",
        "mode": "fast",
        "cycles": cycles,
        "steps_per_s": float(np.median(rates)),
        "physics_floor_steps_per_s": float(np.median(floors)),
        "floor_ratio": float(np.median(ratios)),
        "floor_ratio_goal": FLOOR_GOAL,
        "step_us_mean": step_time / cycles * 1e6,
        "resets": len(reset_times),
        "reset_ms_mean": float(np.mean(reset_times)) * 1e3,
        "reset_ticks": reset_ticks,
        "reset_sim_s": reset_ticks * 0.008,
        "arm_playback_ticks": getattr(arm, "playback_ticks", 0),
        "arm_physics_ticks": getattr(arm, "physics_ticks", 0),
    }


def bench_realtime(
    cycles: int,
    seed: int,
    rt_priority: int = 10,
    probe_cpu: int | None = None,
    loop_cpu: int | None = None,
) -> dict[str, Any]:
    """Cycle period, jitter and overruns of the wall-clock-paced env over one long episode,
    paced under SCHED_FIFO at ``rt_priority`` like the actor (0: normal scheduling), with
    the stall probe on the other core and, under FIFO, one on the loop's core above it
    (``bench service``'s pair: an overrun that one shares is the ``core``'s).
    ``overruns_unaccounted`` says why the split does not add up to the clock's count (then
    ``ppor bench env`` fails), else None."""
    from ppor.clock import GcPauses, clear_realtime_priority, freeze_heap, set_realtime_priority
    from ppor.ur5.sim.reacher import make_ur5_reacher

    env = make_ur5_reacher(seed=seed, clock="realtime", episode_steps=cycles)
    actions = np.random.default_rng(seed).uniform(-1, 1, (cycles, 2)).astype(np.float32)
    env.reset()
    clock = env.unwrapped.clock
    core = (
        StallProbe(priority=rt_priority + 1, cpu=loop_cpu, threshold_s=CORE_PROBE_THRESHOLD_S)
        if loop_cpu is not None and rt_priority > 0
        else contextlib.nullcontext()
    )
    with (
        StallProbe(priority=max(1, rt_priority), cpu=probe_cpu, watch_cpu=loop_cpu) as probe,
        core as core_probe,
    ):
        scheduling = set_realtime_priority(rt_priority)
        freeze_heap()  # as the actor does before its loop
        gc_pauses = GcPauses().install()
        try:
            clock.reset_stats()
            clock.start()
            for i in range(cycles):
                env.step(actions[i])
            stats = clock.stats()
        finally:
            gc_pauses.remove()
            if rt_priority > 0:
                clear_realtime_priority()
    env.close()
    attribution = attribution_report(
        "overruns", clock.overrun_events(), probe, gc_pauses=gc_pauses.events(),
        core_probe=core_probe,
    )  # fmt: skip
    ms = {k: v * 1e3 for k, v in stats.as_dict().items() if k not in ("count", "overruns")}
    return {
        "env": "ur5-sim",
        "mode": "realtime",
        "cycles": stats.count,
        "dt_ms": ms["dt"],
        "period_mean_ms": ms["mean"],
        "period_p50_ms": ms["p50"],
        "period_p99_ms": ms["p99"],
        "period_max_ms": ms["max"],
        "jitter_p50_ms": ms["jitter_p50"],
        "jitter_p99_ms": ms["jitter_p99"],
        "jitter_max_ms": ms["jitter_max"],
        "busy_p99_ms": ms["busy_p99"],
        "overruns": stats.overruns,
        **attribution,
        "overruns_unaccounted": unaccounted("overruns", attribution, stats.overruns),
        **gc_pauses.stats(),
        **probe_summary(probe),
        "core_probe_stalls": len(core_probe.stalls) if core_probe is not None else None,
        "scheduling": scheduling,
    }


def run_env_bench(
    env: str,
    mode: str,
    cycles: int | None = None,
    *,
    load: bool = False,
    seed: int = 0,
    rt_priority: int = 10,
) -> dict[str, Any]:
    """Run the benchmark and return its figures as one flat dict."""
    if env not in ENVS:
        raise PporError(f"bench env supports {', '.join(ENVS)}, not {env!r}")
    if mode not in ("fast", "realtime"):
        raise PporError(f"--mode must be fast or realtime, not {mode!r}")
    n = cycles if cycles is not None else (20000 if mode == "fast" else 1000)
    if n < 1:
        raise PporError("--cycles must be >= 1")
    affinity = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    mine, other = other_cpu()
    if mine is not None:
        os.sched_setaffinity(0, {mine})  # the loop on one core; probe and load on the other
    try:
        with training_load(other) if load else contextlib.nullcontext():
            if mode == "fast":
                result = bench_fast(n, seed)
            else:
                result = bench_realtime(n, seed, rt_priority, probe_cpu=other, loop_cpu=mine)
    finally:
        if affinity:
            os.sched_setaffinity(0, affinity)
    result["load"] = "ppor train on the other core" if load else "none"
    result["cpus"] = os.cpu_count()
    return result


def render_table(result: dict[str, Any]) -> Any:
    """A rich table of the figures."""
    from rich.table import Table

    table = Table(title=f"ppor bench env: {result['env']} ({result['mode']})")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key, value in result.items():
        if key in ("env", "mode"):
            continue
        text = f"{value:,.3f}" if isinstance(value, float) else str(value)
        table.add_row(key, text)
    return table
