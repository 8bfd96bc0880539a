"""The UR5-2D reacher env: API, determinism, reward, resets, sanitising and safety."""

from __future__ import annotations

import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from ppor.ur5.sim.arm import SafetyMode, SimulatedArm
from ppor.ur5.sim.kinematics import forward_position
from ppor.ur5.sim.reacher import (
    DT,
    ENV_ID,
    EPISODE_STEPS,
    UR5Reacher2D,
    make_ur5_reacher,
    precision_reward,
    reset_move_time,
    sample_target,
)
from ppor.ur5.sim.safety import SafetyFault, sanitize_action
from ppor.ur5.sim.setups import UR5_DEFAULT

BOX_LOW, BOX_HIGH = UR5_DEFAULT.end_effector_low, UR5_DEFAULT.end_effector_high


class RecordingArm(SimulatedArm):
    """A real SimulatedArm that also keeps every speedj it was sent."""

    def __init__(self) -> None:
        super().__init__()
        self.speedj_calls: list[np.ndarray] = []

    def speedj(self, qd: Sequence[float], a: float, t_min: float) -> None:
        self.speedj_calls.append(np.array(qd, dtype=float))
        super().speedj(qd, a, t_min)


def test_gymnasium_check_env_passes() -> None:
    check_env(make_ur5_reacher(seed=0), skip_render_check=True)


def test_registered_id_makes_the_env() -> None:
    env = gym.make(f"ppor.ur5.sim.reacher:{ENV_ID}")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8,) and obs.dtype == np.float32
    assert isinstance(env.unwrapped, UR5Reacher2D)


def test_spaces_and_episode_length() -> None:
    env = make_ur5_reacher(seed=1)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert env.observation_space.shape == (8,) and env.observation_space.dtype == np.float32
    obs, info = env.reset()
    assert "is_success" not in info
    for i in range(EPISODE_STEPS):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (i == EPISODE_STEPS - 1)
        assert env.observation_space.contains(obs)
    assert {"clipped_actions", "refused_actions", "safety_overrides"} <= info.keys()


def test_observation_is_sensact_layout() -> None:
    env = make_ur5_reacher(seed=2)
    env.reset()
    action = np.array([0.5, -0.25], np.float32)
    obs, _, _, _, info = env.step(action)
    state = env.unwrapped.arm.state()
    ee = forward_position(state.q_actual)[1:]
    assert np.allclose(obs[0:2], state.q_actual[1:3], atol=1e-6)
    assert np.allclose(obs[2:4], state.qd_actual[1:3] / 0.3, atol=1e-5)
    assert np.allclose(obs[4:6], ee - env.unwrapped.target, atol=1e-6)
    assert np.allclose(obs[6:8], action)
    assert info["distance"] == pytest.approx(np.linalg.norm(ee - env.unwrapped.target))


def test_seeded_runs_repeat_exactly() -> None:
    def run(seed: int) -> list[np.ndarray]:
        env = make_ur5_reacher(seed=seed)
        out = [env.reset()[0]]
        rng = np.random.default_rng(7)
        for _ in range(2 * EPISODE_STEPS + 5):
            obs, reward, _, truncated, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            out += [obs, np.array([reward])]
            if truncated:
                out.append(env.reset()[0])
        return out

    a, b, c = run(5), run(5), run(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_precision_reward_hand_cases() -> None:
    scale = DT / 0.008  # = 5
    assert precision_reward(0.0) == pytest.approx(1.0 * scale)
    assert precision_reward(0.1) == pytest.approx((-0.1 + math.exp(-1.0)) * scale)
    assert precision_reward(0.2) == pytest.approx((-0.2 + math.exp(-4.0)) * scale)
    assert precision_reward(1.0) == pytest.approx((-1.0 + math.exp(-100.0)) * scale)
    assert precision_reward(0.05, dt=0.008) == pytest.approx(-0.05 + math.exp(-0.25))


def test_reward_matches_the_distance_to_the_target() -> None:
    env = make_ur5_reacher(seed=3)
    env.reset()
    _, reward, _, _, info = env.step(np.zeros(2, np.float32))
    assert reward == pytest.approx(precision_reward(info["distance"]))


class _SpeedLog(SimulatedArm):
    """A SimulatedArm that keeps each tick's fastest target and actual joint speed."""

    def __init__(self) -> None:
        super().__init__()
        self.peaks: list[float] = []

    def tick(self):  # noqa: ANN201 - the base's ArmState
        s = super().tick()
        self.peaks.append(max(np.abs(s.qd_target).max(), np.abs(s.qd_actual).max()))
        return s

    def advance(self, n: int):  # noqa: ANN201
        for _ in range(n):
            s = self.tick()
        return s


def test_a_reset_from_far_away_keeps_the_reset_speed_limit() -> None:
    """SenseAct's 2 s movej would take a joint 1.2 rad away at 0.74 rad/s: the reset
    takes longer instead, at reset_speed_limit, and still ends at rest on q_ref."""
    limit = UR5_DEFAULT.reset_speed_limit
    assert reset_move_time(UR5_DEFAULT.q_ref, UR5_DEFAULT.q_ref + 0.8, 1.4, limit) == 2.0
    far = UR5_DEFAULT.q_ref + np.array([0.0, 0.0, 1.2, 0.0, 0.0, 0.0])
    t = reset_move_time(far, UR5_DEFAULT.q_ref, 1.4, limit)
    assert t == pytest.approx(1.2 / limit + limit / 1.4)
    arm = _SpeedLog()
    env = make_ur5_reacher(seed=5, arm=arm)
    env.reset()
    arm.movej(far, a=1.4, v=1.05, t=4.0)  # as a policy that drove the elbow to a limit
    arm.advance(round(4.5 / 0.008))
    arm.peaks.clear()
    env.reset()
    assert max(arm.peaks) == pytest.approx(limit, abs=1e-9)
    assert env.unwrapped.last_reset_ticks == 62 + int(round(1.5 * t / 0.008, 6))
    state = arm.state()
    assert np.abs(state.q_actual - UR5_DEFAULT.q_ref).max() < 1e-6 and not state.qd_target.any()


def test_zero_reset_runs_in_controller_time_and_targets_lie_in_the_buffered_box() -> None:
    env = make_ur5_reacher(seed=4)
    env.reset()
    for _ in range(20):
        env.step(np.ones(2, np.float32))
    t0 = env.unwrapped.arm.state().time
    env.reset()
    state = env.unwrapped.arm.state()
    assert env.unwrapped.last_reset_ticks == 437
    assert state.time - t0 == pytest.approx(437 * 0.008)
    assert np.abs(state.q_actual - UR5_DEFAULT.q_ref).max() < 1e-6
    assert not state.qd_target.any()
    rng = np.random.default_rng(0)
    buf = UR5_DEFAULT.box_bound_buffer
    for _ in range(200):
        q, xyz = sample_target(rng)
        assert np.all(xyz >= BOX_LOW + buf) and np.all(xyz <= BOX_HIGH - buf)
        assert np.array_equal(q[[0, 3, 4, 5]], UR5_DEFAULT.q_ref[[0, 3, 4, 5]])


def test_sanitize_action_clips_and_refuses() -> None:
    lo, hi = -np.ones(2), np.ones(2)
    assert sanitize_action(np.array([0.5, -0.5]), lo, hi)[1:] == (False, False)
    a, clipped, refused = sanitize_action(np.array([3.0, -0.5]), lo, hi)
    assert clipped and not refused and np.array_equal(a, [1.0, -0.5])
    for bad in ([np.nan, 0.0], [0.0, np.inf], [1.0, 2.0, 3.0]):
        a, clipped, refused = sanitize_action(np.array(bad), lo, hi)
        assert refused and np.array_equal(a, [0.0, 0.0])


def test_nan_and_out_of_range_actions_never_reach_the_arm() -> None:
    arm = RecordingArm()
    env = make_ur5_reacher(seed=5, arm=arm)
    env.reset()
    arm.speedj_calls.clear()
    actions = [[np.nan, 0.2], [5.0, -7.0], [np.inf, -np.inf], [0.3, 0.3], [-1e9, 1e9]]
    for action in actions:
        obs, _, _, _, info = env.step(np.array(action, np.float32))
        assert np.all(np.isfinite(obs))
    assert info["refused_actions"] == 2 and info["clipped_actions"] == 2
    sent = np.array(arm.speedj_calls)
    assert np.all(np.isfinite(sent))
    assert np.abs(sent).max() <= UR5_DEFAULT.speed_max + 1e-12
    assert np.array_equal(sent[0], np.zeros(6))  # refused -> stand still
    assert np.allclose(sent[1][1:3], [0.3, -0.3]) or info["safety_overrides"] > 0


def _box_excursion(env: gym.Env) -> float:
    p = forward_position(env.unwrapped.arm.state().q_actual)
    return float(np.maximum(np.maximum(BOX_LOW - p, p - BOX_HIGH), 0.0).max())


def test_safety_keeps_the_flange_in_the_box_for_10000_steps() -> None:
    env = make_ur5_reacher(seed=6)
    env.reset()
    rng = np.random.default_rng(6)
    corners = [np.array(c, float) for c in [(1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (0, -1)]]
    held, episode, worst, overrides = corners[0], 0, 0.0, 0
    for _ in range(10_000):
        if episode % 3 == 2:  # random actions, some of them garbage
            garbage = rng.choice([np.nan, np.inf, 1e6, -1e6], 2)
            action = rng.uniform(-1, 1, 2) if rng.random() < 0.9 else garbage
        else:  # an extreme action held for the whole episode, with some noise
            action = held + (rng.normal(0, 0.5, 2) if rng.random() < 0.1 else 0.0)
        _, _, _, truncated, info = env.step(action.astype(np.float32))
        worst = max(worst, _box_excursion(env))
        if truncated:
            env.reset()
            episode += 1
            held = corners[rng.integers(len(corners))]
        overrides = info["safety_overrides"]
    assert worst < 0.01
    assert overrides > 100  # the walls were really hit


def test_joint_limit_override_reverses_the_joint() -> None:
    # Start just past the shoulder's upper limit (-60 deg) with the flange inside the box.
    q0 = UR5_DEFAULT.q_ref.copy()
    q0[1] = UR5_DEFAULT.angles_high[1] + 0.01
    q0[2] = -1.7655
    p0 = forward_position(q0)
    assert np.all(p0 >= BOX_LOW + 0.02) and np.all(p0 <= BOX_HIGH - 0.02)
    env = make_ur5_reacher(seed=7, arm=SimulatedArm(q0))
    env.unwrapped.clock.start()  # no reset: the arm starts at rest at q0
    kinds = []
    for _ in range(10):  # the agent pushes the shoulder further out of range
        _, _, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
        kinds.append(info["safety_override"])
    assert kinds[0] == "joint_reverse"
    assert env.unwrapped.arm.state().q_target[1] < q0[1]


def test_protective_stop_is_waited_out_and_unlocked() -> None:
    env = make_ur5_reacher(seed=8)
    env.reset()
    arm = env.unwrapped.arm
    arm.protective_stop()
    modes = []
    for _ in range(80):  # 3.2 s
        env.step(np.ones(2, np.float32))
        modes.append(arm.state().safety_mode)
    assert modes[0] == SafetyMode.PROTECTIVE_STOP
    assert modes[-1] == SafetyMode.NORMAL
    stopped = modes.count(SafetyMode.PROTECTIVE_STOP) * DT
    assert 2.0 <= stopped <= 2.2


def test_fatal_safety_modes_raise() -> None:
    env = make_ur5_reacher(seed=9)
    env.reset()
    env.unwrapped.arm.set_safety_mode(SafetyMode.SYSTEM_EMERGENCY_STOP)
    env.step(np.zeros(2, np.float32))  # the mode shows in the next state packet
    with pytest.raises(SafetyFault):
        env.step(np.zeros(2, np.float32))


def test_realtime_mode_paces_steps_and_reports_jitter() -> None:
    env = make_ur5_reacher(seed=10, clock="realtime", episode_steps=1000)
    env.unwrapped.clock.start()  # skip the 3.5 s paced reset: the arm starts at rest at q_ref
    env.unwrapped.clock.reset_stats()
    for _ in range(25):
        env.step(np.zeros(2, np.float32))
    stats = env.unwrapped.clock.stats()
    assert stats.count == 25
    assert stats.mean == pytest.approx(DT, rel=0.25)
    assert stats.jitter_max >= stats.jitter_p99 >= stats.jitter_p50 >= 0.0
