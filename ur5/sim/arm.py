"""A controller-level simulation of the UR5 (CB3) at the UR controller's 125 Hz tick.

What is modelled is what a client of the UR controller sees: each 8 ms tick the controller's
trajectory generator advances the joint *target* (``q_target``, ``qd_target``) according to
the active URScript command, and the joint servos make the arm follow it. Here the target
generator is exact controller logic and the servos are real MuJoCo physics on a model with
UR's link masses and gravity compensation, stepped twice per tick (4 ms). Each joint gets
the controller's model-based feed-forward torque (what RTDE reports as ``target_moment``):
from the arm's own mass matrix, bias and passive forces, the torque with which the
integrator's implicit step lands on the reference (within the joint torque limits). PD
position servos act on whatever that model does not predict, such as a torque limit reached.

The reference within a tick is the target's own curve: a cubic through both ends' positions
and speeds, exact for the constant accelerations of speedj and stopj. Each physics step
moves the arm by exactly that curve's chord. So ``q_actual`` equals ``q_target`` at every
tick to rounding, and ``qd_actual`` is the target's mean speed over the last 4 ms. It never
exceeds the fastest target speed around it. A servo that lags its target and then catches
up would exceed it: the PD servo without feed-forward, used before, ran 4 % over a speedj's
speed after each ramp. At standstill the servo holds the target exactly, so rests repeat
bit for bit.

Command semantics (chosen to match how SenseAct drives the robot):

- ``speedj(qd, a, t_min)``: the joint-speed target ``qd`` is reached with the leading axis
  accelerating at ``a`` (the others scale so every joint arrives together). The target holds
  for at least ``t_min`` and then keeps holding until the next command. A real controller
  ends a one-line speedj program after ``t_min``; SenseAct hides that by re-sending the
  latest speedj every 8 ms, and holding gives the same motion without the re-sends.
- ``stopj(a)``: decelerate every joint to rest, leading axis at ``a``.
- ``movej(q, a, v, t)``: a synchronised trapezoidal joint move; with ``t > 0`` it takes
  exactly ``t`` (the acceleration is raised if ``a`` cannot make it). A movej issued while
  the arm moves first brakes at ``a``, since the controller requires rest for a movej.
- Joint speeds never exceed ``JOINT_SPEED_LIMIT`` (UR5 CB3 data sheet: 180 deg/s, all joints);
  a too-fast speedj is scaled down as a whole so its direction is kept.
- In a protective stop or any stop mode, commands are ignored and the arm brakes at
  ``STOP_DECELERATION`` and is then held still. The new safety mode shows from the next tick.
- ``advance(n)`` is ``n`` ticks returning only the last state (the reacher's fast path).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import mujoco
import numpy as np

from ppor.ur5.sim.kinematics import forward_position
from ppor.ur5.sim.model import SERVO_KP, SERVO_KV, TIMESTEP, TORQUE_LIMIT, load_model
from ppor.ur5.sim.setups import UR5_DEFAULT

TICK = 0.008
SUBSTEPS = round(TICK / TIMESTEP)
# Cubic Hermite weights of the substep boundaries inside a tick, s = k / SUBSTEPS:
# q(s) = H00 q0 + H10 T qd0 + H01 q1 + H11 T qd1 (k = 1 .. SUBSTEPS - 1).
_S = np.arange(1, SUBSTEPS) / SUBSTEPS
_HERMITE = np.stack(
    [2 * _S**3 - 3 * _S**2 + 1, (_S**3 - 2 * _S**2 + _S) * TICK, -2 * _S**3 + 3 * _S**2,
     (_S**3 - _S**2) * TICK], axis=1,
)  # fmt: skip
JOINT_SPEED_LIMIT = np.full(6, math.pi)
STOP_DECELERATION = 10.0
_AT_REST = 1e-9
_SETTLED_Q = 1e-7
_SETTLED_QD = 1e-6


class SafetyMode(IntEnum):
    """UR safety modes as the realtime interface reports them."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9


class RobotMode(IntEnum):
    """UR robot modes (CB3) that this simulation reports."""

    POWER_OFF = 3
    IDLE = 5
    RUNNING = 7


_MOVING_MODES = (SafetyMode.NORMAL, SafetyMode.REDUCED)


@dataclass(frozen=True)
class ArmState:
    """One controller tick's state, the fields the realtime interface carries (SI units)."""

    time: float
    q_actual: np.ndarray
    qd_actual: np.ndarray
    q_target: np.ndarray
    qd_target: np.ndarray
    tool_vector_actual: np.ndarray
    tool_vector_target: np.ndarray
    robot_mode: int
    safety_mode: int
    qdd_target: np.ndarray


def _tool_vector(pos: np.ndarray, xmat: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(x, y, z, rx, ry, rz) from a site pose; rotation vector with angle in [0, pi]."""
    mujoco.mju_mat2Quat(quat, xmat)
    w, x, y, z = float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(n, w) / n if n > 1e-12 else 2.0
    return np.array([pos[0], pos[1], pos[2], k * x, k * y, k * z])


def _as_vec6(values: Sequence[float], name: str) -> np.ndarray:
    vec = np.asarray(values, dtype=float).reshape(-1)
    if vec.shape != (6,) or not np.all(np.isfinite(vec)):
        raise ValueError(f"{name} must be 6 finite numbers, got {values!r}")
    return vec


def _positive(value: float, name: str) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


class _Move:
    """A synchronised trapezoidal joint move, normalised to a path parameter s in [0, 1]."""

    def __init__(self, q0: np.ndarray, q1: np.ndarray, a: float, v: float, t: float) -> None:
        self.q0 = q0.copy()
        self.q1 = q1.copy()
        self.dq = q1 - q0
        dist = float(np.abs(self.dq).max())
        if dist < 1e-12:
            self.duration, self.acc, self.t_acc = 0.0, 0.0, 0.0
            return
        if t > 0.0:
            duration = t
            if a * t * t < 4.0 * dist:  # a cannot make it in t: raise it (time has priority)
                a = 4.0 * dist / (t * t)
            # Cruise speed of a trapezoid of duration t with acceleration a covering dist.
            v = (a * t - math.sqrt(max(a * a * t * t - 4.0 * a * dist, 0.0))) / 2.0
            peak = float((np.abs(self.dq) / dist * v / JOINT_SPEED_LIMIT).max())
            if peak > 1.0:  # slower than commanded t: never exceed the joint speed limits
                v /= peak
                duration = dist / v + v / a
        else:
            v = min(v, float((JOINT_SPEED_LIMIT * dist / np.maximum(np.abs(self.dq), 1e-12)).min()))
            if dist < v * v / a:
                v = math.sqrt(a * dist)
            duration = dist / v + v / a
        self.duration = duration
        self.t_acc = v / a
        self.acc = a / dist  # in units of s per s^2
        self.v = v / dist

    def sample(self, tau: float) -> tuple[float, float, float]:
        """Path parameter s, its rate and its acceleration at time tau into the move."""
        if tau >= self.duration:
            return 1.0, 0.0, 0.0
        ta, acc = self.t_acc, self.acc
        if tau < ta:
            return 0.5 * acc * tau * tau, acc * tau, acc
        rest = self.duration - tau
        if rest < ta:
            return 1.0 - 0.5 * acc * rest * rest, acc * rest, -acc
        return 0.5 * acc * ta * ta + self.v * (tau - ta), self.v, 0.0


class SimulatedArm:
    """The UR5 as its controller behaves, one 8 ms tick per :meth:`tick` (see module doc)."""

    def __init__(
        self, q0: np.ndarray | None = None, *, seed: int | None = None, noise_std: float = 0.0
    ) -> None:
        """Start at rest at ``q0`` (default ``UR5_default``'s q_ref).

        ``noise_std`` (rad, rad/s) adds seeded Gaussian encoder noise to the reported
        ``q_actual``/``qd_actual``; 0 (the default) reports the physics exactly.
        """
        self._noise_std = float(noise_std)
        self.model = load_model()
        self.data = mujoco.MjData(self.model)
        self._target_data = mujoco.MjData(self.model)
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "flange")
        self._rng = np.random.default_rng(seed)
        self._kv_over_kp = np.array(SERVO_KV) / np.array(SERVO_KP)
        self._torque_high = np.array(TORQUE_LIMIT)
        self._torque_low = -self._torque_high
        self._q_sub = np.zeros((SUBSTEPS + 1, 6))  # the reference at the substep boundaries
        self._qd_prev = np.zeros(6)
        self._v_ref = np.zeros(6)  # the speed the arm has on the reference now
        self._v_next = np.zeros(6)
        self._acc = np.zeros(6)
        self._term = np.zeros(6)  # scratch
        self._h_damping = TIMESTEP * (np.array(SERVO_KV) + self.model.dof_damping)
        self._quat = np.zeros(4)
        q_start = UR5_DEFAULT.q_ref if q0 is None else _as_vec6(q0, "q0")
        self._q_t = q_start.astype(float).copy()
        self._qd_t = np.zeros(6)
        self._qdd_t = np.zeros(6)
        self._dv = np.zeros(6)
        self._qdd_nonzero = False
        self._dq_mid = np.zeros(6)
        self._qd_cmd = np.zeros(6)
        self._accel = 1.4
        self._mode = "idle"  # idle | speed | move
        self._move: _Move | None = None
        self._pending_move: tuple[np.ndarray, float, float, float] | None = None
        self._move_start = 0.0
        self._ticks = 0
        self._safety_mode = SafetyMode.NORMAL
        self.data.qpos[:] = self._q_t
        self.data.ctrl[:] = self._q_t
        self.data.mocap_pos[0] = forward_position(self._q_t)
        mujoco.mj_forward(self.model, self.data)
        self._state = self._build_state()

    # ---- commands ------------------------------------------------------------------------
    def speedj(self, qd: Sequence[float], a: float, t_min: float) -> None:
        """Accelerate (leading axis at ``a``) to speeds ``qd``; hold them until the next command."""
        qd_vec = _as_vec6(qd, "qd")
        accel = _positive(a, "a")
        if not self._may_move():
            return
        peak = float((np.abs(qd_vec) / JOINT_SPEED_LIMIT).max())
        if peak > 1.0:
            qd_vec /= peak
        self._qd_cmd[:] = qd_vec
        self._accel = accel
        self._mode = "speed"
        self._pending_move = None
        del t_min  # the target holds until the next command (module doc)

    def stopj(self, a: float) -> None:
        """Decelerate every joint to rest, leading axis at ``a``."""
        accel = _positive(a, "a")
        if not self._may_move():
            return
        self._qd_cmd[:] = 0.0
        self._accel = accel
        self._mode = "speed"
        self._pending_move = None

    def movej(self, q: Sequence[float], a: float = 1.4, v: float = 1.05, t: float = 0.0) -> None:
        """Move to joint angles ``q`` on a synchronised trapezoid (duration ``t`` when t > 0)."""
        goal = _as_vec6(q, "q")
        accel, speed = _positive(a, "a"), _positive(v, "v")
        duration = float(t)
        if not math.isfinite(duration) or duration < 0.0:
            raise ValueError(f"t must be a finite number >= 0, got {t!r}")
        if not self._may_move():
            return
        self._pending_move = (goal, accel, speed, duration)
        self._qd_cmd[:] = 0.0
        self._accel = accel
        self._mode = "speed"  # brake first if moving; the move starts once at rest

    # ---- safety --------------------------------------------------------------------------
    def protective_stop(self) -> None:
        """Enter a protective stop: brake, hold still, ignore commands until unlocked."""
        self.set_safety_mode(SafetyMode.PROTECTIVE_STOP)

    def set_safety_mode(self, mode: int) -> None:
        """Force a safety mode (fault injection for tests and the emulator)."""
        self._safety_mode = SafetyMode(int(mode))
        if self._safety_mode not in _MOVING_MODES:
            self._halt()

    def unlock_protective_stop(self) -> bool:
        """Leave a protective stop once the arm is at rest; True if it was unlocked."""
        if self._safety_mode != SafetyMode.PROTECTIVE_STOP:
            return False
        if float(np.abs(self._qd_t).max()) > _AT_REST:
            return False
        self._safety_mode = SafetyMode.NORMAL
        return True

    def _may_move(self) -> bool:
        return self._safety_mode in _MOVING_MODES

    def _halt(self) -> None:
        self._qd_cmd[:] = 0.0
        self._accel = STOP_DECELERATION
        self._mode = "speed"
        self._pending_move = None
        self._move = None

    # ---- targets and markers -------------------------------------------------------------
    def set_target(self, position: Sequence[float]) -> None:
        """Place the target marker: (y, z) keeps the marker's x, (x, y, z) sets all three."""
        p = np.asarray(position, dtype=float).reshape(-1)
        if p.shape == (2,):
            self.data.mocap_pos[0, 1:] = p
        elif p.shape == (3,):
            self.data.mocap_pos[0] = p
        else:
            raise ValueError(f"target must be (y, z) or (x, y, z), got {position!r}")

    @property
    def target(self) -> np.ndarray:
        """The target marker's position (x, y, z)."""
        return self.data.mocap_pos[0].copy()

    @property
    def time(self) -> float:
        """Controller time in seconds, a whole number of ticks."""
        return self._ticks * TICK

    # ---- the tick ------------------------------------------------------------------------
    def tick(self) -> ArmState:
        """Advance exactly one 8 ms controller tick and return the new state."""
        self._step_tick()
        self._state = self._build_state()
        return self._state

    def advance(self, n: int) -> ArmState:
        """Advance ``n`` ticks and return the last state (the same as ``n`` x :meth:`tick`,
        without building the states in between: the fast path of the reacher)."""
        for _ in range(n):
            self._step_tick()
        self._state = self._build_state()
        return self._state

    def _step_tick(self) -> None:
        q_sub = self._q_sub
        q_sub[0] = self._q_t
        self._qd_prev[:] = self._qd_t
        self._advance_target()
        d = self.data
        if self._settled():
            # Standstill: the servo holds the target exactly (residuals below 0.1 urad are
            # dropped), so rest states, and everything after them, repeat bit for bit.
            d.qpos[:] = self._q_t
            d.qvel[:] = 0.0
            d.ctrl[:] = self._q_t
            d.qfrc_applied[:] = 0.0
            self._v_ref[:] = 0.0
            self._ticks += 1
            return
        q_sub[SUBSTEPS] = self._q_t
        term = self._term
        for k, (h00, h10, h01, h11) in enumerate(_HERMITE, start=1):
            qk = q_sub[k]
            np.multiply(q_sub[0], h00, out=qk)
            np.multiply(self._qd_prev, h10, out=term)
            qk += term
            np.multiply(self._q_t, h01, out=term)
            qk += term
            np.multiply(self._qd_t, h11, out=term)
            qk += term
        model, ctrl, ff = self.model, d.ctrl, d.qfrc_applied
        v_ref, v_next, acc = self._v_ref, self._v_next, self._acc
        for k in range(SUBSTEPS):
            # this step's chord: semi-implicit Euler moves q by TIMESTEP * the new speed
            np.subtract(q_sub[k + 1], q_sub[k], out=v_next)
            v_next *= 1.0 / TIMESTEP
            np.multiply(v_ref, self._kv_over_kp, out=ctrl)  # PD: zero on the reference
            ctrl += q_sub[k]
            np.subtract(v_next, v_ref, out=acc)
            acc *= 1.0 / TIMESTEP
            mujoco.mj_step1(model, d)  # M, bias and passive forces at the arm's state
            # the torque with which the implicit step lands on v_next: (M + h D) acc + bias
            # - passive, D being the joint and servo damping that the integrator treats
            # implicitly (implicitfast)
            mujoco.mj_mulM(model, d, ff, acc)
            np.multiply(acc, self._h_damping, out=term)
            ff += term
            ff += d.qfrc_bias
            ff -= d.qfrc_passive
            np.clip(ff, self._torque_low, self._torque_high, out=ff)
            mujoco.mj_step2(model, d)
            v_ref[:] = v_next
        self._ticks += 1

    def _settled(self) -> bool:
        if self._mode == "move" or self._qd_t.any() or self._qdd_t.any():
            return False
        d = self.data
        err = float(np.abs(d.qpos - self._q_t).max())
        return err < _SETTLED_Q and float(np.abs(d.qvel).max()) < _SETTLED_QD

    def state(self) -> ArmState:
        """The latest state, without stepping."""
        return self._state

    def _advance_target(self) -> None:
        if self._mode == "speed":
            # A pending movej starts on the tick after the arm came to rest.
            if self._pending_move is None or float(np.abs(self._qd_t).max()) > _AT_REST:
                self._ramp_speed()
                return
            goal, a, v, t = self._pending_move
            self._pending_move = None
            self._move = _Move(self._q_t, goal, a, v, t)
            self._move_start = self.time
            self._mode = "move"
        if self._mode == "move":
            assert self._move is not None
            s, sd, sdd = self._move.sample(self.time + TICK - self._move_start)
            move = self._move
            np.multiply(move.dq, sd, out=self._qd_t)
            np.multiply(move.dq, sdd, out=self._qdd_t)
            np.multiply(move.dq, s, out=self._q_t)
            self._q_t += move.q0
            if s >= 1.0:  # land exactly on the goal, whatever the rounding on the way
                self._q_t[:] = move.q1
                self._mode, self._move = "idle", None
        elif self._mode == "idle":
            self._qdd_t[:] = 0.0

    def _ramp_speed(self) -> None:
        """Move qd_target toward the command, leading axis at the command's acceleration."""
        dv = self._dv
        np.subtract(self._qd_cmd, self._qd_t, out=dv)
        lead = max(dv.max(), -dv.min())
        if lead == 0.0:  # cruising at the commanded speed
            np.multiply(self._qd_t, TICK, out=dv)
            self._q_t += dv
            if self._qdd_nonzero:
                self._qdd_t[:] = 0.0
                self._qdd_nonzero = False
            return
        step = self._accel * TICK
        if lead > step:
            dv *= step / lead
        np.multiply(dv, 1.0 / TICK, out=self._qdd_t)
        self._qdd_nonzero = True
        # Trapezoidal position update: exact for a constant acceleration within the tick.
        mid = self._dq_mid
        np.multiply(dv, 0.5, out=mid)
        mid += self._qd_t
        mid *= TICK
        self._q_t += mid
        self._qd_t += dv

    def _build_state(self) -> ArmState:
        d, td = self.data, self._target_data
        mujoco.mj_kinematics(self.model, d)
        td.qpos[:] = self._q_t
        mujoco.mj_kinematics(self.model, td)
        site = self._site
        powered = self._safety_mode <= SafetyMode.PROTECTIVE_STOP
        q_actual, qd_actual = d.qpos.copy(), d.qvel.copy()
        if self._noise_std > 0.0:
            q_actual += self._rng.normal(0.0, self._noise_std, 6)
            qd_actual += self._rng.normal(0.0, self._noise_std, 6)
        return ArmState(
            time=self.time,
            q_actual=q_actual,
            qd_actual=qd_actual,
            q_target=self._q_t.copy(),
            qd_target=self._qd_t.copy(),
            tool_vector_actual=_tool_vector(d.site_xpos[site], d.site_xmat[site], self._quat),
            tool_vector_target=_tool_vector(td.site_xpos[site], td.site_xmat[site], self._quat),
            robot_mode=int(RobotMode.RUNNING if powered else RobotMode.IDLE),
            safety_mode=int(self._safety_mode),
            qdd_target=self._qdd_t.copy(),
        )
