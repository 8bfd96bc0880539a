"""The controller-level arm: speedj, stopj, movej, speed limits and safety modes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppor.ur5.sim.arm import (
    JOINT_SPEED_LIMIT,
    STOP_DECELERATION,
    TICK,
    ArmState,
    SafetyMode,
    SimulatedArm,
)
from ppor.ur5.sim.kinematics import tool_vector
from ppor.ur5.sim.setups import UR5_DEFAULT


def _run(arm: SimulatedArm, seconds: float) -> list[ArmState]:
    return [arm.tick() for _ in range(round(seconds / TICK))]


def test_tick_advances_exactly_one_tick_and_state_does_not_step() -> None:
    arm = SimulatedArm()
    s0 = arm.state()
    assert s0.time == 0.0 and s0.safety_mode == 1 and s0.robot_mode == 7
    assert np.allclose(s0.q_actual, UR5_DEFAULT.q_ref)
    s1 = arm.tick()
    assert s1.time == pytest.approx(TICK)
    assert arm.state() is s1 and arm.state().time == s1.time
    for field in ("q_actual", "qd_actual", "q_target", "qd_target"):
        assert getattr(s1, field).shape == (6,)
    assert s1.tool_vector_actual.shape == (6,) and s1.tool_vector_target.shape == (6,)


def test_tool_vectors_are_the_flange_pose() -> None:
    arm = SimulatedArm()
    arm.speedj([0.2, -0.3, 0.3, 0.4, -0.2, 0.5], 1.4, 0.008)
    state = _run(arm, 0.5)[-1]
    assert np.allclose(state.tool_vector_target, tool_vector(state.q_target), atol=1e-9)
    assert np.allclose(state.tool_vector_actual, tool_vector(state.q_actual), atol=1e-9)


def test_speedj_respects_the_acceleration_limit_and_reaches_the_speed() -> None:
    arm = SimulatedArm()
    a = 1.4
    qd = np.array([0.0, 0.3, -0.2, 0.0, 0.1, 0.0])
    arm.speedj(qd, a, 0.008)
    states = _run(arm, 0.5)
    qd_t = np.array([s.qd_target for s in [arm.state()] * 0 + states])
    steps = np.diff(np.vstack([np.zeros(6), qd_t]), axis=0)
    # Leading axis accelerates at exactly a, never more.
    assert np.abs(steps).max(axis=1).max() <= a * TICK + 1e-12
    assert np.allclose(np.abs(steps[0]).max(), a * TICK)
    # Takes 0.3 / 1.4 s to reach the speed, then holds it (target held past t_min).
    assert np.allclose(states[-1].qd_target, qd)
    t_reach = next(s.time for s in states if np.allclose(s.qd_target, qd))
    assert t_reach == pytest.approx(0.3 / a, abs=TICK)
    # The physics follows the target.
    assert np.abs(states[-1].qd_actual - qd).max() < 1e-9
    assert np.abs(states[-1].q_actual - states[-1].q_target).max() < 1e-9


def test_the_servo_follows_the_target_and_never_outruns_it() -> None:
    """Random speedj sequences on all six joints (reversals, holds of 1 to 20 commands):
    q_actual is q_target at every tick, and no joint ever moves faster than its target's
    fastest speed within the tick and the one before (a lagging servo catching up would)."""
    rng = np.random.default_rng(7)
    arm = SimulatedArm()
    speed = 0.3
    worst_err, worst_ratio, prev = 0.0, 0.0, arm.state()
    for _ in range(120):
        qd = speed * rng.choice([-1.0, -0.5, 0.0, 0.5, 1.0], size=6)
        arm.speedj(qd, float(rng.choice([0.5, 1.4, 3.0])), 0.008)
        for _ in range(5 * int(rng.integers(1, 21))):
            s = arm.tick()
            bound = np.maximum(np.abs(s.qd_target), np.abs(prev.qd_target))
            worst_ratio = max(worst_ratio, float((np.abs(s.qd_actual) - bound).max()))
            worst_err = max(worst_err, float(np.abs(s.q_actual - s.q_target).max()))
            prev = s
    assert worst_err < 1e-9
    assert worst_ratio <= 1e-12


def test_stopj_decelerates_to_rest_at_the_given_rate() -> None:
    arm = SimulatedArm()
    arm.speedj([0, 0.3, -0.3, 0, 0, 0], 1.4, 0.008)
    _run(arm, 0.5)
    arm.stopj(2.0)
    states = _run(arm, 0.5)
    speeds = np.array([np.abs(s.qd_target).max() for s in states])
    assert np.all(np.diff(speeds) <= 1e-12)  # monotone deceleration
    assert np.all(np.abs(np.diff(speeds)) <= 2.0 * TICK + 1e-12)
    t_stop = next(s.time for s in states if not s.qd_target.any()) - (states[0].time - TICK)
    assert t_stop == pytest.approx(0.3 / 2.0, abs=TICK)
    assert np.abs(states[-1].qd_actual).max() < 1e-3


def test_movej_reaches_the_target_in_time_t() -> None:
    arm = SimulatedArm()
    goal = UR5_DEFAULT.q_ref + np.array([0.1, -0.3, 0.4, 0.2, -0.1, 0.3])
    arm.movej(goal, a=1.4, v=1.05, t=2.0)
    states = _run(arm, 2.5)
    at_goal = [s for s in states if np.array_equal(s.q_target, goal)]
    assert at_goal and at_goal[0].time == pytest.approx(2.0, abs=1e-9)
    before = [s for s in states if s.time < 2.0 - 1e-9]
    assert not any(np.array_equal(s.q_target, goal) for s in before)
    assert np.abs(states[-1].q_actual - goal).max() < 1e-4
    assert not states[-1].qd_target.any()
    # The move is synchronised: the target moves on the straight joint-space line.
    mid = states[len(before) // 2].q_target - UR5_DEFAULT.q_ref
    direction = goal - UR5_DEFAULT.q_ref
    assert np.allclose(mid / np.linalg.norm(mid), direction / np.linalg.norm(direction))


def test_movej_without_t_uses_a_and_v() -> None:
    arm = SimulatedArm()
    goal = UR5_DEFAULT.q_ref + np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    arm.movej(goal, a=1.0, v=0.5)
    states = _run(arm, 3.0)
    peak = max(np.abs(s.qd_target).max() for s in states)
    assert peak == pytest.approx(0.5, abs=1e-9)
    t_done = next(s.time for s in states if np.array_equal(s.q_target, goal))
    assert t_done == pytest.approx(1.0 / 0.5 + 0.5 / 1.0, abs=TICK)


def test_movej_while_moving_brakes_first() -> None:
    arm = SimulatedArm()
    arm.speedj([0, 0.3, 0, 0, 0, 0], 1.4, 0.008)
    _run(arm, 0.5)
    arm.movej(UR5_DEFAULT.q_ref, a=1.4, t=2.0)
    states = _run(arm, 3.0)
    jumps = np.abs(np.diff([s.qd_target for s in states], axis=0)).max()
    assert jumps <= 1.4 * TICK * (1 + 1e-9)
    assert np.array_equal(states[-1].q_target, UR5_DEFAULT.q_ref)


def test_joint_speed_limits_hold() -> None:
    arm = SimulatedArm()
    arm.speedj([10.0, -10.0, 5.0, 0.0, 20.0, -1.0], 40.0, 0.008)
    states = _run(arm, 0.3)
    for s in states:
        assert np.all(np.abs(s.qd_target) <= JOINT_SPEED_LIMIT + 1e-12)
    # Scaled as a whole: the direction of the command is kept.
    cmd = np.array([10.0, -10.0, 5.0, 0.0, 20.0, -1.0])
    assert np.allclose(states[-1].qd_target, cmd / 20.0 * math.pi)
    assert np.abs(states[-1].qd_actual).max() <= math.pi * 1.02
    # A movej whose time is too short for the limits is slowed down instead.
    arm.stopj(40.0)
    _run(arm, 0.3)
    arm.movej(arm.state().q_target + np.array([3.0, 0, 0, 0, 0, 0]), a=40.0, t=0.5)
    states = _run(arm, 2.0)
    assert max(np.abs(s.qd_target).max() for s in states) <= math.pi + 1e-9


def test_protective_stop_holds_the_arm_and_ignores_commands() -> None:
    arm = SimulatedArm()
    arm.speedj([0, 0.3, 0, 0, 0, 0], 1.4, 0.008)
    _run(arm, 0.3)
    arm.protective_stop()
    assert arm.state().safety_mode == 3 or arm.tick().safety_mode == 3
    _run(arm, 0.2)
    held = arm.state().q_target.copy()
    arm.speedj([0, 0.3, 0, 0, 0, 0], 1.4, 0.008)
    arm.movej(UR5_DEFAULT.q_ref, t=1.0)
    states = _run(arm, 0.5)
    assert all(np.array_equal(s.q_target, held) for s in states)
    assert states[-1].safety_mode == SafetyMode.PROTECTIVE_STOP
    assert arm.unlock_protective_stop()
    assert arm.tick().safety_mode == SafetyMode.NORMAL
    arm.speedj([0, 0.3, 0, 0, 0, 0], 1.4, 0.008)
    assert _run(arm, 0.1)[-1].qd_target[1] > 0


def test_emergency_stop_cannot_be_unlocked_like_a_protective_stop() -> None:
    arm = SimulatedArm()
    arm.set_safety_mode(SafetyMode.ROBOT_EMERGENCY_STOP)
    assert not arm.unlock_protective_stop()
    arm.speedj([0, 0.3, 0, 0, 0, 0], 1.4, 0.008)
    state = _run(arm, 0.2)[-1]
    assert state.safety_mode == 7 and not state.qd_target.any()
    arm.set_safety_mode(SafetyMode.NORMAL)
    arm.speedj([0, 0.3, 0, 0, 0, 0], 1.4, 0.008)
    assert _run(arm, 0.1)[-1].qd_target[1] > 0


@pytest.mark.parametrize(
    "call",
    [
        lambda arm: arm.speedj([float("nan")] * 6, 1.4, 0.008),
        lambda arm: arm.speedj([0.0] * 5, 1.4, 0.008),
        lambda arm: arm.speedj([0.0] * 6, -1.0, 0.008),
        lambda arm: arm.stopj(float("inf")),
        lambda arm: arm.movej([0.0] * 6, t=-1.0),
        lambda arm: arm.set_target([1.0]),
    ],
)
def test_malformed_commands_are_rejected(call) -> None:
    arm = SimulatedArm()
    with pytest.raises(ValueError):
        call(arm)


def test_set_target_moves_the_marker() -> None:
    arm = SimulatedArm()
    arm.set_target([0.1, 0.2, 0.7])
    assert np.allclose(arm.target, [0.1, 0.2, 0.7])
    arm.set_target([0.3, 0.8])
    assert np.allclose(arm.target, [0.1, 0.3, 0.8])


def test_advance_equals_ticks_and_runs_repeat_exactly() -> None:
    def run(use_advance: bool) -> ArmState:
        arm = SimulatedArm(seed=3)
        arm.speedj([0.1, 0.3, -0.3, 0.2, 0.1, -0.1], 1.4, 0.008)
        if use_advance:
            arm.advance(50)
        else:
            _run(arm, 50 * TICK)
        arm.stopj(2.0)
        return arm.advance(40) if use_advance else _run(arm, 40 * TICK)[-1]

    a, b, c = run(True), run(False), run(True)
    for field in ("q_actual", "qd_actual", "q_target", "tool_vector_actual"):
        assert np.array_equal(getattr(a, field), getattr(b, field))
        assert np.array_equal(getattr(a, field), getattr(c, field))


def _speedj_sequence(arm: SimulatedArm, seed: int, hard: bool) -> list[ArmState]:
    """Random speedj commands held 1 to 20 steps; ``hard``: fast, at up to 40 rad/s^2, so
    joints reach their torque limits."""
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(60):
        if hard:
            arm.speedj(rng.uniform(-3.0, 3.0, 6), float(rng.choice([1.4, 10.0, 40.0])), 0.008)
        else:
            qd = 0.3 * rng.choice([-1.0, -0.5, 0.0, 0.5, 1.0], size=6)
            arm.speedj(qd, float(rng.choice([0.5, 1.4, 3.0])), 0.008)
        states += _run(arm, 5 * int(rng.integers(1, 21)) * TICK)
    return states


def test_the_playback_is_the_physics_to_rounding() -> None:
    """Within the torque limits the physics step lands on the reference, so playing the
    reference back gives the physics' q_actual and qd_actual, with no physics step run."""
    played, physics = SimulatedArm(), SimulatedArm(playback=False)
    a, b = _speedj_sequence(played, 5, hard=False), _speedj_sequence(physics, 5, hard=False)
    assert played.physics_ticks == 0 and physics.playback_ticks < 5
    assert max(np.abs(x.q_actual - y.q_actual).max() for x, y in zip(a, b, strict=True)) < 1e-12
    assert max(np.abs(x.qd_actual - y.qd_actual).max() for x, y in zip(a, b, strict=True)) < 1e-10


def test_a_tick_at_a_torque_limit_is_the_physics() -> None:
    """A tick whose feed-forward would reach a limit runs the servo physics, and the arm
    plays back again once it is back on its reference: the same motion as physics alone."""
    played, physics = SimulatedArm(), SimulatedArm(playback=False)
    a, b = _speedj_sequence(played, 6, hard=True), _speedj_sequence(physics, 6, hard=True)
    assert played.physics_ticks > 0 and played.playback_ticks > played.physics_ticks
    lag = max(np.abs(s.q_actual - s.q_target).max() for s in b)
    assert lag > 1e-3  # the limits were reached: the arm fell behind its target
    assert max(np.abs(x.q_actual - y.q_actual).max() for x, y in zip(a, b, strict=True)) < 1e-8
    assert max(np.abs(x.qd_actual - y.qd_actual).max() for x, y in zip(a, b, strict=True)) < 1e-6


def test_a_run_of_ticks_is_tick_by_tick_through_every_mode() -> None:
    """advance(n) plays back runs of ticks at once; each command, a stop coming to rest, a
    movej from far away and a torque limit on the way give the same numbers bit for bit."""

    def run(use_advance: bool) -> tuple[list[ArmState], SimulatedArm]:
        arm = SimulatedArm(seed=4)
        step = arm.advance if use_advance else (lambda n: _run(arm, n * TICK)[-1])
        rng = np.random.default_rng(1)
        out = []
        for _ in range(7):  # the sixth command reaches a torque limit
            arm.speedj(rng.uniform(-3.0, 3.0, 6), float(rng.choice([1.4, 10.0, 40.0])), 0.008)
            out.append(step(5 * int(rng.integers(1, 21))))
        arm.stopj(2.0)
        out.append(step(163))
        arm.movej(UR5_DEFAULT.q_ref, a=1.4, v=1.05, t=2.0)
        out.append(step(299))
        out.append(step(370))
        return out, arm

    (a, arm), (b, _) = run(True), run(False)
    assert arm.physics_ticks > 0 and arm.playback_ticks > arm.physics_ticks
    for x, y in zip(a, b, strict=True):
        for field in ("time", "q_actual", "qd_actual", "q_target", "qd_target", "qdd_target"):
            assert np.array_equal(getattr(x, field), getattr(y, field)), field
    assert np.array_equal(a[-1].q_target, UR5_DEFAULT.q_ref) and not a[-1].qd_actual.any()


def test_the_controllers_own_safety_protective_stops_the_simulated_arm() -> None:
    """With the controller's checks (the emulator's), a joint driven past its limit and a
    speedj left without commands while moving each protective-stop the arm; without them the
    arm, as the reacher's fast path has it, goes on."""
    from ppor.ur5.sim.controller_safety import ControllerSafety, joint_limits

    _, high = joint_limits("ur5-default")
    arm = SimulatedArm(controller=ControllerSafety("ur5-default", starve_limit=10.0))
    to_limit = (high[1] - UR5_DEFAULT.q_ref[1]) / 0.3
    for _ in range(round((to_limit + 0.5) / 0.04)):  # a speedj every 40 ms, as the reacher
        arm.speedj([0, 0.3, 0, 0, 0, 0], 1.4, 0.008)
        state = arm.advance(5)
    assert state.safety_mode == SafetyMode.PROTECTIVE_STOP
    assert arm.pstop_reasons and "joint 1" in arm.pstop_reasons[0]
    # it stopped on the tick after the limit, braking at the stop's deceleration
    assert arm.state().q_actual[1] < high[1] + 0.3 * TICK + 0.3**2 / (2 * STOP_DECELERATION)

    starved = SimulatedArm(controller=ControllerSafety("physical", starve_limit=0.2))
    starved.speedj([0, 0.3, -0.3, 0, 0, 0], 1.4, 0.008)
    states = _run(starved, 0.4)
    stop = next(s for s in states if s.safety_mode == SafetyMode.PROTECTIVE_STOP)
    assert 0.2 < stop.time <= 0.2 + 2 * TICK and "starved" in starved.pstop_reasons[0]

    free = SimulatedArm()
    free.speedj([0, 0.3, 0, 0, 0, 0], 1.4, 0.008)
    assert free.advance(round((to_limit + 0.5) / TICK)).safety_mode == SafetyMode.NORMAL
