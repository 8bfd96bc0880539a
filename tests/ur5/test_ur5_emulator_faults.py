"""Each fault injected through the emulator ends in a safe state with a clear fault event,
and where the link is up the emulator receives a stopj within one tick."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from ur5_link_support import emulator, fault_packet_time, link, wait_for

from ppor.ur5.link.arm import LinkArm, LinkFatal
from ppor.ur5.link.communicator import FaultKind, UR5Communicator
from ppor.ur5.link.urscript import format_speedj
from ppor.ur5.sim.setups import UR5_DEFAULT

MOVING = [0.0, 0.1, -0.1, 0.0, 0.0, 0.0]
# Fast recovery settings for tests; the defaults (2 s unlock delay) are SenseAct's.
FAST = {"unlock_delay": 0.2, "stale_limit": 0.1}


def keep_moving(comm: UR5Communicator, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        comm.speedj(MOVING)
        time.sleep(0.02)


def only_kind(comm: UR5Communicator, kind: FaultKind) -> None:
    kinds = [f.kind for f in comm.faults()]
    assert kinds == [kind], kinds


def assert_stopj_first(emu, since: float, fault_time: float, detected: float) -> None:  # type: ignore[no-untyped-def]
    """Once the link has read the fault (``detected``), its first command is stopj, and no
    speedj follows. How fast (within one 8 ms tick) is ``ppor bench ur5-link``'s
    ``controller_stop_response_ms``, on a machine the test suite does not share.

    Between the fault packet leaving the emulator (``fault_time``) and the link reading it,
    the link may still answer the packets before it: on a loaded machine that speedj can
    arrive after the fault packet left. It left the link before the link knew (arrival
    stamps are the kernel's, on the same clock; 1 ms for the stamp's conversion).

    The communicator reports the fault when it sends the stopj; the emulator's reader thread
    logs it a moment later (later still on a loaded machine), so wait for that log first.
    """
    assert fault_time <= detected, "the link reported the fault before the packet was sent"
    assert emu.wait_command("stopj", fault_time, 2.0) is not None, "no stopj after the fault"
    after = [c for c in emu.commands(since) if c.t >= fault_time]
    stop = next(i for i, c in enumerate(after) if c.kind == "stopj")
    crossed = after[:stop]
    assert all(c.t <= detected + 0.001 for c in crossed), [
        (c.line, c.t - detected) for c in crossed
    ]
    assert not any(c.kind == "speedj" for c in after[stop:]), "motion resumed after the fault"


def test_protective_stop_stops_unlocks_and_needs_a_reset() -> None:
    with link(**FAST) as (emu, comm):
        keep_moving(comm, 0.2)
        since = time.monotonic()
        emu.raise_protective_stop()
        assert wait_for(lambda: bool(comm.faults()), 0.5)
        fault = comm.faults()[0]
        assert fault.kind is FaultKind.PROTECTIVE_STOP and not fault.fatal
        assert fault.stop_latency is not None and fault.stop_latency >= 0.0
        assert_stopj_first(emu, since, fault_packet_time(emu, 3, since), fault.detected_at)
        # The caller's actions are refused until a reset, even after the automatic unlock.
        assert not comm.speedj(MOVING)
        assert wait_for(lambda: emu.state().safety_mode == 1, 2.0)
        assert not comm.speedj(MOVING)
        assert comm.recover(2.0)
        assert comm.speedj(MOVING)
        assert emu.wait_command("speedj", time.monotonic(), 0.5) is not None
        only_kind(comm, FaultKind.PROTECTIVE_STOP)


@pytest.mark.parametrize("mode", [6, 7, 8, 9, 5])
def test_estop_and_fatal_safety_modes_stop_for_good(mode: int) -> None:
    with link(**FAST) as (emu, comm):
        keep_moving(comm, 0.1)
        since = time.monotonic()
        emu.raise_estop(mode)
        assert wait_for(lambda: comm.fatal is not None, 0.5)
        fatal = comm.fatal
        assert fatal is not None and fatal.kind is FaultKind.FATAL_SAFETY
        assert f"safety mode {mode}" in fatal.message and "stop and close" in fatal.message
        assert fatal.stop_latency is not None and fatal.stop_latency >= 0.0
        assert_stopj_first(emu, since, fault_packet_time(emu, mode, since), fatal.detected_at)
        emu.clear_estop()  # even with the button released, only a person may restart
        assert not comm.recover(0.2)
        assert not comm.speedj(MOVING)
        with pytest.raises(LinkFatal, match="fatal_safety"):
            LinkArm(comm).movej(UR5_DEFAULT.q_ref, t=2.0)


def test_stale_stream_stops_then_recovers() -> None:
    with link(**FAST) as (emu, comm):
        keep_moving(comm, 0.1)
        since = time.monotonic()
        emu.stop_streaming(0.4)
        assert wait_for(lambda: bool(comm.faults()), 0.5)
        fault = comm.faults()[0]
        assert fault.kind is FaultKind.STALE_STREAM
        assert "no state packet for" in fault.message
        last_packet = max(t for _, t, _ in emu.packets_sent() if t < fault.detected_at)
        assert fault.detected_at - last_packet == pytest.approx(0.1, abs=0.03)
        assert fault.stop_latency is not None and fault.stop_latency >= 0.0
        stop = emu.wait_command("stopj", since, 0.5)
        assert stop is not None and stop.t >= fault.detected_at
        assert wait_for(lambda: float(np.abs(emu.state().qd_actual).max()) < 1e-3, 1.0)
        assert comm.recover(1.0)  # the stream came back by itself
        assert comm.speedj(MOVING)
        only_kind(comm, FaultKind.STALE_STREAM)


def test_stream_silent_too_long_reconnects() -> None:
    with link(reconnect_after=0.3, **FAST) as (emu, comm):
        emu.stop_streaming(0.6)
        assert wait_for(lambda: comm.stats.connects >= 2, 2.0)
        kinds = [f.kind for f in comm.faults()]
        assert kinds[:2] == [FaultKind.STALE_STREAM, FaultKind.DISCONNECTED]
        assert comm.recover(2.0)


def test_disconnect_aborts_reconnects_and_stops_first() -> None:
    with link(**FAST) as (emu, comm):
        keep_moving(comm, 0.1)
        emu.drop_connections()
        assert wait_for(lambda: comm.stats.connects >= 2, 2.0)
        fault = comm.faults()[0]
        assert fault.kind is FaultKind.DISCONNECTED
        assert fault.stopj_sent_at is None  # the link was down: nothing could be sent
        # On the new connection the controller hears a stop before anything else.
        reconnect_at = emu.events[-1][0]
        assert wait_for(lambda: bool(emu.commands(reconnect_at)), 1.0)
        after = emu.commands(reconnect_at)
        assert after[0].kind == "stopj"
        assert not comm.speedj(MOVING)
        assert comm.recover(1.0) and comm.speedj(MOVING)
        only_kind(comm, FaultKind.DISCONNECTED)


@pytest.mark.parametrize("inject", ["truncate", "garbage"])
def test_malformed_packet_stops_and_reconnects(inject: str) -> None:
    with link(**FAST) as (emu, comm):
        keep_moving(comm, 0.1)
        since = time.monotonic()
        emu.inject(inject)
        assert wait_for(lambda: bool(comm.faults()), 0.5)
        fault = comm.faults()[0]
        assert fault.kind is FaultKind.MALFORMED_PACKET
        assert "reconnecting" in fault.message
        assert fault.stop_latency is not None and fault.stop_latency >= 0.0
        # The stop went out on the old connection before it was closed.
        stop = emu.wait_command("stopj", since, 0.5)
        assert stop is not None and stop.t >= fault.detected_at
        assert not any(c.kind == "speedj" and c.t > fault.detected_at for c in emu.commands())
        assert wait_for(lambda: comm.stats.connects >= 2, 2.0)
        assert comm.recover(1.0)
        only_kind(comm, FaultKind.MALFORMED_PACKET)


def test_small_latency_is_tolerated() -> None:
    with link(**FAST) as (emu, comm):
        emu.set_latency(0.03)
        since = time.monotonic() + 0.05
        keep_moving(comm, 0.4)
        end = time.monotonic()
        cmds = emu.commands(since)
        assert comm.faults() == []
        assert {c.kind for c in cmds} == {"speedj"}
        # the link kept answering: at least one command per two packets that reached it in
        # the window (sent 30 ms before); on a loaded machine it may read two per wake-up
        reached = [t for _, t, _ in emu.packets_sent() if since - 0.03 <= t < end - 0.03]
        assert len(reached) > 20 and len(cmds) >= len(reached) // 2, (len(cmds), len(reached))


def test_large_latency_is_a_stale_stream() -> None:
    with link(**FAST) as (emu, comm):
        keep_moving(comm, 0.05)
        emu.set_latency(0.25)
        assert wait_for(lambda: bool(comm.faults()), 0.5)
        assert comm.faults()[0].kind is FaultKind.STALE_STREAM
        assert comm.recover(1.0)  # delayed packets resume: healthy, just late


def test_too_many_protective_stops_is_fatal() -> None:
    with link(max_stops=1, **FAST) as (emu, comm):
        emu.raise_protective_stop()
        assert wait_for(lambda: bool(comm.faults()), 0.5)
        assert wait_for(lambda: emu.state().safety_mode == 1, 2.0)
        assert comm.recover(1.0)
        emu.raise_protective_stop()
        assert wait_for(lambda: comm.fatal is not None, 0.5)
        fatal = comm.fatal
        assert fatal is not None and fatal.kind is FaultKind.PROTECTIVE_STOP_LIMIT
        assert "giving up" in fatal.message
        time.sleep(0.4)
        assert emu.state().safety_mode == 3  # no unlock once given up
        assert not comm.recover(0.1)


def test_unreachable_dashboard_is_reported() -> None:
    with link(**FAST, dashboard_port=1) as (emu, comm):
        emu.raise_protective_stop()
        assert wait_for(lambda: len(comm.faults()) >= 2, 2.0)
        kinds = [f.kind for f in comm.faults()]
        assert kinds == [FaultKind.PROTECTIVE_STOP, FaultKind.UNLOCK_FAILED]
        assert "dashboard" in comm.faults()[1].message
        assert not comm.recover(0.1)


def raw_client(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
    sock.recv(4096)
    return sock


def test_emulator_protective_stops_when_starved_while_moving() -> None:
    with emulator(starve_limit=0.1) as emu, raw_client(emu.port) as sock:
        sock.sendall(format_speedj([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]).encode())
        assert wait_for(lambda: emu.state().safety_mode == 3, 1.0)
        assert "starved" in emu.pstop_reasons[0]


def test_emulator_protective_stops_at_a_joint_limit() -> None:
    q0 = UR5_DEFAULT.q_ref.copy()
    q0[2] = UR5_DEFAULT.angles_high[2] - 0.01
    with emulator(limits="ur5-default", q0=q0, starve_limit=10.0) as emu:
        with raw_client(emu.port) as sock:
            sock.sendall(format_speedj([0.0, 0.0, 0.3, 0.0, 0.0, 0.0]).encode())
            assert wait_for(lambda: emu.state().safety_mode == 3, 1.0)
        assert "joint 2" in emu.pstop_reasons[0] and "limit" in emu.pstop_reasons[0]


def test_emulator_ignores_and_logs_other_urscript() -> None:
    with emulator() as emu, raw_client(emu.port) as sock:
        sock.sendall(b"servoj([0,0,0,0,0,0], t=0.008)\npopup('hello')\n")
        assert wait_for(lambda: len(emu.commands()) == 2, 1.0)
        assert [c.kind for c in emu.commands()] == ["other", "other"]
        assert not any(c.accepted for c in emu.commands())
        np.testing.assert_allclose(emu.state().qd_target, 0.0)


def test_control_channel_injects_faults() -> None:
    from ppor.ur5.link.dashboard import DashboardClient

    with link(**FAST) as (emu, comm):
        client = DashboardClient("127.0.0.1", emu.dashboard_port)
        try:
            assert client.command("emulator pstop") == "ok"
            assert wait_for(lambda: bool(comm.faults()), 0.5)
            assert comm.faults()[0].kind is FaultKind.PROTECTIVE_STOP
            assert client.command("emulator bogus").startswith("emulator: unknown fault")
            assert '"gaps"' in client.command("emulator stats")
        finally:
            client.close()


@pytest.mark.parametrize("kind", ["pstop", "stall", "truncate", "garbage"])
def test_the_emulator_times_each_fault_from_where_a_client_could_first_see_it(kind: str) -> None:
    # bench ur5-link's end-to-end stop runs from this moment; here only its order is checked
    with link(**FAST) as (emu, comm):
        keep_moving(comm, 0.1)
        since = time.monotonic()
        emu.inject(kind, 0.4 if kind == "stall" else None)
        assert wait_for(lambda: bool(comm.faults()), 0.5)
        assert emu.wait_command("stopj", since, 2.0) is not None
        wire = emu.fault_on_wire(since, kind)
        assert wire is not None
        sent = [t for _, t, _ in emu.packets_sent()]
        stop = emu.wait_command("stopj", since, 0.0)
        assert wire in sent and stop is not None
        if kind == "stall":  # the stream's last packet before the silence the stopj answers
            assert not [t for t in sent if wire < t <= stop.t]
        else:
            assert wire >= since
        if kind == "truncate":  # the packet after the short one: it is what shows it short
            (bad,) = [t for t in emu._malformed_sent if t >= since]
            assert wire == min(t for t in sent if t > bad)
        response = emu.stop_response(since, kind)
        stop = emu.wait_command("stopj", max(wire, since), 0.0)
        assert response is not None and stop is not None and response == stop.t - wire
        if kind == "stall":  # no stop before the link could know: its limit has passed
            assert response >= comm.stale_after()
    assert emu.fault_on_wire(since, "drop") is None
