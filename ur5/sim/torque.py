"""The servos' feed-forward torque on a reference, two ways: bounded from the model's constants,
and exact.

The simulated arm (``arm.py``) plays its reference back while the physics step would apply
its feed-forward torque unclipped, since that step then lands exactly on the reference. Each
substep's torque on the reference (position ``q``, speed ``v`` at the substep's start,
acceleration ``a`` of its chord) is

    tau = M(q) a + C(q, v) v + (armature + h D) a + b v

with ``M`` the rigid bodies' mass matrix, ``C(q, v) v`` the Coriolis and centrifugal terms,
``h D`` the servo and joint damping the implicit integrator treats as inertia and ``b v`` the
joints' own damping. Gravity is absent: the servos' gravity compensation cancels it exactly.

:meth:`FeedForwardTorque.within_bound` answers without a MuJoCo call, from constants of the
model. For a serial chain of revolute joints, with ``S = sum_j |v_j|``:

- ``|M(q) a|_i <= sqrt(m_i) sum_j sqrt(m_j) |a_j|``: ``M`` is positive definite, so
  ``|M_ij| <= sqrt(M_ii M_jj)``, and ``M_ii <= m_i = sum_b (lambda_b + m_b L_ib^2)`` over the
  bodies ``b`` that joint ``i`` moves (parallel axes; ``lambda_b`` is the largest principal
  inertia, ``L_ib`` bounds the distance from joint ``i``'s anchor to ``b``'s centre of mass
  along the chain, by the triangle inequality);
- ``|C(q, v) v|_i <= S^2 K_i``, ``K_i = sum_b (2 m_b L_ib L_b + 1.5 lambda_b)``: with no joint
  accelerating, a body's centre of mass accelerates at most ``2 S^2 L_b`` (``L_b``: the
  largest ``L_jb``), its angular velocity changes at most ``S^2 / 2`` and its gyroscopic
  torque is at most ``lambda_b S^2``; joint ``i`` feels the force at most ``L_ib`` away.

Where that bound reaches a limit, :meth:`FeedForwardTorque.exact` evaluates the torque by
recursive Newton-Euler on a gravity-free copy of the model, which is what the physics step
computes. The bound is far from the limits in the reacher (its torques stay under 8 % of
them), so the exact check runs only for hard moves. ``tests/ur5/test_ur5_torque.py`` holds
the bound against the exact torque on random states.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

_RUN_MAX = 64  # ticks one within_bounds call takes


def _chain(model: mujoco.MjModel, body: int) -> list[int]:
    """The bodies from the world (exclusive) down to ``body`` (inclusive)."""
    path = []
    while body > 0:
        path.append(body)
        body = int(model.body_parentid[body])
    return path[::-1]


def bound_matrix(model: mujoco.MjModel, diagonal_inertia: np.ndarray) -> np.ndarray:
    """The (nv, 2 nv + 1) matrix ``B`` with ``|tau| <= B @ [max |a|, max |v|, S^2]`` per joint.

    ``diagonal_inertia``: the per-joint ``armature + h D`` the torque adds to ``M a``.
    """
    nv = model.nv
    lam = model.body_inertia.max(axis=1)
    mass = model.body_mass
    dist = np.zeros((nv, model.nbody))  # L_ib
    moved = np.zeros((nv, model.nbody), dtype=bool)  # joint i moves body b
    for b in range(1, model.nbody):
        path = _chain(model, b)
        for i in range(nv):
            joint = int(model.dof_jntid[i])
            home = int(model.jnt_bodyid[joint])
            if home not in path:
                continue
            moved[i, b] = True
            dist[i, b] = (
                np.linalg.norm(model.jnt_pos[joint])
                + sum(np.linalg.norm(model.body_pos[k]) for k in path[path.index(home) + 1 :])
                + np.linalg.norm(model.body_ipos[b])
            )
    farthest = dist.max(axis=0)  # L_b
    rigid = (moved * (lam + mass * dist**2)).sum(axis=1)
    coriolis = (moved * (2.0 * mass * dist * farthest + 1.5 * lam)).sum(axis=1)
    root = np.sqrt(rigid)
    out = np.zeros((nv, 2 * nv + 1))
    out[:, :nv] = np.outer(root, root) + np.diag(diagonal_inertia)
    out[:, nv : 2 * nv] = np.diag(model.dof_damping)
    out[:, 2 * nv] = coriolis
    return out


class FeedForwardTorque:
    """Whether a tick's substeps keep the feed-forward torque within the joints' limits."""

    def __init__(
        self, model: mujoco.MjModel, diagonal_inertia: np.ndarray, limit: np.ndarray
    ) -> None:
        """``model``: the arm's model (copied, gravity off); ``limit``: torque limits (N m)."""
        self._model = copy.deepcopy(model)
        self._model.opt.gravity[:] = 0.0
        self._data = mujoco.MjData(self._model)
        # views of MjData's arrays, made once: each attribute read builds a new array
        self._qpos, self._qvel, self._qacc = self._data.qpos, self._data.qvel, self._data.qacc
        nv = model.nv
        self._limit = np.asarray(limit, dtype=float).copy()
        self._diagonal = np.asarray(diagonal_inertia, dtype=float).copy()
        self._damping = model.dof_damping.copy()
        self._bound = bound_matrix(model, self._diagonal)
        self._x = np.zeros(2 * nv + 1)
        self._bound_t = np.ascontiguousarray(self._bound.T)
        self._xs = np.zeros((_RUN_MAX, 2 * nv + 1))
        self._ys = np.zeros((_RUN_MAX, nv))
        self._y = np.zeros(nv)
        self._rne = np.zeros(nv)
        self.exact_checks = 0  # ticks the bound could not clear

    def within_bound(self, speed_abs: np.ndarray, accel_abs: np.ndarray) -> bool:
        """True when the bound clears every joint: ``speed_abs``/``accel_abs`` are the
        absolute speeds and accelerations of the tick's substeps, one row each."""
        x, nv = self._x, self._y.shape[0]
        np.max(accel_abs, axis=0, out=x[:nv])
        np.max(speed_abs, axis=0, out=x[nv : 2 * nv])
        s = float(x[nv : 2 * nv].sum())
        x[2 * nv] = s * s
        np.matmul(self._bound, x, out=self._y)
        return bool((self._y < self._limit).all())

    def within_bounds(self, speed_abs: np.ndarray, accel_abs: np.ndarray) -> np.ndarray:
        """:meth:`within_bound` for a run of ticks at once: ``speed_abs`` (ticks, substeps + 1,
        joints), ``accel_abs`` (ticks, substeps, joints); one bool per tick."""
        n, nv = speed_abs.shape[0], self._y.shape[0]
        x = self._xs[:n]
        np.maximum.reduce(accel_abs, axis=1, out=x[:, :nv])
        np.maximum.reduce(speed_abs, axis=1, out=x[:, nv : 2 * nv])
        np.add.reduce(x[:, nv : 2 * nv], axis=1, out=x[:, 2 * nv])
        np.square(x[:, 2 * nv], out=x[:, 2 * nv])
        y = self._ys[:n]
        np.matmul(x, self._bound_t, out=y)
        return np.less(y, self._limit).all(axis=1)

    def exact(self, positions: np.ndarray, speeds: np.ndarray, accels: np.ndarray) -> bool:
        """True when every substep's exact torque is within the limits: ``positions``,
        ``speeds`` (at each substep's start) and ``accels``, one row per substep."""
        self.exact_checks += 1
        for k in range(positions.shape[0]):
            torque = self._torque(positions[k], speeds[k], accels[k])
            np.abs(torque, out=torque)
            if not (torque < self._limit).all():
                return False
        return True

    def torque(self, position: np.ndarray, speed: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """The exact feed-forward torque at one substep (for tests and diagnostics)."""
        return self._torque(position, speed, accel).copy()

    def bound(self, speed_abs: np.ndarray, accel_abs: np.ndarray) -> np.ndarray:
        """The bound itself, per joint (for tests and diagnostics)."""
        self.within_bound(speed_abs, accel_abs)
        return self._y.copy()

    def _torque(self, position: np.ndarray, speed: np.ndarray, accel: np.ndarray) -> np.ndarray:
        model, data, rne, y = self._model, self._data, self._rne, self._y
        self._qpos[:] = position
        self._qvel[:] = speed
        self._qacc[:] = accel
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_comVel(model, data)
        mujoco.mj_rne(model, data, 1, rne)  # M a + C(q, v) v, without the armature
        np.multiply(accel, self._diagonal, out=y)
        rne += y
        np.multiply(speed, self._damping, out=y)
        rne += y
        return rne
