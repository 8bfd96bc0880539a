"""DH kinematics, and the MuJoCo model's FK against the DH formula."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ppor.ur5.sim.kinematics import (
    LINK_MASSES,
    forward,
    forward_position,
    rotvec_from_matrix,
    tool_vector,
)
from ppor.ur5.sim.model import build_mjcf, load_model
from ppor.ur5.sim.setups import UR5_DEFAULT


def _rodrigues(rv: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.eye(3)
    k = rv / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def test_model_fk_matches_dh_at_random_angles() -> None:
    model = load_model()
    data = mujoco.MjData(model)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "flange")
    rng = np.random.default_rng(0)
    for q in rng.uniform(-2 * math.pi, 2 * math.pi, (200, 6)):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        t = forward(q)
        assert np.abs(data.site_xpos[site] - t[:3, 3]).max() < 1e-9
        assert np.abs(data.site_xmat[site].reshape(3, 3) - t[:3, :3]).max() < 1e-9


def test_closed_form_position_matches_matrix_product() -> None:
    rng = np.random.default_rng(1)
    for q in rng.uniform(-2 * math.pi, 2 * math.pi, (200, 6)):
        assert np.abs(forward_position(q) - forward(q)[:3, 3]).max() < 1e-12


def test_zero_pose_is_the_known_stretched_arm() -> None:
    # At q = 0 the DH arm lies along -x of the DH base: x = a2 + a3, y = -(d4 + d6),
    # z = d1 - d5; the controller's base frame flips x and y.
    p = forward_position(np.zeros(6))
    assert np.allclose(p, [0.425 + 0.39225, 0.10915 + 0.0823, 0.089159 - 0.09465], atol=1e-12)


def test_q_ref_is_inside_the_safety_box() -> None:
    p = forward_position(UR5_DEFAULT.q_ref)
    assert np.all(p > UR5_DEFAULT.end_effector_low)
    assert np.all(p < UR5_DEFAULT.end_effector_high)


def test_rotation_vector_round_trips() -> None:
    rng = np.random.default_rng(2)
    for q in rng.uniform(-math.pi, math.pi, (100, 6)):
        r = forward(q)[:3, :3]
        rv = rotvec_from_matrix(r)
        assert np.linalg.norm(rv) <= math.pi + 1e-9
        assert np.abs(_rodrigues(rv) - r).max() < 1e-9
    assert tool_vector(np.zeros(6)).shape == (6,)


def test_model_uses_published_masses_and_no_meshes() -> None:
    model = load_model()
    assert "mesh" not in build_mjcf()
    assert model.nq == 6 and model.nu == 6
    link_masses = [model.body(f"link{i + 1}").mass[0] for i in range(6)]
    assert np.allclose(link_masses, LINK_MASSES)
    assert model.body("target").mocapid[0] == 0
