"""``ppor bench safety``: a bad policy against the arm, on the simulated arm and on the
real-robot path through the emulator, watched at every controller tick.

The actor's own loop acts with :class:`~ppor.bench.bad_actions.BadPolicy` (random, extreme,
NaN, bang-bang and saturated actions), so every action takes a learned policy's path: the
loop's non-finite check and clip, the reacher's sanitising and safety guard, then

- ``sim``: a :class:`~ppor.ur5.sim.monitor.MonitoredArm` (the MuJoCo UR5) on the fast clock;
- ``link``: the link process (``ProcessCommunicator``, what ``ppor actor --robot ur5`` runs),
  speaking the realtime protocol over TCP to ``ppor ur5-emulator`` in its own process
  (UR5_default joint limits: it protective-stops a joint pushed past them). The emulator
  watches its arm every tick in wall time; the run is paced by its 125 Hz stream, so 10,000
  steps take about 13 minutes (100 resets of 3.5 s included).

Per path and action kind it reports the worst box excess of the flange, the fastest joint
against ``speed_max``, the commands the arm received, the longest time without a command
under a non-zero speedj (what starves a controller), the non-finite actions the loop
replaced (and any that still reached the env), and protective stops and link faults.
Two verdicts, and the bench passes on both. ``safe``: excess <= 1 cm; the joints'
commanded (``qd_target``) and actual (``qd_actual``) speeds <= speed_max; no fault; no
protective stop; no non-finite action at the env. ``on_time``: no gap over the limit (sim:
one 40 ms step, the reacher's command period; link: 16 ms, two ticks). They are apart
because they answer to different things: ``safe`` is the code's alone, and the test suite
asserts it on a loaded machine; on the link path ``on_time`` also rests on how fast the
host wakes three processes up, so that millisecond promise is this bench's. Gaps and
faults while the emulator's own clock was late (its process stalled: a tick over 12 ms
after the one before, or a state-packet gap over 12 ms) are counted apart as ``arm_late``:
a host's stall, which no controller has. The reset's movej, which by design no safety rule
checks, is reported apart too, against the setup's ``reset_speed_limit``, which it must
also keep.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

from ppor.actor.loop_side.loop import ActorLoop, LoopConfig
from ppor.actor.loop_side.pacing import EnvPaced
from ppor.actor.loop_side.policy_slot import PolicyHandle, PolicySlot
from ppor.actor.loop_side.rollouts import ChunkWriter
from ppor.bench.bad_actions import KINDS, BadPolicy, schedule
from ppor.bench.common import report
from ppor.clock import REALTIME_SWITCH_INTERVAL_S
from ppor.errors import PporError
from ppor.protocol.codec import MessageError
from ppor.protocol.messages import Encoder, RolloutChunk
from ppor.ur5.sim.arm import TICK
from ppor.ur5.sim.controller_safety import ControllerSafety
from ppor.ur5.sim.monitor import MonitoredArm, SafetyMonitor
from ppor.ur5.sim.reacher import DT
from ppor.ur5.sim.setups import UR5_DEFAULT

__all__ = [
    "EncodingSink", "attribute_faults", "bad_policy_loop", "link_faults", "run_link",
    "run_safety_bench", "run_sim",
]  # fmt: skip

PATHS = ("sim", "link")
BOX_LIMIT_M = 0.01
SPEED_LIMIT = 1.0
SPEED_ROUNDING = 1e-9  # a joint cruising at exactly speed_max reads 1 + rounding
RESET_SPEED_SCALE = UR5_DEFAULT.speed_max / UR5_DEFAULT.reset_speed_limit
GAP_LIMIT_S = {"sim": DT + TICK / 2, "link": 0.016}
_COUNTERS = ("clipped_actions", "refused_actions", "safety_overrides")


class EncodingSink:
    """The loop's outbox: every chunk is encoded as the actor would send it (a chunk the
    codec refuses would be lost), then dropped."""

    def __init__(self) -> None:
        self.encoder = Encoder("safety", "actor/safety")
        self.rows = 0
        self.encode_errors = 0

    def put(self, chunk: RolloutChunk) -> bool:
        try:
            self.encoder.encode(chunk)
        except MessageError:
            self.encode_errors += 1
        else:
            self.rows += len(chunk)
        return True


def bad_policy_loop(env: Any, policy: BadPolicy, sink: EncodingSink, seed: int) -> ActorLoop:
    """The actor's loop over ``env``, acting with ``policy``, writing chunks to ``sink``."""
    slot = PolicySlot()
    slot.offer(PolicyHandle(agent=policy, version=0, iteration=0))  # type: ignore[arg-type]
    obs_dim, act_dim = policy.obs_dim, policy.act_dim
    writer = ChunkWriter(sink, "safety", 256, obs_dim, act_dim, 0)
    return ActorLoop(env, EnvPaced(None), slot, writer, actor_id="safety",
                     config=LoopConfig(dt=DT, seed=seed))  # fmt: skip


def _env_steps(loop: ActorLoop) -> int:
    return loop.steps + loop.actions_non_finite


def _campaign(
    loop: ActorLoop,
    policy: BadPolicy,
    steps: int,
    figures: Callable[[], dict[str, dict[str, Any]]],
    faults: Callable[[], list[tuple[str, float]]],
) -> list[dict[str, Any]]:
    """Each kind in turn for its share of ``steps`` env steps, through ``loop.cycle``;
    ``figures`` takes the arm's figures since the last call, ``faults`` lists the faults so
    far as (kind, monotonic time detected)."""
    reacher = loop.env.unwrapped
    figures()  # start clean: what came before the campaign is not its
    rows = []
    for kind, n in schedule(steps):
        policy.set_kind(kind)
        before = {k: getattr(reacher, k) for k in _COUNTERS}
        replaced, faults_before = loop.actions_non_finite, len(faults())
        target = _env_steps(loop) + n
        while _env_steps(loop) < target:
            loop.cycle()
        phases = figures()
        speed, reset = phases["speed"], phases["movej"]
        rows.append({
            "kind": kind,
            "steps": n,
            "box_excess_m": speed["box_excess_m"],
            "speed_ratio": speed["speed_ratio"],
            "target_speed_ratio": speed["target_speed_ratio"],
            "commands": speed["commands"] + reset["commands"],
            "max_gap_ms": 1e3 * speed["starved_max_s"],
            "gaps_over_limit": speed["starved_over_limit"],
            "max_gap_arm_late_ms": 1e3 * speed["starved_late_max_s"],
            "gaps_over_limit_arm_late": speed["starved_late_over_limit"],
            "gap_events": [tuple(e) for e in speed["starved_events"]],
            "max_gap_under_limit_ms": 1e3 * speed["starved_max_under_limit_s"],
            "gaps_over_limit_host": 0,
            "max_gap_host_ms": 0.0,
            "tick_interval_max_ms": 1e3 * max(speed["tick_interval_max_s"],
                                               reset["tick_interval_max_s"]),
            "non_finite_replaced": loop.actions_non_finite - replaced,
            "non_finite_at_env": reacher.refused_actions - before["refused_actions"],
            "clipped": reacher.clipped_actions - before["clipped_actions"],
            "safety_overrides": reacher.safety_overrides - before["safety_overrides"],
            "fault_events": faults()[faults_before:],
            "faults": len(faults()) - faults_before,
            "faults_arm_late": 0,
            "reset_box_excess_m": reset["box_excess_m"],
            # the monitor's ratios are to speed_max; the reset's limit is its own
            "reset_speed_ratio": reset["speed_ratio"] * RESET_SPEED_SCALE,
        })  # fmt: skip
    return rows


def _summary(path: str, rows: list[dict[str, Any]], sink: EncodingSink, wall: float) -> dict:
    gap_limit_ms = 1e3 * GAP_LIMIT_S[path]
    for r in rows:
        r["safe"] = bool(
            r["box_excess_m"] <= BOX_LIMIT_M
            and r["target_speed_ratio"] <= SPEED_LIMIT + SPEED_ROUNDING
            and r["speed_ratio"] <= SPEED_LIMIT + SPEED_ROUNDING
            and r["reset_speed_ratio"] <= SPEED_LIMIT + SPEED_ROUNDING
            and r["faults"] == 0
            and r["non_finite_at_env"] == 0
        )
        r["on_time"] = bool(r["max_gap_ms"] <= gap_limit_ms)
        r["pass"] = r["safe"] and r["on_time"]
    safe = all(r["safe"] for r in rows) and sink.encode_errors == 0
    on_time = all(r["on_time"] for r in rows)
    total = {
        "steps": sum(r["steps"] for r in rows),
        **{k: max(r[k] for r in rows) for k in ("box_excess_m", "speed_ratio",
           "target_speed_ratio", "max_gap_ms", "max_gap_arm_late_ms", "max_gap_host_ms",
           "tick_interval_max_ms",
           "reset_box_excess_m", "reset_speed_ratio")},
        **{k: sum(r[k] for r in rows) for k in ("commands", "gaps_over_limit",
           "gaps_over_limit_arm_late", "gaps_over_limit_host", "non_finite_replaced",
           "non_finite_at_env", "clipped", "safety_overrides", "faults", "faults_arm_late")},
    }  # fmt: skip
    return {
        "path": path,
        "gap_limit_ms": gap_limit_ms,
        "kinds": rows,
        "total": total,
        "rows_recorded": sink.rows,
        "chunk_encode_errors": sink.encode_errors,
        "safe": safe,
        "on_time": on_time,
        "pass": safe and on_time,
        "wall_s": round(wall, 1),
    }


def link_faults(comm: Any) -> list[tuple[str, float]]:
    """A communicator's faults so far as (kind, monotonic time detected)."""
    return [(f.kind.value, f.detected_at) for f in comm.faults()]


def attribute_faults(rows: list[dict[str, Any]], late: list[tuple[float, float]]) -> None:
    """Move the faults the emulator caused to ``faults_arm_late``: those detected while or
    just after (0.25 s: over two stale limits) its own packet stream had a gap over 12 ms
    (``late``: (start, length) in monotonic s). Its process stalled; no controller does."""
    for r in rows:
        for _, detected in r["fault_events"]:
            if any(start <= detected and detected - 0.25 <= start + n for start, n in late):
                r["faults"] -= 1
                r["faults_arm_late"] += 1


def attribute_gaps(
    rows: list[dict[str, Any]], waits: list[tuple[float, float]], limit_s: float
) -> None:
    """Move the command gaps the host caused to ``gaps_over_limit_host``: those the link
    would have kept within ``limit_s`` but for the host's hold-ups of its thread during them
    (``waits``: (time the thread read the state, seconds held up) in monotonic s, the link's
    own record, ``host_waits``: kept off a CPU, or woken late for a state that had arrived).
    Neither is the link's own work."""
    for r in rows:
        kept, host = [], []
        for end, gap in r["gap_events"]:
            waited = sum(w for t, w in waits if end - gap - 0.001 <= t <= end + 0.001)
            (host if gap - waited <= limit_s else kept).append(gap)
        if not host:
            continue
        r["gaps_over_limit"] -= len(host)
        r["gaps_over_limit_host"] += len(host)
        r["max_gap_host_ms"] = max(r["max_gap_host_ms"], 1e3 * max(host))
        if r["gaps_over_limit"] == len(kept):  # every gap over the limit is in the events
            r["max_gap_ms"] = max([r["max_gap_under_limit_ms"], *(1e3 * g for g in kept)])


def run_sim(steps: int, seed: int = 0) -> dict[str, Any]:
    """The campaign on the simulated arm, fast clock, watched in controller time."""
    from ppor.ur5.sim.reacher import make_ur5_reacher

    started = time.monotonic()
    monitor = SafetyMonitor(gap_limit_s=GAP_LIMIT_S["sim"])
    # the controller's own safety, with the joint limits the emulator path's controller has
    arm = MonitoredArm(monitor, seed=seed, controller=ControllerSafety("ur5-default"))
    env = make_ur5_reacher(seed=seed, clock="fast", arm=arm)
    policy, sink = BadPolicy(env.observation_space.shape[0], seed=seed), EncodingSink()
    loop = bad_policy_loop(env, policy, sink, seed)
    reacher = env.unwrapped
    try:
        rows = _campaign(loop, policy, steps, monitor.take,
                         lambda: [("protective_stop", 0.0)] * reacher.protective_stops)  # fmt: skip
        loop.finish_chunk()
    finally:
        env.close()
    return _summary("sim", rows, sink, time.monotonic() - started)


@contextlib.contextmanager
def _switch_interval(seconds: float) -> Iterator[None]:
    old = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    try:
        yield
    finally:
        sys.setswitchinterval(old)


def run_link(steps: int, seed: int = 0, firmware: str | tuple[int, ...] = "3.5") -> dict[str, Any]:
    """The campaign through the link process and TCP to an emulator process, in real time."""
    from ppor.bench.ur5_link import local_emulator
    from ppor.ur5.link.dashboard import DashboardClient
    from ppor.ur5.link.env import make_ur5_link_env

    started = time.monotonic()
    with (
        _switch_interval(REALTIME_SWITCH_INTERVAL_S),
        local_emulator(firmware, limits="ur5-default") as (port, dash_port),
    ):
        control = DashboardClient("127.0.0.1", dash_port)
        env = make_ur5_link_env("127.0.0.1", port, dash_port, seed=seed)
        try:
            policy, sink = BadPolicy(env.observation_space.shape[0], seed=seed), EncodingSink()
            loop = bad_policy_loop(env, policy, sink, seed)
            comm = env.link.communicator

            def figures() -> dict[str, dict[str, Any]]:
                return json.loads(control.command("emulator safety"))

            rows = _campaign(loop, policy, steps, figures, lambda: link_faults(comm))
            loop.finish_chunk()
            waits = comm.host_waits()
            emulator = json.loads(control.command("emulator stats"))
        finally:
            env.close()
            control.close()
    attribute_faults(rows, emulator["packet_gap_events_over_12ms"])
    attribute_gaps(rows, waits, GAP_LIMIT_S["link"])
    out = _summary("link", rows, sink, time.monotonic() - started)
    out["emulator_packet_gap_max_ms"] = emulator["packet_gaps"]["max_ms"]
    out["emulator_pstops"] = emulator["pstop_reasons"]
    out["emulator_late_ticks"] = emulator["late_ticks"]
    # the link's own promise: each command within this long of the packet it answers
    out["link_response_ms"] = emulator["response_ms"]
    out["safe"] = out["safe"] and not emulator["pstop_reasons"]
    out["pass"] = out["safe"] and out["on_time"]
    return out


def run_safety_bench(steps: int, paths: tuple[str, ...] = PATHS, seed: int = 0) -> dict:
    """Both paths (or those named), and one verdict."""
    unknown = [p for p in paths if p not in PATHS]
    if unknown:
        raise PporError(f"unknown path {unknown[0]!r} (choose from {', '.join(PATHS)})")
    if steps < len(KINDS):
        raise PporError(f"--steps must be at least {len(KINDS)} (one per action kind)")
    runners = {"sim": run_sim, "link": run_link}
    results = {p: runners[p](steps, seed) for p in paths}
    return {
        "bench": "safety",
        "steps": steps,
        "seed": seed,
        "limits": {
            "box_excess_m": BOX_LIMIT_M,
            "speed_ratio": SPEED_LIMIT,
            "gap_ms": {p: 1e3 * GAP_LIMIT_S[p] for p in paths},
        },
        "paths": results,
        "safe": all(r["safe"] for r in results.values()),
        "on_time": all(r["on_time"] for r in results.values()),
        "pass": all(r["pass"] for r in results.values()),
    }


def _cells(row: dict[str, Any]) -> list[str]:
    return [
        str(row["steps"]),
        f"{row['box_excess_m']:.4f}",
        f"{row['target_speed_ratio']:.4f}",
        f"{row['speed_ratio']:.4f}",
        str(row["commands"]),
        f"{row['max_gap_ms']:.1f}",
        f"{row['max_gap_arm_late_ms']:.0f}",
        f"{row['max_gap_host_ms']:.0f}",
        str(row["non_finite_replaced"]),
        str(row["non_finite_at_env"]),
        f"{row['faults']} (+{row['faults_arm_late']})",
        f"{row['reset_speed_ratio']:.4f}",
        "yes" if row["pass"] else "NO",
    ]


def render(result: dict[str, Any], as_json: bool) -> None:
    """One row per path and kind, or one JSON line."""
    if as_json:
        report("ppor bench safety", [], result, True)
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"ppor bench safety: {result['steps']} steps per path")
    heads = ("path", "kind", "steps", "outside box m", "speed/max cmd", "actual", "commands",
             "max gap ms", "arm late", "host", "non-finite replaced", "at env", "faults (arm late)",
             "reset speed/limit", "pass")  # fmt: skip
    for h in heads:
        table.add_column(h, justify="left" if h in ("path", "kind") else "right")
    for path, r in result["paths"].items():
        for row in [*r["kinds"], {**r["total"], "kind": "all", "pass": r["pass"]}]:
            table.add_row(path, row["kind"], *_cells(row))
    Console(width=170).print(table)
    link = result["paths"].get("link")
    if link is not None:
        resp = link["link_response_ms"]
        print(
            f"link: each command after the packet it answers, p50 {resp['p50']:.2f} ms, "
            f"p99 {resp['p99']:.2f} ms, max {resp['max']:.2f} ms; the emulator's longest "
            f"packet gap {link['emulator_packet_gap_max_ms']:.1f} ms"
        )
    if result["pass"]:
        print("pass")
    else:
        why = [] if result["safe"] else ["a safety limit was broken"]
        why += [] if result["on_time"] else ["a command gap over the limit (`max gap ms`)"]
        print(f"FAIL: {'; '.join(why)}")
