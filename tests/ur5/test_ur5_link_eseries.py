"""Newer controllers through the emulator over real TCP: CB3 3.15 and e-series 5.x layouts,
the 500 Hz stream, one command per 125 Hz control tick, and the faults on each."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import numpy as np
import pytest
from ur5_link_support import emulator, link, wait_for

from ppor.ur5.link.arm import LinkArm
from ppor.ur5.link.comm_process import ProcessCommunicator
from ppor.ur5.link.communicator import FaultKind, LinkConfig, LinkError, UR5Communicator
from ppor.ur5.link.emulator import UR5Emulator
from ppor.ur5.link.urscript import parse_command

MOVING = [0.0, 0.1, -0.1, 0.0, 0.0, 0.0]
FAST = {"unlock_delay": 0.2}


def keep_moving(comm: UR5Communicator | ProcessCommunicator, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        comm.speedj(MOVING)
        time.sleep(0.02)


@contextlib.contextmanager
def process_link(emu: UR5Emulator, **options: object) -> Iterator[ProcessCommunicator]:
    config = LinkConfig(port=emu.port, dashboard_port=emu.dashboard_port, **options)  # type: ignore[arg-type]
    comm = ProcessCommunicator(config, rt_priority=0).start(wait=5.0)
    try:
        yield comm
    finally:
        comm.close()


def test_eseries_streams_every_2_ms_of_controller_time() -> None:
    with link({"firmware": "5.12"}) as (emu, comm):
        assert emu.packet_size == 1196 and emu.period == pytest.approx(0.002)
        seq0, first, _ = comm.latest()
        assert wait_for(lambda: comm.stats.packets > seq0 + 100, 2.0)
        seq, state, _ = comm.latest()  # the packet count and the state it counts to
        assert state is not None and first is not None and state.message_size == 1196
        # controller time: 2 ms per packet, and every packet read
        assert round((state.time - first.time) / 0.002) == seq - seq0
        assert comm.stream_period == pytest.approx(0.002)
        assert comm.stale_after() == pytest.approx(0.025)
        assert state.safety_status == 1 and state.payload_mass == 0.0


@pytest.mark.parametrize("firmware", ["3.15", "5.12"])
def test_one_speedj_per_control_tick_whatever_the_stream_rate(firmware: str) -> None:
    with link({"firmware": firmware}) as (emu, comm):
        since = time.monotonic()
        assert comm.speedj(MOVING, 1.4, 0.008)
        time.sleep(0.5)
        cmds = [c for c in emu.commands(since) if c.kind == "speedj"]
        assert len(cmds) >= 15  # of 62 ticks; how regularly is bench ur5-link's to say
        # the emulator numbers its packets: a command every 4 at 500 Hz, every 1 at 125 Hz,
        # on average, never one a packet at 500 Hz (a tick a loaded host skips only widens
        # the mean gap; one late tick and the next on time can land a packet apart)
        per_tick = round(0.008 / emu.period)
        seqs = [c.packet_seq for c in cmds]
        assert (seqs[-1] - seqs[0]) / (len(seqs) - 1) >= 0.7 * per_tick
        assert {parse_command(c.line).t_min for c in cmds} == {0.008}  # type: ignore[union-attr]


def test_speedj_t_fits_a_longer_command_period() -> None:
    with link({"firmware": "5.12"}, command_period=0.016) as (emu, comm):
        since = time.monotonic()
        comm.speedj(MOVING, 1.4, 0.008)
        time.sleep(0.4)
        cmds = [c for c in emu.commands(since) if c.kind == "speedj"]
        seqs = [c.packet_seq for c in cmds]
        assert (seqs[-1] - seqs[0]) / (len(seqs) - 1) == pytest.approx(8, rel=0.3)
        assert {parse_command(c.line).t_min for c in cmds} == {0.016}  # type: ignore[union-attr]


def test_the_arm_samples_at_125_hz_on_a_500_hz_stream() -> None:
    with emulator(firmware="5.12") as emu, process_link(emu) as comm:
        arm = LinkArm(comm)
        t0 = arm.tick().time
        times = [arm.tick().time for _ in range(25)]
        # 8 ms of controller time apart, not one packet's 2 ms; a late sample (a loaded host)
        # is followed by an earlier one, back on the schedule. The first step can be shorter:
        # the schedule is the controller's 8 ms grid, which the first sample joins
        steps = np.diff([t0, *times])
        # 2 ms of slack, and 1e-9 for the float sum (0.722 - 0.532 < 0.19 failed at exactly 0.19)
        assert np.all(steps > 0) and times[-1] - times[0] >= 24 * 0.008 - 0.002 - 1e-9, steps
        assert np.sum(np.isclose(steps, 0.008)) >= len(steps) / 3, steps
        assert comm.stats.stream_period == pytest.approx(0.002)


def test_a_newer_minor_versions_longer_packet_is_read_by_its_prefix() -> None:
    with link({"firmware": "5.12", "packet_extra": 40}, firmware="5.12") as (emu, comm):
        state = comm.state()
        assert state is not None and state.message_size == 1236 == emu.packet_size
        assert state.safety_status == 1 and state.payload_mass is None
        assert comm.healthy() and comm.faults() == []


@pytest.mark.parametrize("firmware", ["3.15", "5.12"])
@pytest.mark.parametrize("comm_kind", ["thread", "process"])
@pytest.mark.parametrize("source", ["realtime", "rtde"])
def test_faults_stop_the_arm_on_every_layout(firmware: str, comm_kind: str, source: str) -> None:
    """p-stop, a stall, garbage and a dropped socket, in turn, on one link."""
    with emulator(firmware=firmware) as emu:
        options = {"port": emu.port, "dashboard_port": emu.dashboard_port, **FAST}
        options |= {"state": source, "rtde_port": emu.rtde_port}
        comm: UR5Communicator | ProcessCommunicator
        if comm_kind == "thread":
            comm = UR5Communicator(LinkConfig(**options)).start(wait=2.0)  # type: ignore[arg-type]
        else:
            comm = ProcessCommunicator(LinkConfig(**options), rt_priority=0).start(wait=5.0)  # type: ignore[arg-type]
        try:
            expected = [
                ("pstop", FaultKind.PROTECTIVE_STOP),
                ("stall", FaultKind.STALE_STREAM),
                ("garbage", FaultKind.MALFORMED_PACKET),
                ("drop", FaultKind.DISCONNECTED),
            ]
            for what, kind in expected:
                assert comm.recover(5.0), f"{firmware} {comm_kind}: no recovery before {what}"
                keep_moving(comm, 0.15)
                before = len(comm.faults())
                since = time.monotonic()

                def seen(before: int = before) -> bool:
                    return len(comm.faults()) > before

                if what == "stall":
                    emu.stop_streaming(0.3)
                else:
                    emu.inject(what)
                assert wait_for(seen, 2.0), what
                fault = comm.faults()[before]
                assert fault.kind is kind, (what, fault)
                if kind is not FaultKind.DISCONNECTED:
                    assert fault.stopj_sent_at is not None, what
                    assert emu.wait_command("stopj", since, 2.0) is not None, what
                # a faulted link refuses motion until the next reset
                assert not comm.speedj(MOVING)
                time.sleep(0.05)
                assert not any(c.kind == "speedj" for c in emu.commands(fault.detected_at + 0.02))
            assert comm.recover(5.0)
            assert comm.fatal is None
        finally:
            comm.close()


@pytest.mark.parametrize("firmware", ["3.15", "5.12"])
def test_states_from_rtde_commands_on_30003(firmware: str) -> None:
    with emulator(firmware=firmware) as emu:
        config = LinkConfig(
            port=emu.port, dashboard_port=emu.dashboard_port, state="rtde", rtde_port=emu.rtde_port
        )
        comm = UR5Communicator(config).start(wait=2.0)
        try:
            state = comm.state()
            assert state is not None and type(state).__name__ == "RtdeState"
            assert comm.controller_version == (*emu.version, 0, 0)[:4]
            assert comm.stream_period == pytest.approx(emu.period)
            since = time.monotonic()
            keep_moving(comm, 0.3)
            cmds = [c for c in emu.commands(since) if c.kind == "speedj"]
            assert len(cmds) >= 15 and all(c.accepted for c in cmds)
            np.testing.assert_allclose(comm.state().qd_actual, MOVING, atol=0.02)  # type: ignore[union-attr]
            assert comm.faults() == []
        finally:
            comm.close()


def test_auto_falls_back_to_realtime_without_rtde_and_rtde_alone_fails_clearly() -> None:
    with emulator(firmware="3.15", rtde_port=None) as emu:
        base = {"port": emu.port, "dashboard_port": emu.dashboard_port, "reconnect": False}
        from ur5_link_support import free_port

        dead = free_port()
        with UR5Communicator(LinkConfig(**base, state="auto", rtde_port=dead)).start() as comm:  # type: ignore[arg-type]
            state = comm.state()
            assert state is not None and state.message_size == 1116
        comm = UR5Communicator(LinkConfig(**base, state="rtde", rtde_port=dead))  # type: ignore[arg-type]
        with pytest.raises(LinkError, match=f"RTDE at 127.0.0.1:{dead}"):
            comm.start(wait=0.5)


def test_rtde_version_against_the_configured_firmware() -> None:
    with emulator(firmware="5.12") as emu:
        config = LinkConfig(
            port=emu.port,
            dashboard_port=emu.dashboard_port,
            state="rtde",
            rtde_port=emu.rtde_port,
            firmware="3.15",
            reconnect=False,
        )
        with pytest.raises(LinkError, match="runs software 5.12.0.0, but firmware 3.15"):
            UR5Communicator(config).start(wait=0.5)
