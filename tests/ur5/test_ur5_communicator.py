"""The communicator against the emulator over real TCP: layouts, the command stream, resets."""

from __future__ import annotations

import time

import numpy as np
import pytest
from ur5_link_support import TICK, emulator, free_port, link, wait_for

from ppor.ur5.link.comm_process import ProcessCommunicator
from ppor.ur5.link.communicator import FaultKind, LinkConfig, LinkError, UR5Communicator
from ppor.ur5.link.dashboard import DashboardClient, DashboardError, ProtectiveStopPolicy
from ppor.ur5.sim.setups import UR5_DEFAULT


@pytest.mark.parametrize(
    ("firmware", "size"),
    [("3.0", 1044), ("3.3", 1060), ("3.5", 1108), ("3.15", 1116), ("5.4", 1116), ("5.12", 1196)],
)
def test_layout_is_detected_from_the_stream(firmware: str, size: int) -> None:
    with link({"firmware": firmware}) as (emu, comm):
        state = comm.state()
        assert state is not None and state.message_size == size
        assert comm.stats.packet_size == size
        np.testing.assert_allclose(state.q_actual, UR5_DEFAULT.q_ref, atol=1e-6)
        assert state.safety_mode == 1 and state.robot_mode == 7
        assert comm.healthy() and comm.faults() == []


def test_mismatched_firmware_never_yields_a_state() -> None:
    with emulator(firmware="3.5") as emu:
        config = LinkConfig(
            port=emu.port, dashboard_port=emu.dashboard_port, firmware="3.2", reconnect=False
        )
        with pytest.raises(LinkError, match="1108-byte packets, but firmware 3.2 with 1060"):
            UR5Communicator(config).start(wait=0.5)


def test_speedj_is_sent_on_every_tick() -> None:
    with link() as (emu, comm):
        qd = [0.0, 0.2, -0.2, 0.0, 0.0, 0.0]
        since = time.monotonic()
        assert comm.speedj(qd, 1.4, 0.008)
        time.sleep(0.4)
        cmds = emu.commands(since)
        assert {c.kind for c in cmds} == {"speedj"}
        assert all(c.accepted for c in cmds)
        # One command answers each state packet: ~50 in 0.4 s (tolerant of a loaded host).
        assert len(cmds) >= 35
        seqs = [c.packet_seq for c in cmds]
        assert len(set(seqs)) >= 0.9 * len(seqs)
        gaps = np.diff([c.t for c in cmds])
        assert np.median(gaps) == pytest.approx(TICK, abs=0.002)
        state = comm.state()
        assert state is not None
        np.testing.assert_allclose(state.qd_actual, qd, atol=0.01)


def test_stale_action_turns_into_stopj() -> None:
    with link(speedj_timeout=0.15) as (emu, comm):
        since = time.monotonic()
        comm.speedj([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])
        first_stop = emu.wait_command("stopj", since, 1.0)
        assert first_stop is not None
        assert first_stop.line == "stopj(3.0)"
        assert 0.13 <= first_stop.t - since <= 0.25
        assert wait_for(lambda: float(np.abs(emu.state().qd_actual).max()) < 1e-3, 1.0)
        assert comm.faults() == []  # a stale action is normal operation, not a fault


def test_movej_is_sent_once_and_reaches_the_goal() -> None:
    with link() as (emu, comm):
        goal = UR5_DEFAULT.q_ref + np.array([0.0, 0.1, -0.1, 0.0, 0.0, 0.0])
        since = time.monotonic()
        assert comm.movej(goal, 1.4, 1.05, 0.5)

        def arrived() -> bool:
            state = comm.state()
            return state is not None and np.allclose(state.q_actual, goal, atol=2e-3)

        assert wait_for(arrived, 2.0)
        assert [c.kind for c in emu.commands(since)] == ["movej"]


def test_stopj_repeats_and_is_always_accepted() -> None:
    with link() as (emu, comm):
        since = time.monotonic()
        comm.stopj(2.0)
        time.sleep(0.1)
        cmds = emu.commands(since)
        assert len(cmds) >= 5
        assert {c.line for c in cmds} == {"stopj(2.0)"}


def test_non_finite_action_is_refused() -> None:
    with link() as (emu, comm):
        since = time.monotonic()
        assert not comm.speedj([0.0, float("nan"), 0.0, 0.0, 0.0, 0.0])
        time.sleep(0.05)
        assert not any(c.kind == "speedj" for c in emu.commands(since))


@pytest.mark.parametrize("kind", [UR5Communicator, ProcessCommunicator])
def test_unreachable_controller_is_a_clear_error(
    kind: type[UR5Communicator] | type[ProcessCommunicator],
) -> None:
    """The same error from the thread and from the link process."""
    port = free_port()
    comm = kind(LinkConfig(port=port, reconnect=False))
    with pytest.raises(LinkError, match=f"no state from the UR controller at 127.0.0.1:{port}"):
        comm.start(wait=0.5)
    assert comm.faults()[0].kind is FaultKind.CONNECT_FAILED


def test_dashboard_answers_like_a_controller() -> None:
    with link() as (emu, _):
        client = DashboardClient("127.0.0.1", emu.dashboard_port)
        try:
            assert client.robotmode() == "Robotmode: RUNNING"
            assert client.safetymode() == "Safetymode: NORMAL"
            assert client.close_safety_popup() == "closing safety popup"
            assert client.command("power off") == "Powering off"
            assert client.robotmode() == "Robotmode: POWER_OFF"
            assert client.command("brake release").startswith("Cannot")
            assert client.command("power on") == "Powering on"
            assert client.command("brake release") == "Brake releasing"
            assert client.robotmode() == "Robotmode: RUNNING"
            assert client.command("load foo.urp").startswith("could not understand")
        finally:
            client.close()


def test_dashboard_unreachable_is_a_clear_error() -> None:
    client = DashboardClient("127.0.0.1", free_port(), timeout=0.5)
    with pytest.raises(DashboardError, match="cannot reach the dashboard server"):
        client.robotmode()


def test_unlock_policy_gives_up_after_more_than_ten_stops_in_600_s() -> None:
    policy = ProtectiveStopPolicy()
    assert policy.unlock_delay_s == 2.0
    assert all(policy.record_stop(t * 50.0) for t in range(10))  # 10 stops in 450 s
    assert not policy.record_stop(500.0)  # the 11th within 600 s: give up
    spaced = ProtectiveStopPolicy()
    assert all(spaced.record_stop(t * 61.0) for t in range(30))  # never 11 within 600 s
