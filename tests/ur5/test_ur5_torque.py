"""The servos' feed-forward torque: the model's bound holds it, and the exact torque is the
physics step's."""

from __future__ import annotations

import mujoco
import numpy as np

from ppor.ur5.sim.model import SERVO_KV, TIMESTEP, TORQUE_LIMIT, load_model
from ppor.ur5.sim.torque import FeedForwardTorque


def _torque_model() -> tuple[mujoco.MjModel, FeedForwardTorque, np.ndarray]:
    model = load_model()
    h_damping = TIMESTEP * (np.array(SERVO_KV) + model.dof_damping)
    check = FeedForwardTorque(model, model.dof_armature + h_damping, np.array(TORQUE_LIMIT))
    return model, check, h_damping


def _random_states(rng: np.random.Generator, n: int):
    for _ in range(n):
        q = rng.uniform(-2 * np.pi, 2 * np.pi, 6)
        v = rng.uniform(-np.pi, np.pi, 6) * rng.uniform(0.0, 1.0)
        a = rng.uniform(-60.0, 60.0, 6) * rng.uniform(0.0, 1.0) ** 2
        yield q, v, a


def test_the_exact_torque_is_the_one_the_physics_step_applies() -> None:
    """(M + h D) a + bias - passive, as the arm's physics computes it from mj_step1, equals
    recursive Newton-Euler on the gravity-free model plus the diagonal terms."""
    model, check, h_damping = _torque_model()
    data = mujoco.MjData(model)
    out = np.zeros(6)
    for q, v, a in _random_states(np.random.default_rng(0), 200):
        data.qpos[:], data.qvel[:] = q, v
        mujoco.mj_step1(model, data)
        mujoco.mj_mulM(model, data, out, a)
        physics = out + h_damping * a + data.qfrc_bias - data.qfrc_passive
        assert np.allclose(check.torque(q, v, a), physics, rtol=1e-9, atol=1e-9)


def test_the_bound_holds_the_exact_torque_on_random_states() -> None:
    _, check, _ = _torque_model()
    worst = 0.0
    for q, v, a in _random_states(np.random.default_rng(1), 5000):
        exact = np.abs(check.torque(q, v, a))
        bound = check.bound(np.abs(v)[None], np.abs(a)[None])
        assert np.all(exact <= bound), (q, v, a, exact, bound)
        worst = max(worst, float((exact / bound).max()))
    # tight enough to matter: on some state the bound is within 2x of the torque
    assert worst > 0.5


def test_bound_over_a_run_of_ticks_is_the_bound_of_each() -> None:
    _, check, _ = _torque_model()
    rng = np.random.default_rng(2)
    scale = np.arange(1.0, 8.0)[:, None, None] ** 2  # the later ticks too hard for the bound
    speeds = np.abs(rng.normal(0.0, 0.05, (7, 3, 6))) * scale
    accels = np.abs(rng.normal(0.0, 2.0, (7, 2, 6))) * scale
    run = check.within_bounds(speeds, accels)
    each = [check.within_bound(speeds[k], accels[k]) for k in range(7)]
    assert run.tolist() == each and 0 < sum(each) < 7


def test_the_exact_check_refuses_a_torque_over_the_limit() -> None:
    _, check, _ = _torque_model()
    q, zero = np.zeros((2, 6)), np.zeros((2, 6))
    assert check.exact(q, zero, zero)
    big = zero.copy()
    big[1, 3] = 200.0  # a wrist joint at 200 rad/s^2 needs more than its 28 N m
    assert not check.exact(q, zero, big)
