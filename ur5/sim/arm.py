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

While the arm is on its reference and no joint's feed-forward torque reaches its limit, the
physics step is known in advance: it lands exactly on the reference's chord. The arm then
plays the reference back (``playback=True``, the default) and spends its effort on checking
that premise instead of on integrating. Each substep's feed-forward torque is first held
against a bound from the model's constants, with no MuJoCo call; where the bound reaches a
limit, the exact torque is evaluated by recursive Newton-Euler (``torque.py``). A tick whose
torque would reach a limit, and every tick while the arm is off its reference, runs the
servo physics above; once the arm is back on its reference (within ``_REJOIN_Q`` and
``_REJOIN_QD``) it plays back again. Runs of ticks under one command are played back as a
few array operations (``advance``), with the same arithmetic as tick by tick, so both give
the same numbers bit for bit. The playback keeps every figure of the physics to rounding:
``q_actual``, ``qd_actual``, the torque limits and what reaching one does. What neither
models is a real UR's tracking lag: a real joint trails its target by a few milliseconds
(its servo's bandwidth), this arm by none (``docs/robot.md``). ``playback=False`` runs the
physics at every tick, the reference that the tests hold the playback to;
``physics_ticks`` and ``playback_ticks`` count which way each tick went.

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

from ppor.ur5.sim.controller_safety import ControllerSafety
from ppor.ur5.sim.kinematics import forward_position
from ppor.ur5.sim.model import SERVO_KP, SERVO_KV, TIMESTEP, TORQUE_LIMIT, load_model
from ppor.ur5.sim.setups import UR5_DEFAULT
from ppor.ur5.sim.torque import FeedForwardTorque

TICK = 0.008
SUBSTEPS = round(TICK / TIMESTEP)
# Cubic Hermite weights of the substep boundaries inside a tick, s = k / SUBSTEPS:
# q(s) = H00 q0 + H10 T qd0 + H01 q1 + H11 T qd1 (k = 1 .. SUBSTEPS - 1).
_S = np.arange(1, SUBSTEPS) / SUBSTEPS
_HERMITE = np.stack(
    [2 * _S**3 - 3 * _S**2 + 1, (_S**3 - 2 * _S**2 + _S) * TICK, -2 * _S**3 + 3 * _S**2,
     (_S**3 - _S**2) * TICK], axis=1,
)  # fmt: skip


# One tick's reference as a linear map of its knots [q0, qd0, q1, qd1, v_prev] (v_prev: the
# last chord speed of the tick before). Rows 0..S-1 are the substep boundaries q_k; rows
# S..2S the speeds v_{k-1}, k = 0..S: v_prev, then each substep's chord (q_{k+1} - q_k) / h;
# rows 2S+1..3S the accelerations (v_k - v_{k-1}) / h that the physics step must apply.
def _reference_map() -> np.ndarray:
    h = TIMESTEP
    points = np.zeros((SUBSTEPS + 1, 5))
    points[0, 0] = 1.0
    points[1:SUBSTEPS, :4] = _HERMITE
    points[SUBSTEPS, 2] = 1.0
    speeds = np.vstack([np.eye(5)[4], (points[1:] - points[:-1]) / h])
    return np.vstack([points[:-1], speeds, (speeds[1:] - speeds[:-1]) / h])


# Where each part of the tick's reference sits in the map's rows.
_POSITIONS = slice(0, SUBSTEPS)
_START_SPEEDS = slice(SUBSTEPS, 2 * SUBSTEPS)  # each substep's speed at its start
_END_SPEED = 2 * SUBSTEPS
_ACCELS = slice(2 * SUBSTEPS + 1, 3 * SUBSTEPS + 1)
_REFERENCE_MAP = _reference_map()
_END_CHORD = np.ascontiguousarray(_REFERENCE_MAP[2 * SUBSTEPS, :4])  # needs no v_prev
_RUN = 64  # ticks played back at once, at most
_KS = np.arange(1.0, _RUN + 1.0)
JOINT_SPEED_LIMIT = np.full(6, math.pi)
STOP_DECELERATION = 10.0
_AT_REST = 1e-9
_SETTLED_Q = 1e-7
_SETTLED_QD = 1e-6
# Back on the reference after a physics stretch: closer than this, the arm rejoins playback.
_REJOIN_Q = 1e-10
_REJOIN_QD = 1e-8
# A chord speed this small on a resting target is the reference map's rounding, not motion.
_ROUNDING_QD = 1e-12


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

    def samples(self, taus: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> int:
        """The move at each of ``taus`` (seconds into it), as joint targets into the rows of
        ``q``, ``qd`` and ``qdd``: the path parameter s, its rate and its acceleration, times
        the move. Returns the row (1-based) on which the move reaches its goal (landing
        exactly on it), 0 if none."""
        n = taus.shape[0]
        s, sd, sdd = np.empty(n), np.empty(n), np.empty(n)
        if self.duration <= 0.0:
            s[:], sd[:], sdd[:] = 1.0, 0.0, 0.0
        else:
            ta, acc = self.t_acc, self.acc
            rest = self.duration - taus
            up, down, done = taus < ta, rest < ta, taus >= self.duration
            cruise = ~(up | down | done)
            down &= ~(up | done)
            s[up] = 0.5 * acc * taus[up] * taus[up]
            sd[up] = acc * taus[up]
            sdd[up] = acc
            r = rest[down]
            s[down] = 1.0 - 0.5 * acc * r * r
            sd[down] = acc * r
            sdd[down] = -acc
            s[cruise] = 0.5 * acc * ta * ta + self.v * (taus[cruise] - ta)
            sd[cruise] = self.v
            sdd[cruise] = 0.0
            s[done], sd[done], sdd[done] = 1.0, 0.0, 0.0
        np.multiply(s[:, None], self.dq, out=q)
        q += self.q0
        np.multiply(sd[:, None], self.dq, out=qd)
        np.multiply(sdd[:, None], self.dq, out=qdd)
        ended = s >= 1.0
        if not ended.any():
            return 0
        end = int(ended.argmax())
        q[end] = self.q1  # land exactly on the goal, whatever the rounding on the way
        return end + 1


class _Ramp:
    """A speedj's (or stopj's) target speed: from ``qd0`` to ``qd1``, the leading axis at ``a``,
    then held. In closed form per tick, so one tick and a run of ticks give the same numbers."""

    def __init__(self, qd0: np.ndarray, qd1: np.ndarray, a: float) -> None:
        self.qd0 = qd0.copy()
        self.qd1 = qd1.copy()
        self.dv = self.qd1 - self.qd0
        lead = float(np.abs(self.dv).max())
        self.rate = a * TICK / lead if lead > 0.0 else math.inf  # of the change, per tick
        self.k = 0  # ticks since the command

    @property
    def arrived(self) -> bool:
        """Whether the target speed is the command's (from this tick on)."""
        return self.rate == math.inf or self.k * self.rate >= 1.0

    def speeds(self, n: int, scratch: np.ndarray, out: np.ndarray) -> int:
        """The target speeds of the next ``n`` ticks into ``out[1 : n + 1]``; the tick (1..n)
        on which the speed arrives at the command, 0 if it had or will not in these ticks."""
        if self.arrived:
            out[1 : n + 1] = self.qd1
            return 0
        f = scratch[:n]
        np.add(_KS[:n], self.k, out=f)
        f *= self.rate
        np.minimum(f, 1.0, out=f)
        rows = out[1 : n + 1]
        np.multiply(f[:, None], self.dv, out=rows)
        rows += self.qd0
        arrived = f >= 1.0
        rows[arrived] = self.qd1  # arrive exactly on the command
        return int(arrived.argmax()) + 1 if arrived[-1] else 0


class SimulatedArm:
    """The UR5 as its controller behaves, one 8 ms tick per :meth:`tick` (see module doc)."""

    def __init__(
        self,
        q0: np.ndarray | None = None,
        *,
        seed: int | None = None,
        noise_std: float = 0.0,
        playback: bool = True,
        controller: ControllerSafety | None = None,
    ) -> None:
        """Start at rest at ``q0`` (default ``UR5_default``'s q_ref).

        ``noise_std`` (rad, rad/s) adds seeded Gaussian encoder noise to the reported
        ``q_actual``/``qd_actual``; 0 (the default) reports the physics exactly.
        ``playback``: play the reference back while the physics would land on it (module
        doc); False integrates the servo physics at every tick. ``controller``: the UR
        controller's own safety checks, applied after every tick in controller time (a
        violation protective-stops the arm; ``pstop_reasons`` says why); None: none, as the
        emulator, which applies them in wall time, needs.
        """
        self._noise_std = float(noise_std)
        self._playback = bool(playback)
        self.model = load_model()
        self.data = mujoco.MjData(self.model)
        self._target_data = mujoco.MjData(self.model)
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "flange")
        self._rng = np.random.default_rng(seed)
        self._kv_over_kp = np.array(SERVO_KV) / np.array(SERVO_KP)
        self._torque_high = np.array(TORQUE_LIMIT)
        self._torque_low = -self._torque_high
        # knots [q0, qd0, q1, qd1, v_prev]; the target (q1, qd1) and the arm's speed on the
        # reference (v_prev, the last chord) are views of it, so a tick's reference is one
        # matrix product (_REFERENCE_MAP)
        self._knots = np.zeros((5, 6))
        self._ref = np.zeros((3 * SUBSTEPS + 1, 6))
        self._ref_abs = np.zeros((2 * SUBSTEPS + 1, 6))  # |speeds| and |accelerations|
        self._q_t = self._knots[2]
        self._qd_t = self._knots[3]
        self._v_ref = self._knots[4]  # the speed the arm has on the reference now
        self._qd_prev = self._knots[1]
        self._term = np.zeros(6)  # scratch
        self._h_damping = TIMESTEP * (np.array(SERVO_KV) + self.model.dof_damping)
        # what the physics step's feed-forward would be on the reference: bounded, or exact
        self.feed_forward = FeedForwardTorque(
            self.model, self.model.dof_armature + self._h_damping, self._torque_high
        )
        self._quat = np.zeros(4)
        q_start = UR5_DEFAULT.q_ref if q0 is None else _as_vec6(q0, "q0")
        self._q_t[:] = q_start
        self._qdd_t = np.zeros(6)
        self._qd_cmd = np.zeros(6)
        self._ramp = _Ramp(self._qd_t, self._qd_t, 1.4)
        # a run of up to _RUN ticks at once: targets (row 0: now), knots, references
        self._run_q = np.zeros((_RUN + 1, 6))
        self._run_qd = np.zeros((_RUN + 1, 6))
        self._run_qdd = np.zeros((_RUN + 1, 6))
        self._move_ends = 0  # the tick of the last run on which the move reached its goal
        self._run_knots = np.zeros((_RUN, 5, 6))
        self._run_ends = np.zeros((_RUN, 6))
        self._run_ref = np.zeros((_RUN, 3 * SUBSTEPS + 1, 6))
        self._run_abs = np.zeros((_RUN, 2 * SUBSTEPS + 1, 6))
        self._ks_scratch = np.zeros(_RUN)
        self._accel = 1.4
        self._mode = "idle"  # idle | speed | move
        self._move: _Move | None = None
        self._pending_move: tuple[np.ndarray, float, float, float] | None = None
        self._move_start = 0.0
        self._ticks = 0
        self._on_reference = True  # data's qpos/qvel are the reference's (synced lazily)
        self._at_rest = True
        self.physics_ticks = 0
        self.playback_ticks = 0
        self._controller = controller
        self._last_motion_cmd = 0.0  # controller time of the last accepted speedj/stopj/movej
        self._speed_active = False  # a non-zero speedj is the last motion command
        self.pstop_reasons: list[str] = []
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
        self._set_speed(qd_vec, accel)
        self._pending_move = None
        self._motion_command(bool(qd_vec.any()))
        del t_min  # the target holds until the next command (module doc)

    def stopj(self, a: float) -> None:
        """Decelerate every joint to rest, leading axis at ``a``."""
        accel = _positive(a, "a")
        if not self._may_move():
            return
        self._set_speed(np.zeros(6), accel)
        self._pending_move = None
        self._motion_command(False)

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
        self._set_speed(np.zeros(6), accel)  # brake first if moving; the move starts at rest
        self._motion_command(False)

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

    def _motion_command(self, speed_active: bool) -> None:
        self._last_motion_cmd = self.time
        self._speed_active = speed_active

    def _halt(self) -> None:
        self._speed_active = False
        self._set_speed(np.zeros(6), STOP_DECELERATION)
        self._pending_move = None
        self._move = None

    def _set_speed(self, qd: np.ndarray, accel: float) -> None:
        self._qd_cmd[:] = qd
        self._accel = accel
        self._ramp = _Ramp(self._qd_t, self._qd_cmd, accel)
        self._mode = "speed"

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
        self._run_ticks(1)
        self._state = self._build_state()
        return self._state

    def advance(self, n: int) -> ArmState:
        """Advance ``n`` ticks and return the last state (the same as ``n`` x :meth:`tick`,
        without building the states in between: the fast path of the reacher)."""
        self._run_ticks(n)
        self._state = self._build_state()
        return self._state

    def _run_ticks(self, n: int) -> None:
        if self._controller is not None:  # checked after every tick
            for _ in range(n):
                if self._play_back(1) == 0:
                    self._step_tick()
                self._controller_checks()
            return
        left = n
        while left > 0:
            done = self._play_back(min(left, _RUN))
            if done == 0:
                self._step_tick()
                done = 1
            left -= done

    def _controller_checks(self) -> None:
        """The controller's own safety on the arm's state after a tick (controller_safety)."""
        assert self._controller is not None
        if self._safety_mode not in _MOVING_MODES:
            return
        if self._on_reference:
            q, qd = self._q_t, self._v_ref
        else:
            q, qd = self.data.qpos, self.data.qvel
        starved = self.time - self._last_motion_cmd if self._speed_active else None
        reason = self._controller.violation(q, qd, starved)
        if reason is not None:
            self.pstop_reasons.append(reason)
            self.protective_stop()

    # ---- playback: a run of ticks at once --------------------------------------------------
    def _play_back(self, n: int) -> int:
        """Up to ``n`` ticks played back at once; how many it played (0: tick by tick).

        The targets, the references and the torque bound of the whole run are a few array
        operations. A run ends where the command changes mode (a move ends, a stop comes
        to rest), so that it takes the same steps as tick by tick, and before a tick whose
        torque would reach a limit, which the physics then takes.
        """
        if not (self._playback and self._on_reference) or self._pending_move is not None:
            return 0
        resting = self._target_rests()
        if resting:
            if self._at_rest:
                self._ticks += n
                self.playback_ticks += n
                return n
            n = 1  # one tick settles the chord's rounding, as tick by tick
        n = self._targets(n)
        q, qd = self._run_q, self._run_qd
        knots, ends = self._run_knots[:n], self._run_ends[:n]
        knots[:, 0] = q[:n]
        knots[:, 1] = qd[:n]
        knots[:, 2] = q[1 : n + 1]
        knots[:, 3] = qd[1 : n + 1]
        np.matmul(_END_CHORD, knots[:, :4], out=ends)
        knots[0, 4] = self._v_ref
        knots[1:, 4] = ends[:-1]
        ref, mag = self._run_ref[:n], self._run_abs[:n]
        np.matmul(_REFERENCE_MAP, knots, out=ref)
        np.abs(ref[:, SUBSTEPS:], out=mag)
        ok = self.feed_forward.within_bounds(mag[:, : SUBSTEPS + 1], mag[:, SUBSTEPS + 1 :])
        done = n
        if not ok.all():
            for k in np.flatnonzero(~ok):
                r = ref[k]
                if not self.feed_forward.exact(r[_POSITIONS], r[_START_SPEEDS], r[_ACCELS]):
                    done = int(k)
                    break
            if done == 0:
                return 0
        self._commit_targets(done, n)
        self._v_ref[:] = ends[done - 1]
        self._at_rest = False
        if resting and float(np.abs(self._v_ref).max()) < _ROUNDING_QD:
            self._v_ref[:] = 0.0  # at rest on its target, to the reference map's rounding
            self._at_rest = True
        self._ticks += done
        self.playback_ticks += done
        return done

    # ---- the tick by tick path: mode changes, and the physics ----------------------------
    def _step_tick(self) -> None:
        knots = self._knots
        knots[:2] = knots[2:4]  # the tick starts on the last tick's target
        self._advance_target()
        if self._on_reference:
            if self._mode != "move" and not (self._qd_t.any() or self._qd_prev.any()):
                # a resting target: once the arm rests on it (to rounding, which the matrix
                # product leaves in the chord), the servo holds it exactly
                if self._at_rest or float(np.abs(self._v_ref).max()) < _ROUNDING_QD:
                    self._v_ref[:] = 0.0
                    self._at_rest = True
                    self._ticks += 1
                    self.playback_ticks += 1
                    return
            self._at_rest = False
            np.matmul(_REFERENCE_MAP, knots, out=self._ref)
            if self._playback and self._torque_within_limits():
                self._v_ref[:] = self._ref[_END_SPEED]
                self._ticks += 1
                self.playback_ticks += 1
                return
            self._leave_reference()
        else:
            np.matmul(_REFERENCE_MAP, knots, out=self._ref)
        self._physics_tick()
        self._ticks += 1
        self.physics_ticks += 1

    def _torque_within_limits(self) -> bool:
        """Whether each substep's physics would apply its feed-forward unclipped: the
        model's bound first, the exact torque where the bound reaches a limit (torque.py)."""
        ref, mag = self._ref, self._ref_abs
        np.abs(ref[SUBSTEPS:], out=mag)
        if self.feed_forward.within_bound(mag[: SUBSTEPS + 1], mag[SUBSTEPS + 1 :]):
            return True
        return self.feed_forward.exact(ref[_POSITIONS], ref[_START_SPEEDS], ref[_ACCELS])

    def _leave_reference(self) -> None:
        """Hand the physics the arm's exact state: the reference's at the tick's start."""
        d = self.data
        d.qpos[:] = self._knots[0]
        d.qvel[:] = self._v_ref
        d.qfrc_applied[:] = 0.0
        self._on_reference = False

    def _physics_tick(self) -> None:
        """The servos' physics over one tick, then back to playback once on the reference."""
        d, ref = self.data, self._ref
        if self._settled():
            # Standstill: the servo holds the target exactly (residuals below 0.1 urad are
            # dropped), so rest states, and everything after them, repeat bit for bit.
            d.qpos[:] = self._q_t
            d.qvel[:] = 0.0
            d.ctrl[:] = self._q_t
            d.qfrc_applied[:] = 0.0
            self._v_ref[:] = 0.0
            self._on_reference = self._playback
            self._at_rest = True
            return
        model, ctrl, ff, term = self.model, d.ctrl, d.qfrc_applied, self._term
        v_ref = self._v_ref
        for k in range(SUBSTEPS):
            np.multiply(v_ref, self._kv_over_kp, out=ctrl)  # PD: zero on the reference
            ctrl += ref[k]
            acc = ref[_ACCELS.start + k]
            mujoco.mj_step1(model, d)  # M, bias and passive forces at the arm's state
            # the torque with which the implicit step lands on the chord: (M + h D) acc +
            # bias - passive, D being the joint and servo damping that the integrator treats
            # implicitly (implicitfast)
            mujoco.mj_mulM(model, d, ff, acc)
            np.multiply(acc, self._h_damping, out=term)
            ff += term
            ff += d.qfrc_bias
            ff -= d.qfrc_passive
            np.clip(ff, self._torque_low, self._torque_high, out=ff)
            mujoco.mj_step2(model, d)
            v_ref[:] = ref[_START_SPEEDS.start + k + 1]
        if self._playback:
            np.subtract(d.qpos, self._q_t, out=term)
            if float(np.abs(term).max()) < _REJOIN_Q:
                np.subtract(d.qvel, v_ref, out=term)
                self._on_reference = float(np.abs(term).max()) < _REJOIN_QD

    def _settled(self) -> bool:
        if self._mode == "move" or self._qd_t.any() or self._qdd_t.any():
            return False
        d = self.data
        err = float(np.abs(d.qpos - self._q_t).max())
        return err < _SETTLED_Q and float(np.abs(d.qvel).max()) < _SETTLED_QD

    def state(self) -> ArmState:
        """The latest state, without stepping."""
        return self._state

    # ---- the target generator ------------------------------------------------------------
    def _advance_target(self) -> None:
        """One tick of the target (tick by tick: the same arithmetic as a run's)."""
        if self._mode == "speed" and self._pending_move is not None:
            # A pending movej starts on the tick after the arm came to rest.
            if float(np.abs(self._qd_t).max()) <= _AT_REST:
                goal, a, v, t = self._pending_move
                self._pending_move = None
                self._move = _Move(self._q_t, goal, a, v, t)
                self._move_start = self.time
                self._mode = "move"
        self._targets(1)
        self._commit_targets(1, 1)

    def _target_rests(self) -> bool:
        """Whether the target stands still from this tick on, until the next command."""
        if self._mode == "idle":
            return True
        return self._mode == "speed" and self._ramp.arrived and not self._qd_cmd.any()

    def _targets(self, n: int) -> int:
        """The targets of the next ``n`` ticks into the run's rows 1..n (row 0: now); how
        many ticks they hold before the command changes mode (a move ends, a stop rests)."""
        q, qd, qdd = self._run_q, self._run_qd, self._run_qdd
        q[0] = self._q_t
        qd[0] = self._qd_t
        if self._mode == "move":
            assert self._move is not None
            ticks = self._ks_scratch[:n]
            np.add(_KS[:n], self._ticks - 1.0, out=ticks)
            ticks *= TICK
            ticks += TICK
            ticks -= self._move_start
            self._move_ends = self._move.samples(ticks, q[1 : n + 1], qd[1 : n + 1], qdd[1 : n + 1])
            return self._move_ends or n
        if self._mode == "idle":
            q[1 : n + 1] = q[0]
            qd[1 : n + 1] = 0.0
            qdd[1 : n + 1] = 0.0
            return n
        arrival = self._ramp.speeds(n, self._ks_scratch, qd)
        if arrival and not self._qd_cmd.any():
            n = arrival  # coming to rest: the run ends where the target starts resting
        np.add(qd[:n], qd[1 : n + 1], out=q[1 : n + 1])
        q[1 : n + 1] *= 0.5 * TICK  # trapezoidal: exact for a constant acceleration in a tick
        np.add.accumulate(q[: n + 1], axis=0, out=q[: n + 1])
        np.subtract(qd[1 : n + 1], qd[:n], out=qdd[1 : n + 1])
        qdd[1 : n + 1] *= 1.0 / TICK
        return n

    def _commit_targets(self, done: int, made: int) -> None:
        """Take the first ``done`` of the ``made`` ticks :meth:`_targets` made."""
        self._q_t[:] = self._run_q[done]
        self._qd_t[:] = self._run_qd[done]
        self._qdd_t[:] = self._run_qdd[done]
        if self._mode == "speed":
            self._ramp.k += done
        elif self._mode == "move" and self._move_ends == done:
            self._mode, self._move = "idle", None

    def _build_state(self) -> ArmState:
        td, site = self._target_data, self._site
        td.qpos[:] = self._q_t
        mujoco.mj_kinematics(self.model, td)
        tool_target = _tool_vector(td.site_xpos[site], td.site_xmat[site], self._quat)
        if self._on_reference:
            q_actual, qd_actual = self._q_t.copy(), self._v_ref.copy()
            tool_actual = tool_target.copy()
        else:
            d = self.data
            mujoco.mj_kinematics(self.model, d)
            q_actual, qd_actual = d.qpos.copy(), d.qvel.copy()
            tool_actual = _tool_vector(d.site_xpos[site], d.site_xmat[site], self._quat)
        if self._noise_std > 0.0:
            q_actual += self._rng.normal(0.0, self._noise_std, 6)
            qd_actual += self._rng.normal(0.0, self._noise_std, 6)
        powered = self._safety_mode <= SafetyMode.PROTECTIVE_STOP
        return ArmState(
            time=self.time,
            q_actual=q_actual,
            qd_actual=qd_actual,
            q_target=self._q_t.copy(),
            qd_target=self._qd_t.copy(),
            tool_vector_actual=tool_actual,
            tool_vector_target=tool_target,
            robot_mode=int(RobotMode.RUNNING if powered else RobotMode.IDLE),
            safety_mode=int(self._safety_mode),
            qdd_target=self._qdd_t.copy(),
        )
