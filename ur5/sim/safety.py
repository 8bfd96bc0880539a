"""Safety for the UR5 reacher: action sanitising, the safety box and the joint limits.

SenseAct's rules are kept: when the commanded pose (``q_target``) is out of the box, the
agent's action is replaced by a slow drive back toward the IK solution of the nearest point
inside the box; when a joint is out of its limits, that joint is reversed. Those rules act
only after the fact, once per 40 ms step, and the arm brakes from up to 0.3 rad/s, so alone
they let the flange overshoot the box by 2-3 cm. A look-ahead (on by default) adds a virtual
wall: an action whose motion over the next step plus the braking distance would leave the
box or a joint range is replaced by a brake. That keeps the flange within a few mm of the box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ppor.errors import PporError
from ppor.ur5.sim.kinematics import forward_position, forward_xyz
from ppor.ur5.sim.setups import UR5Setup


class SafetyFault(PporError):
    """The arm is in a safety mode the task cannot recover from (e-stop, fault, ...).

    A PporError: it ends the actor with its one-line reason (exit 2), as a person must look
    at the robot before anything restarts it.
    """


def sanitize_action(
    action: np.ndarray, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, bool, bool]:
    """Return (safe action, clipped, refused): non-finite actions are refused (zeros).

    A refused action never reaches the arm; an out-of-range one is clipped to [low, high].
    """
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != low.shape:
        return np.zeros(low.shape), False, True
    vals = a.tolist()
    if not all(map(math.isfinite, vals)):
        return np.zeros(low.shape), False, True
    lows, highs = low.tolist(), high.tolist()
    clipped = False
    for i, (v, lo, hi) in enumerate(zip(vals, lows, highs, strict=True)):
        if v < lo or v > hi:
            vals[i] = min(max(v, lo), hi)
            clipped = True
    return (np.array(vals) if clipped else a), clipped, False


def in_box(
    xyz: np.ndarray | tuple[float, ...],
    low: np.ndarray,
    high: np.ndarray,
    margin: float = 0.0,
) -> bool:
    """Whether xyz lies in [low + margin, high - margin]."""
    x, y, z = (float(v) for v in xyz)
    return (
        low[0] + margin <= x <= high[0] - margin
        and low[1] + margin <= y <= high[1] - margin
        and low[2] + margin <= z <= high[2] - margin
    )


def solve_joints_for_point(
    q: np.ndarray, joints: np.ndarray, goal: np.ndarray, iterations: int = 8
) -> np.ndarray:
    """Damped least squares on ``joints`` only (others fixed) to bring the flange to ``goal``.

    With two joints the flange cannot reach every xyz; this returns the closest solution near
    ``q``, which is what a return point needs.
    """
    q = q.astype(float).copy()
    eps = 1e-6
    jac = np.empty((3, len(joints)))
    for _ in range(iterations):
        p = forward_position(q)
        err = goal - p
        if float(np.abs(err).max()) < 1e-7:
            break
        for k, j in enumerate(joints):
            q[j] += eps
            jac[:, k] = (forward_position(q) - p) / eps
            q[j] -= eps
        jtj = jac.T @ jac + 1e-6 * np.eye(len(joints))
        q[joints] += np.linalg.solve(jtj, jac.T @ err)
    return q


@dataclass
class SafetyDecision:
    """What the guard did to one command: the speeds to send and why."""

    qd: np.ndarray
    accel: float
    kind: str  # "none" | "box_return" | "joint_reverse" | "lookahead_brake"


class SafetyGuard:
    """Overrides joint-speed commands that would take the arm out of the box or joint limits."""

    def __init__(
        self,
        setup: UR5Setup,
        joints: np.ndarray,
        dt: float,
        accel: float,
        *,
        return_speed: float = 0.1,
        brake_accel: float = 2.0,
        lookahead: bool = True,
    ) -> None:
        """``joints`` are the controlled joint indices; ``accel`` is the speedj acceleration."""
        self.setup = setup
        self.joints = np.asarray(joints)
        self.dt = dt
        self.accel = accel
        self.return_speed = return_speed
        self.brake_accel = brake_accel
        self.lookahead = lookahead
        self._low = setup.end_effector_low
        self._high = setup.end_effector_high
        self._ang_low = setup.angles_low[self.joints]
        self._ang_high = setup.angles_high[self.joints]
        self._low_f = tuple(float(v) for v in self._low)
        self._high_f = tuple(float(v) for v in self._high)
        self._joint_ranges = [
            (int(j), float(lo), float(hi))
            for j, lo, hi in zip(self.joints, self._ang_low, self._ang_high, strict=True)
        ]
        self._return_q: np.ndarray | None = None
        self._init_speed = 0.0

    def reset(self) -> None:
        """Forget the return point (a new episode starts inside the box)."""
        self._return_q = None

    def filter(
        self, qd_cmd: np.ndarray, q_actual: np.ndarray, q_target: np.ndarray, qd_target: np.ndarray
    ) -> SafetyDecision:
        """The speeds (6,) and acceleration to send instead of ``qd_cmd`` (6,)."""
        xyz = forward_xyz(q_target)
        if not self._inside(xyz):
            return self._box_return(np.array(xyz), q_actual, qd_target)
        self._return_q = None
        jt = q_target[self.joints]
        if np.any(jt < self._ang_low) or np.any(jt > self._ang_high):
            return self._joint_reverse(qd_cmd, q_actual)
        if self.lookahead and not self._stays_safe(qd_cmd, q_target, qd_target):
            return SafetyDecision(np.zeros(6), self.brake_accel, "lookahead_brake")
        return SafetyDecision(qd_cmd, self.accel, "none")

    def _inside(self, xyz: tuple[float, float, float]) -> bool:
        lo, hi = self._low_f, self._high_f
        return lo[0] <= xyz[0] <= hi[0] and lo[1] <= xyz[1] <= hi[1] and lo[2] <= xyz[2] <= hi[2]

    def _box_return(
        self, xyz: np.ndarray, q_actual: np.ndarray, qd_target: np.ndarray
    ) -> SafetyDecision:
        s = self.setup
        if self._return_q is None:
            goal = np.clip(xyz, self._low + s.box_bound_buffer, self._high - s.box_bound_buffer)
            self._return_q = solve_joints_for_point(q_actual, self.joints, goal)[self.joints]
            self._init_speed = float(np.abs(qd_target).max())
        direction = self._return_q - q_actual[self.joints]
        norm = float(np.linalg.norm(direction))
        qd = np.zeros(6)
        if norm > 1e-9:
            qd[self.joints] = direction * (self.return_speed / norm)
        # SenseAct's rule: brake hard enough to overshoot by at most ~0.05 rad.
        accel = float(np.abs(qd_target).max()) * self._init_speed / 0.05
        return SafetyDecision(qd, min(max(accel, 2.0), 5.0), "box_return")

    def _joint_reverse(self, qd_cmd: np.ndarray, q_actual: np.ndarray) -> SafetyDecision:
        s = self.setup
        cur = q_actual[self.joints]
        inside = np.clip(
            cur, self._ang_low + s.angle_bound_buffer, self._ang_high - s.angle_bound_buffer
        )
        speed = max(float(np.abs(qd_cmd).max()), self.return_speed)
        qd = qd_cmd.copy()
        sub = qd[self.joints]
        off = inside != cur
        sub[off] = np.sign(inside - cur)[off] * speed
        qd[self.joints] = sub
        return SafetyDecision(qd, max(self.accel, self.brake_accel), "joint_reverse")

    def _stays_safe(self, qd_cmd: np.ndarray, q_target: np.ndarray, qd_target: np.ndarray) -> bool:
        """Whether running qd_cmd for one step and then braking keeps box and joint limits.

        Mirrors the arm's speedj ramp (leading axis at ``accel``) over one step of ``dt``,
        then adds each joint's braking distance at ``brake_accel``.
        """
        dt, accel = self.dt, self.accel
        v0s, v1s, qs = qd_target.tolist(), qd_cmd.tolist(), q_target.tolist()
        lead = max(abs(b - a) for a, b in zip(v0s, v1s, strict=True))
        reach = accel * dt
        t_ramp = min(lead / accel, dt)
        scale = reach / lead if lead > reach else 1.0
        inv_brake = 1.0 / (2.0 * self.brake_accel)
        q_end = []
        for q, v0, v1 in zip(qs, v0s, v1s, strict=True):
            ve = v0 + (v1 - v0) * scale
            travel = 0.5 * (v0 + ve) * t_ramp + ve * (dt - t_ramp)
            q_end.append(q + travel + ve * abs(ve) * inv_brake)
        if not self._inside(forward_xyz(q_end)):
            return False
        # Moving further out of a joint range is unsafe; moving back in is always allowed.
        for j, lo, hi in self._joint_ranges:
            end, now = q_end[j], qs[j]
            if (end > hi and end > now) or (end < lo and end < now):
                return False
        return True
