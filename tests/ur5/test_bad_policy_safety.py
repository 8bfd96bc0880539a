"""A bad policy cannot hurt the arm (issue 11, item 4): random, extreme, NaN, bang-bang and
saturated actions through the actor's own loop, on the simulated arm and through the
emulator, watched at every controller tick."""

from __future__ import annotations

import pytest
from ur5_link_support import emulator, link, wait_for

from ppor.actor.loop_side.loop import ActorLoop
from ppor.bench.bad_actions import KINDS, BadPolicy
from ppor.bench.safety import (
    BOX_LIMIT_M,
    GAP_LIMIT_S,
    EncodingSink,
    attribute_faults,
    bad_policy_loop,
    link_faults,
    run_link,
    run_sim,
)
from ppor.ur5.link.env import make_ur5_link_env
from ppor.ur5.link.urscript import SpeedJ, parse_command
from ppor.ur5.sim.arm import TICK, SimulatedArm
from ppor.ur5.sim.monitor import MonitoredArm, SafetyMonitor
from ppor.ur5.sim.reacher import make_ur5_reacher


def _env_steps(loop: ActorLoop, n: int) -> None:
    target = loop.steps + loop.actions_non_finite + n
    while loop.steps + loop.actions_non_finite < target:
        loop.cycle()


def test_non_finite_actions_are_replaced_in_the_loop_and_never_reach_the_env() -> None:
    env = make_ur5_reacher(seed=1)
    policy, sink = BadPolicy(8, seed=1), EncodingSink()
    loop = bad_policy_loop(env, policy, sink, seed=1)
    policy.set_kind("nan")  # 3 of every 4 actions NaN, the 4th a NaN log-prob
    _env_steps(loop, 250)  # across two episode ends
    policy.set_kind("extreme")  # +-1e6, +-float32 max, +-inf
    _env_steps(loop, 100)
    loop.finish_chunk()
    reacher = env.unwrapped
    assert reacher.refused_actions == 0  # the env's last line of defence had nothing to do
    assert loop.actions_non_finite > 250
    assert loop.stats()["actions_non_finite"] == loop.actions_non_finite
    # Every finite step is one recorded row, and every chunk can be sent (none carries a NaN).
    assert sink.encode_errors == 0
    assert sink.rows == loop.steps == 350 - loop.actions_non_finite
    assert loop.episodes == 3


def test_nan_actions_never_reach_the_emulator() -> None:
    with emulator(limits="ur5-default") as emu:
        env = make_ur5_link_env("127.0.0.1", emu.port, emu.dashboard_port, seed=2,
                                episode_steps=30)  # fmt: skip
        try:
            policy, sink = BadPolicy(8, seed=2), EncodingSink()
            loop = bad_policy_loop(env, policy, sink, seed=2)
            policy.set_kind("nan")
            loop.cycle()  # the reset and the first step
            since = emu.commands()[-1].t
            _env_steps(loop, 29)
            link_refused = env.link.communicator.stats.refused
        finally:
            env.close()
        received = emu.commands(since)
    assert loop.actions_non_finite == 30 and env.unwrapped.refused_actions == 0
    assert link_refused == 0  # nothing non-finite was even offered to the link
    speedj = [c for c in received if c.kind == "speedj"]
    assert len(speedj) >= 29 * 4  # re-sent on every 8 ms packet
    assert all(c.accepted and "nan" not in c.line and "inf" not in c.line for c in received)
    for c in speedj:  # the safe action: zero velocity, held
        cmd = parse_command(c.line)
        assert isinstance(cmd, SpeedJ) and not any(cmd.qd)


def test_the_monitor_sees_an_unguarded_arm_leave_the_box_and_starve() -> None:
    """Without the reacher's safety layer the same monitor reports the violations, so the
    campaign's zeros below are measured, not built in."""
    monitor = SafetyMonitor(gap_limit_s=0.016)
    arm = MonitoredArm(monitor)
    arm.speedj([0.0, 0.3, 0.3, 0.0, 0.0, 0.0], 1.4, 0.008)  # once, never re-sent
    arm.advance(round(6.0 / TICK))
    speed = monitor.take()["speed"]
    assert speed["box_excess_m"] > 0.05
    assert speed["starved_max_s"] > 5.0 and speed["starved_over_limit"] == 1
    assert speed["target_speed_ratio"] == pytest.approx(1.0)


def _assert_safe(result: dict) -> None:
    """Every safety promise of the campaign. Its command gaps are timing, held apart."""
    assert {r["kind"] for r in result["kinds"]} == set(KINDS)
    for r in result["kinds"]:
        assert r["box_excess_m"] <= BOX_LIMIT_M, r
        assert r["target_speed_ratio"] <= 1.0 + 1e-12, r  # what the controller is told
        assert r["speed_ratio"] <= 1.0 + 1e-9, r  # what the joints did
        assert r["reset_speed_ratio"] <= 1.0 + 1e-9, r  # to reset_speed_limit
        assert r["faults"] == 0 and r["non_finite_at_env"] == 0, r
        assert r["safe"], r
    rows = {r["kind"]: r for r in result["kinds"]}
    assert rows["nan"]["non_finite_replaced"] == rows["nan"]["steps"]
    assert rows["extreme"]["non_finite_replaced"] > 0
    assert sum(r["safety_overrides"] for r in result["kinds"]) > 100  # the walls were hit
    assert result["chunk_encode_errors"] == 0 and result["safe"]


def test_campaign_on_the_simulated_arm() -> None:
    result = run_sim(1300, seed=3)
    _assert_safe(result)
    # the fast clock is the controller's own time, so here the gap limit is exact
    assert all(r["max_gap_ms"] <= 1e3 * GAP_LIMIT_S["sim"] for r in result["kinds"])
    assert result["on_time"] and result["pass"]


@pytest.mark.slow
def test_campaign_through_the_emulator() -> None:
    """1,300 steps in real time through the link process and TCP: about 100 s.

    The safety promises, asserted here, are the code's. The 16 ms gap limit also rests on
    how fast this host wakes the emulator, the link and the emulator's reader (it has varied
    by more than the limit within an hour, docs/results/checks.md), so that millisecond
    bound is ``ppor bench safety``'s verdict ``on_time``, and this test checks only that the
    link kept the stream going: a speedj answered most of the arm's 8 ms packets."""
    result = run_link(1300, seed=4)
    _assert_safe(result)
    assert result["emulator_pstops"] == []
    for r in result["kinds"]:  # 5 packets per 40 ms step; a starved stream has far fewer
        assert r["commands"] >= 4 * r["steps"], r
        # the gaps were measured (under a non-zero speedj: the NaN kind's safe action is 0)
        assert r["max_gap_ms"] > 0.0 or r["kind"] == "nan", r


def test_a_gap_while_the_arms_own_clock_is_late_is_kept_apart() -> None:
    """The emulator's process can stall (a host's stall): its ticks come late and so do the
    commands that answer them. That gap is counted apart; a gap between on-time ticks is ours."""
    arm, monitor = SimulatedArm(), SafetyMonitor(gap_limit_s=0.016)
    qd = [0.0, 0.1, 0.0, 0.0, 0.0, 0.0]
    arm.speedj(qd, 1.4, 0.008)
    monitor.command("speedj", 0.0, qd)
    for t in (0.008, 0.016, 0.024, 0.032):  # on time, but no command for 40 ms: ours
        monitor.observe(arm.tick(), t)
    monitor.command("speedj", 0.040, qd)
    monitor.observe(arm.tick(), 0.140)  # the arm's clock stalled for 100 ms
    monitor.command("speedj", 0.141, qd)
    speed = monitor.take()["speed"]
    assert speed["starved_max_s"] == pytest.approx(0.040)
    assert speed["starved_over_limit"] == 1
    assert speed["starved_late_max_s"] == pytest.approx(0.101)
    assert speed["starved_late_over_limit"] == 1
    assert speed["tick_interval_max_s"] == pytest.approx(0.108)


def test_a_gap_after_a_late_packet_is_kept_apart_though_the_ticks_were_on_time() -> None:
    """The emulator stamps a tick before computing it; on a loaded host its packet has left
    5-6 ms after the stamp, so the link's answer came late with it. The gap is the arm's
    when a packet left over 12 ms after the one before, and ours when the packets were on
    time (the same gap, the same ticks)."""

    def gap_after(sent: list[float]) -> dict:
        arm, monitor = SimulatedArm(), SafetyMonitor(gap_limit_s=0.016)
        qd = [0.0, 0.1, 0.0, 0.0, 0.0, 0.0]
        arm.speedj(qd, 1.4, 0.008)
        monitor.command("speedj", 0.0005, qd)
        for tick, out in zip((0.0, 0.008, 0.016), sent, strict=True):
            monitor.observe(arm.tick(), tick)  # every tick stamped on time
            monitor.sent(out)
        monitor.command("speedj", 0.0177, qd)  # 17.2 ms after the last command
        return monitor.take()["speed"]

    late = gap_after([0.0003, 0.0137, 0.0175])  # the 8 ms tick's packet left 13.4 ms after
    assert late["starved_over_limit"] == 0 and late["starved_late_over_limit"] == 1
    assert late["starved_late_max_s"] == pytest.approx(0.0172)
    assert late["packet_interval_max_s"] == pytest.approx(0.0134)
    on_time = gap_after([0.0003, 0.0083, 0.0163])  # the link let a packet go unanswered
    assert on_time["starved_over_limit"] == 1 and on_time["starved_late_over_limit"] == 0
    assert on_time["starved_max_s"] == pytest.approx(0.0172)


def test_a_fault_the_emulator_caused_by_stalling_is_counted_apart() -> None:
    """A stale stream is a fault the link must answer; when the emulator's own packets
    stopped (its process stalled), the bench books it to the emulator, not to the link."""
    with link() as (emu, comm):
        comm.speedj([0.0] * 6)  # commands flow, as in a campaign (stats count from the first)
        assert wait_for(lambda: len(emu.commands()) > 5, 1.0)
        emu.stop_streaming(0.3)
        assert wait_for(lambda: len(comm.faults()) > 0, 2.0)
        faults = link_faults(comm)
        assert wait_for(lambda: emu.stats()["packet_gap_events_over_12ms"] != [], 2.0)
        late = emu.stats()["packet_gap_events_over_12ms"]
    assert faults[0][0] == "stale_stream"
    rows = [{"fault_events": faults, "faults": len(faults), "faults_arm_late": 0}]
    attribute_faults(rows, late)
    assert rows[0]["faults"] == 0 and rows[0]["faults_arm_late"] == len(faults)
    on_time = [{"fault_events": faults, "faults": len(faults), "faults_arm_late": 0}]
    attribute_faults(on_time, [])  # with the packets on time the fault is the link's
    assert on_time[0]["faults"] == len(faults)


def test_the_sim_paths_fault_count_can_be_non_zero() -> None:
    """The sim path's arm has the controller's own checks (those the emulator applies), so
    its fault count counts: with the task's limits wider than the controller's, a policy
    that drives the shoulder up protective-stops the simulated arm, and the reacher sees it."""
    import dataclasses

    import numpy as np

    from ppor.ur5.sim.controller_safety import ControllerSafety
    from ppor.ur5.sim.reacher import make_ur5_reacher
    from ppor.ur5.sim.setups import UR5_DEFAULT

    loose = dataclasses.replace(
        UR5_DEFAULT,
        angles_high=UR5_DEFAULT.angles_high + np.radians([0, 40, 0, 0, 0, 0]),
        end_effector_low=np.array([-2.0, -2.0, -2.0]),
        end_effector_high=np.array([2.0, 2.0, 2.0]),
    )
    arm = MonitoredArm(SafetyMonitor(), controller=ControllerSafety("ur5-default"))
    env = make_ur5_reacher(seed=0, arm=arm, setup=loose, episode_steps=400)
    env.reset()
    for _ in range(300):
        env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert env.unwrapped.protective_stops >= 1
    assert any("joint 1" in r for r in arm.pstop_reasons)


def test_a_command_is_stamped_when_it_reached_the_socket_not_when_it_was_read() -> None:
    """The emulator's reader can wake late on a loaded host (10 ms was seen after a command
    the link sent on time); the kernel's stamp says when the command arrived."""
    import socket
    import time

    from ppor.ur5.link.arrival import STAMP_SPACE, arrival_time, stamp_arrivals

    server = socket.create_server(("127.0.0.1", 0))
    sender = socket.create_connection(server.getsockname())
    reader, _ = server.accept()
    try:
        assert stamp_arrivals(reader)
        # Linux turns receive stamps on in a deferred work item when no other socket has
        # them on, and stamps a segment that arrived before then at its read: wait until a
        # segment read 20 ms after it was sent is stamped earlier (clean-clone CI: a stamp
        # equal to the read time, 50 ms late).
        deadline = time.monotonic() + 5.0
        while True:
            sender.sendall(b"x")
            time.sleep(0.02)
            _, ancdata, _, _ = reader.recvmsg(4096, STAMP_SPACE)
            now = time.monotonic()
            if arrival_time(ancdata, now) < now - 0.01:
                break
            assert now < deadline, "the kernel never stamped a segment on arrival"
        sender.sendall(b"stopj(2.0)\n")
        sent = time.monotonic()
        time.sleep(0.05)  # the reader wakes 50 ms late
        _, ancdata, _, _ = reader.recvmsg(4096, STAMP_SPACE)
        now = time.monotonic()
        arrived = arrival_time(ancdata, now)
        assert sent - 0.005 < arrived < sent + 0.005 < now - 0.04
        assert arrival_time([], now) == now  # no stamp from the kernel: the read time
    finally:
        for s in (sender, reader, server):
            s.close()


def test_a_gap_the_link_spent_waiting_for_a_cpu_is_the_hosts() -> None:
    """A 25 ms gap during which the link's thread waited 12 ms for a CPU would have been
    13 ms: the host's. One with no such wait stays the link's, and sets the row's max."""
    from ppor.bench.safety import attribute_gaps

    def row(events: list[tuple[float, float]]) -> dict:
        return {"gap_events": events, "gaps_over_limit": len(events),
                "max_gap_ms": 1e3 * max(g for _, g in events), "max_gap_under_limit_ms": 11.0,
                "gaps_over_limit_host": 0, "max_gap_host_ms": 0.0}  # fmt: skip

    waits = [(10.020, 0.012), (20.5, 0.030)]  # the link woke at 10.020 after a 12 ms wait
    host, ours = row([(10.0205, 0.025)]), row([(10.0205, 0.025), (30.0, 0.018)])
    attribute_gaps([host, ours], waits, 0.016)
    assert host["gaps_over_limit"] == 0 and host["gaps_over_limit_host"] == 1
    assert host["max_gap_ms"] == 11.0 and host["max_gap_host_ms"] == pytest.approx(25.0)
    assert ours["gaps_over_limit"] == 1 and ours["max_gap_ms"] == pytest.approx(18.0)
    short_wait = row([(10.0205, 0.030)])  # 30 - 12 = 18 ms: still over the limit
    attribute_gaps([short_wait], waits, 0.016)
    assert short_wait["gaps_over_limit"] == 1 and short_wait["gaps_over_limit_host"] == 0


def test_the_link_process_reports_its_hold_ups_by_the_host() -> None:
    """Through the link process's request pipe, as the campaign reads them."""
    with emulator(limits="ur5-default") as emu:
        env = make_ur5_link_env("127.0.0.1", emu.port, emu.dashboard_port, seed=2,
                                episode_steps=5)  # fmt: skip
        try:
            env.reset()
            waits = env.link.communicator.host_waits()
        finally:
            env.close()
    assert isinstance(waits, list)
    assert all(w > 0.001 and t > 0 for t, w in waits)


def test_a_gap_over_the_limit_fails_the_bench_on_time_but_not_safe() -> None:
    """The campaign test asserts ``safe``; ``ppor bench safety`` still fails on a gap."""
    from ppor.bench.safety import _summary

    def row(**over: float) -> dict:
        base = {"kind": "random", "steps": 10, "box_excess_m": 0.0, "target_speed_ratio": 0.5,
                "speed_ratio": 0.5, "reset_speed_ratio": 0.5, "max_gap_ms": 8.0, "faults": 0,
                "non_finite_at_env": 0}  # fmt: skip
        return {**base, **over}

    def verdicts(r: dict) -> tuple[bool, bool, bool]:
        rows = [{**r, "kind": k} for k in KINDS]
        for k in ("max_gap_arm_late_ms", "max_gap_host_ms", "tick_interval_max_ms",
                  "reset_box_excess_m", "commands", "gaps_over_limit", "gaps_over_limit_arm_late",
                  "gaps_over_limit_host", "non_finite_replaced", "clipped", "safety_overrides",
                  "faults_arm_late"):  # fmt: skip
            for x in rows:
                x.setdefault(k, 0)
        out = _summary("link", rows, EncodingSink(), 1.0)
        return out["safe"], out["on_time"], out["pass"]

    assert verdicts(row()) == (True, True, True)
    assert verdicts(row(max_gap_ms=16.5)) == (True, False, False)
    assert verdicts(row(box_excess_m=0.02)) == (False, True, False)
    assert verdicts(row(faults=1)) == (False, True, False)
    assert verdicts(row(speed_ratio=1.01)) == (False, True, False)
