"""``ppor bench service``: the three processes on loopback, with the actor in realtime mode.

It measures what the asynchronous design promises: the actor's cycle keeps its period while
the learner and the replay server work on the same two cores, new weights are acted on
within a cycle, and the actor never idles because of learning. Each overrun of the actor is
attributed to the host or to us by a stall probe on the other core (``bench.stalls``), and
to the loop's core alone by a second probe on that core, above the loop's priority; the
actor's core holds only the actor (``--isolate``, as ``ppor run`` places one realtime
actor). Each own overrun comes with where its period went
(``actor.loop_side.telemetry.OVERRUN_PHASES``).
``--load`` adds a real ``ppor train`` run on the other core.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import typer

from ppor.actor.options import RT_PRIORITY
from ppor.bench.common import other_cpu, report, training_load
from ppor.bench.stalls import (
    CORE_PROBE_THRESHOLD_S,
    StallProbe,
    attribution_report,
    probe_floor,
    probe_summary,
    refusal,
    split_events,
    unaccounted,
)
from ppor.cores import format_cores, usable_cores
from ppor.errors import PporError
from ppor.learner.knobs import is_replay_knob, knob_args, with_train_knobs
from ppor.protocol import keys
from ppor.protocol.messages import Receiver, Stats
from ppor.protocol.transport import free_port


@with_train_knobs
def command(
    cycles: int = typer.Option(5000, min=10, help="actor control cycles to measure"),
    clock: str = typer.Option("realtime", help="realtime (the UR5 reacher's dt, 40 ms) or fast"),
    variant: str = typer.Option("replay", help="learner variant: ppo, replay or sac"),
    load: bool = typer.Option(False, help="also run a real `ppor train` on the other core"),
    floor_s: float = typer.Option(10.0, min=0.0, help="first run the stall probe alone this long"),
    isolate: bool = typer.Option(
        True,
        help="keep every other process (hub, learner, replay, the actor's bus) off the "
        "actor's core",
    ),
    core_probe: bool = typer.Option(
        True,
        help="a second stall probe on the actor's core, above the loop's priority: an "
        "overrun it shares is the core's, not the loop's",
    ),
    out: Path | None = typer.Option(None, help="run folder (default: a temporary one)"),
    json_out: bool = typer.Option(False, "--json", help="one JSON line"),
    knobs: dict | None = None,
) -> None:
    """Start replay server, learner and actor (ur5-sim) and measure the actor's real time.
    Every learner flag of ``ppor train`` applies, as in ``ppor run``, so a preset can be
    measured as it would run."""
    from ppor.learner.families import build_train_config
    from ppor.learner.sac.presets import SACConfig
    from ppor.service.run import Service, ServicePlan, last_error_line
    from ppor.ur5.sim.reacher import DT  # the actor's period on ur5-sim in realtime

    knobs = knobs or {}
    variant, _, cfg = build_train_config("ur5-sim", variant, None, knobs)
    folder = out or Path(tempfile.mkdtemp(prefix="ppor-bench-service-"))
    mine, other = other_cpu()
    plan = ServicePlan(
        env="ur5-sim", variant=variant, steps=10**9, clock=clock, out=folder,
        port=free_port(), actor_flags={"max_steps": cycles},
        loop_cpu=mine if isolate else None,
        extra_learner=knob_args(knobs), extra_replay=knob_args(knobs, is_replay_knob),
    )  # fmt: skip
    if mine is not None and not isolate:  # the loop alone pinned below; its bus, as before, off
        plan.extra_actor = ["--bus-cores", format_cores(usable_cores() - {mine})]
    latest: dict[str, dict] = {}
    lags: list[int] = []  # the learner's newest weights version minus the actor's, sampled
    rx = Receiver(Stats, run=plan.run)

    def on_stats(key: str, payload: bytes) -> None:
        got = rx.receive(payload, key)
        if got is not None:
            latest[got.msg.role] = {**got.msg.values, "weights_version": got.msg.weights_version}

    floor = probe_floor(floor_s) if floor_s > 0 else {}
    t0 = time.monotonic()
    with (
        training_load(other) if load else contextlib.nullcontext(),
        StallProbe(priority=10, cpu=other, watch_cpu=mine) as probe,
        StallProbe(priority=RT_PRIORITY + 1, cpu=mine, threshold_s=CORE_PROBE_THRESHOLD_S)
        if core_probe and mine is not None
        else contextlib.nullcontext() as on_core,
    ):
        svc = Service(plan, cfg.batch_size)
        sub = svc.hub.subscribe(keys.stats(plan.run), on_stats)
        try:
            actor = svc.procs["actor"]
            if mine is not None and not isolate:  # soon, before it starts many threads
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(actor.pid, {mine})
            limit = cycles * DT * 3 + 600 if clock == "realtime" else 1800
            while actor.poll() is None and time.monotonic() - t0 < limit:
                time.sleep(0.5)
                died = {r: c for r, c in svc.exited().items() if r != "actor"}
                if died:  # the actor would wait for weights until the limit
                    role, code = next(iter(died.items()))
                    raise PporError(
                        f"bench service: the {role} exited with code {code}: "
                        f"{last_error_line(folder, role)}"
                    )
                lag = weights_lag(latest)
                if lag is not None:
                    lags.append(lag)
            time.sleep(1.5)  # the actor's last Stats, and the learner's
        finally:
            sub.close()
            codes = svc.stop_all()
    wall = time.monotonic() - t0
    # every stall each probe saw, beside the run, for attribution checked again later
    (folder / "stalls.json").write_text(
        json.dumps(
            {
                "origin_ns": probe.started_ns,
                "other_core": probe.stalls,
                "loop_core": on_core.stalls if on_core is not None else None,
                "loop_core_steal": probe.steals,
            }
        )
    )
    doc = actor_record(folder, "a0")
    events = [tuple(e) for e in doc["overrun_events_ns"]]
    phases = doc.get("overrun_phases_ns", [])
    gc_pauses = [tuple(e) for e in doc.get("gc_pause_events_ns", [])]
    overruns = int(doc["stats"]["overruns"])  # the loop's own count, at its end
    attribution = attribution_report(
        "overruns", events, probe, gc_pauses=gc_pauses, core_probe=on_core
    )
    a = latest.get("actor", {})
    lrn = latest.get("learner", {})
    rep = latest.get("replay", {})
    lat_p99 = float(a.get("weights_latency_p99_ms", float("nan")))
    payload = {
        "bench": "service",
        "clock": clock,
        "load": "ppor train on the other core" if load else "none",
        "cycles": a.get("cycles"),
        "steps": a.get("steps"),
        "jitter_p99_ms": a.get("jitter_p99_ms"),
        "jitter_max_ms": a.get("jitter_max_ms"),
        "overruns": overruns,
        **attribution,
        "overruns_own_phases_ms": own_phases(events, phases, probe, on_core),
        "isolated_loop_core": plan.loop_cpu,
        "core_probe_stalls": len(on_core.stalls) if on_core is not None else None,
        "gc_collections": a.get("gc_collections"),
        "gc_pause_max_ms": a.get("gc_pause_max_ms"),
        "gc_pauses_over_1ms": a.get("gc_pauses_over_1ms"),
        **probe_summary(probe),
        **{f"machine_{k}": v for k, v in floor.items()},
        "weights_latency_p50_ms": a.get("weights_latency_p50_ms"),
        "weights_latency_p99_ms": lat_p99,
        "weights_latency_p99_cycles": lat_p99 / (1e3 * DT),
        # the loop's own cost of the shared-memory path: a weights swap (copy of the newest
        # version into a pooled Agent) and a cycle's row write into the ring
        "weights_swap_copy_mean_ms": a.get("weights_copy_mean_ms"),
        "weights_swap_copy_max_ms": a.get("weights_copy_max_ms"),
        "weights_swaps_copied": a.get("weights_copies"),
        "row_write_p50_us": a.get("row_write_p50_us"),
        "row_write_p99_us": a.get("row_write_p99_us"),
        "row_write_max_us": a.get("row_write_max_us"),
        "idle_fraction_learning": a.get("idle_fraction"),
        "lockstep_wait_s": a.get("lockstep_wait_s"),
        "learner_iterations": lrn.get("iteration"),
        "weights_lag_versions_p50": float(np.median(lags)) if lags else None,
        "weights_lag_versions_max": max(lags) if lags else None,
        "replay_recompute_ms": rep.get("recompute_ms"),
        "wall_s": wall,
        "exit_codes": codes,
        "folder": str(folder),
    }
    if isinstance(cfg, SACConfig):
        # SAC's figures: the ratio sustained against the stored transitions (target
        # gradient_steps / train_freq), and the updates behind one version of weights
        payload.update(
            update_to_data=lrn.get("update_to_data"),
            update_to_data_target=cfg.updates_per_step,
            learner_updates=lrn.get("updates"),
            learner_updates_per_s=lrn.get("updates_per_s"),
            learner_sample_wait_s=lrn.get("sample_wait_s"),
            replay_fifo_size=rep.get("size"),
        )
    else:
        payload.update(learner_keeps_up(folder, cfg.batch_size * DT))
    steps = a.get("steps") or 0
    actor_wall = a.get("wall_s")
    if steps and actor_wall:
        per = float(actor_wall) / float(steps)
        payload["actor_wall_per_transition_s"] = per
        payload["extrapolated_150k_wall_h"] = 150_000 * per / 3600
    rows = [(k, str(v)) for k, v in payload.items() if k not in ("bench",) and "events" not in k]
    report("service", rows, payload, json_out)
    wrong = unaccounted("overruns", attribution, overruns)
    if wrong is not None:
        raise PporError(f"bench service: {wrong} (run folder {folder})")


def learner_keeps_up(folder: Path, batch_robot_s: float) -> dict:
    """Whether every PPO-family iteration (its on- and off-policy stages and recompute, as
    progress.csv's ``iteration_s``) finished within the robot time of one batch: then the
    learner keeps up with the arm, whatever it does per transition."""
    path = folder / "progress.csv"
    try:
        with path.open() as f:
            times = [float(r["iteration_s"]) for r in csv.DictReader(f) if r.get("iteration_s")]
    except (OSError, ValueError, KeyError) as e:
        raise PporError(f"bench service: no readable iteration times in {path} ({e})") from None
    worst = max(times) if times else None
    return {
        "learner_iteration_s_max": worst,
        "learner_iteration_s_median": float(np.median(times)) if times else None,
        "batch_robot_s": batch_robot_s,
        "learner_keeps_up": worst is not None and worst <= batch_robot_s,
    }


def actor_record(folder: Path, actor_id: str) -> dict:
    """The record an actor writes into its run folder at its end (``actor-<id>.json``): its
    final Stats and its overrun events. Missing or without events, the bench cannot count
    its overruns: an error, never 0."""
    path = folder / f"actor-{actor_id}.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise PporError(f"bench service: no readable {path.name} in {folder} ({e})") from None
    if "overrun_events_ns" not in doc or "overruns" not in doc.get("stats", {}):
        raise PporError(f"bench service: {path} has no overrun events or count")
    return doc


def own_phases(
    events: list[tuple[int, int]],
    phases: list[dict],
    probe: StallProbe,
    core_probe: StallProbe | None = None,
) -> list[dict]:
    """Where each own overrun's period went (`loop_side.telemetry.OVERRUN_PHASES`), in ms: the phase
    that took the extra milliseconds is where to look."""
    if len(phases) != len(events) or refusal(probe, core_probe) is not None:
        return []  # an actor from before the phases were logged, or no attribution
    own = set(split_events(events, probe, core_probe)[0])
    return [
        {k: round(v / 1e6, 3) if v >= 0 else None for k, v in ph.items()}
        for ev, ph in zip(events, phases, strict=True)
        if ev in own
    ]


def weights_lag(latest: dict[str, dict]) -> int | None:
    """Versions the actor's policy is behind the learner's newest weights (None: unknown)."""
    a, lrn = latest.get("actor", {}), latest.get("learner", {})
    have, newest = a.get("policy_version"), lrn.get("weights_version")
    if not isinstance(have, int) or not isinstance(newest, int) or have < 0:
        return None
    return max(0, newest - have)
