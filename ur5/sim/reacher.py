"""The UR5-2D reacher of SenseAct (``ReacherEnv``, ``UR5_default``, dof 2) as a Gymnasium env.

Velocity control of the shoulder-lift and elbow joints at dt = 0.04 s (5 controller ticks),
4 s episodes (100 steps, truncated, never terminated), a position target in (y, z) and the
``precision`` reward. Everything goes through the public methods of the arm backend
(``SimulatedArm`` by default), so a real-robot backend with the same methods can stand in.

Resets are SenseAct's ``zero`` reset, simulated in controller time: stopj(2), 0.5 s wait,
movej to q_ref in t = 2 s, 3 s wait; 437 ticks in all. One change: a movej that would take
a joint faster than the setup's ``reset_speed_limit`` (0.5 rad/s, which SenseAct defines and
never uses) is given the time it needs at that speed instead, and a 1.5 times longer wait;
a 2 s move exceeds it only from over 0.82 rad away, after a policy drove a joint to a
limit. With the ``fast`` clock that costs only CPU; with ``realtime`` each tick and step is
paced to the wall clock.

The backend is used only through ``state()``, ``tick()``, ``speedj``, ``stopj``, ``movej``,
``set_target`` and ``unlock_protective_stop`` (plus ``advance(n)`` when it has one), and only
the state fields ``time``, ``q_actual``, ``qd_actual``, ``q_target``, ``qd_target`` and
``safety_mode``. A backend whose ``tick()`` blocks on the robot's 125 Hz stream paces itself:
use the ``fast`` clock with it.

``render_mode="rgb_array"`` (with ``width``, ``height``) makes ``render()`` return a picture
of the arm and target (``render.py``: a separate model posed from ``q_actual``, so rendering
never changes the physics).

Gymnasium: ``gym.make("ppor.ur5.sim.reacher:ppor/UR5Reacher2D-v0")`` imports and makes it.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from ppor.clock import FastClock, RealtimeClock, make_clock
from ppor.ur5.sim.arm import TICK, SafetyMode, SimulatedArm
from ppor.ur5.sim.kinematics import forward_xyz
from ppor.ur5.sim.safety import SafetyFault, SafetyGuard, in_box, sanitize_action
from ppor.ur5.sim.setups import UR5_DEFAULT, UR5Setup

ENV_ID = "ppor/UR5Reacher2D-v0"
JOINTS = np.array([1, 2])  # shoulder lift, elbow
EE_AXES = np.array([1, 2])  # y, z of the base frame
DT = 0.04
TICKS_PER_STEP = round(DT / TICK)
EPISODE_STEPS = 100
SPEEDJ_ACCEL = 1.4  # the paper's Table IV
SPEEDJ_T_MIN = 0.008
RESET_STOP_ACCEL = 2.0
# Ticks a halt waits for the stop: speed_max 0.3 rad/s at RESET_STOP_ACCEL takes 0.15 s.
HALT_TICKS = 25
RESET_STOP_WAIT = 0.5
RESET_MOVE_T = 2.0

PSTOP_UNLOCK_AFTER = 2.0
MAX_PSTOPS = 10
PSTOP_WINDOW = 600.0


def reset_move_time(q_from: np.ndarray, q_to: np.ndarray, a: float, speed_limit: float) -> float:
    """The reset movej's ``t``: SenseAct's 2 s, or longer where a 2 s trapezoid at ``a``
    would peak above ``speed_limit``: then the trapezoid that cruises at exactly the limit."""
    dist = float(np.abs(np.asarray(q_to) - np.asarray(q_from)).max())
    if dist <= speed_limit * speed_limit / a:  # a triangle never reaches the limit
        return RESET_MOVE_T
    return max(RESET_MOVE_T, dist / speed_limit + speed_limit / a)


def reset_move_wait(t_move: float) -> float:
    """SenseAct's wait after the reset movej: max(1.5 t, 2) s."""
    return max(1.5 * t_move, 2.0)


def precision_reward(distance: float, dt: float = DT) -> float:
    """SenseAct's ``precision`` reward: (-d + exp(-d^2 / 0.01)) * dt / 0.008."""
    return (-distance + math.exp(-(distance * distance) / 0.01)) * dt / 0.008


def sample_target(
    rng: np.random.Generator, setup: UR5Setup = UR5_DEFAULT
) -> tuple[np.ndarray, np.ndarray]:
    """Random joint angles (within limits) whose flange lies in the buffered box; (q, xyz)."""
    q = setup.q_ref.copy()
    low, high = setup.angles_low[JOINTS], setup.angles_high[JOINTS]
    while True:
        q[JOINTS] = rng.uniform(low, high)
        xyz = np.array(forward_xyz(q))
        if in_box(xyz, setup.end_effector_low, setup.end_effector_high, setup.box_bound_buffer):
            return q, xyz


class UR5Reacher2D(gym.Env):
    """SenseAct's UR5 Reacher2D; see the module docstring for its semantics."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / DT)}

    def __init__(
        self,
        *,
        seed: int | None = None,
        clock: str = "fast",
        arm: Any = None,
        setup: UR5Setup = UR5_DEFAULT,
        episode_steps: int = EPISODE_STEPS,
        lookahead: bool = True,
        render_mode: str | None = None,
        width: int = 320,
        height: int = 240,
    ) -> None:
        """``clock``: "fast" or "realtime"; ``arm``: a SimulatedArm-like backend;
        ``lookahead``: the virtual-wall brake on top of SenseAct's overrides (safety.py);
        ``render_mode``: None or "rgb_array" (``width`` x ``height`` pictures)."""
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._render_size = (int(width), int(height))
        self._renderer: Any = None
        self.setup = setup
        self.arm = SimulatedArm(seed=seed) if arm is None else arm
        self._advance = getattr(self.arm, "advance", None)
        self.clock_kind = clock
        self.clock: FastClock | RealtimeClock = make_clock(clock, DT)
        self._tick_clock = RealtimeClock(TICK) if clock == "realtime" else None
        self.episode_steps = int(episode_steps)
        self.speed_max = float(setup.speed_max)
        self.reset_speed = float(setup.reset_speed_limit)
        self.guard = SafetyGuard(setup, JOINTS, DT, SPEEDJ_ACCEL, lookahead=lookahead)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        vel_bound = math.pi / self.speed_max  # the arm's joint speed limit, normalised
        high = np.array([2 * math.pi] * 2 + [vel_bound] * 2 + [2.0] * 2 + [1.0] * 2, np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self._act_low = np.full(2, -1.0)
        self._act_high = np.full(2, 1.0)
        self._seed = seed
        self._target = np.zeros(2)
        self._target_xyz = np.zeros(3)
        self._target_y = self._target_z = 0.0
        self._prev_action = np.zeros(2)
        self._qd = np.zeros(6)
        self._steps = 0
        self._pstop_since: float | None = None
        self._pstop_times: list[float] = []
        self.protective_stops = 0  # seen since the env was made
        self.clipped_actions = 0
        self.refused_actions = 0
        self.safety_overrides = 0
        self.last_reset_ticks = 0
        if seed is not None:
            self.action_space.seed(seed)

    # ---- gymnasium API -------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Zero reset in controller time, then a new random target."""
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None
        super().reset(seed=seed)
        self._clear_protective_stop()
        self.arm.stopj(RESET_STOP_ACCEL)
        ticks = self._wait_ticks(int(RESET_STOP_WAIT / TICK))
        q = self.setup.q_ref
        t_move = reset_move_time(self.arm.state().q_target, q, SPEEDJ_ACCEL, self.reset_speed)
        self.arm.movej(q, a=SPEEDJ_ACCEL, v=1.05, t=t_move)
        ticks += self._wait_ticks(int(round(reset_move_wait(t_move) / TICK, 6)))
        self.last_reset_ticks = ticks
        _, xyz = sample_target(self.np_random, self.setup)
        self._target = xyz[EE_AXES].copy()
        self._target_xyz = np.array(xyz, dtype=float)
        self._target_y, self._target_z = float(xyz[1]), float(xyz[2])
        self.arm.set_target(xyz)
        self.guard.reset()
        self._prev_action[:] = 0.0
        self._steps = 0
        state = self.arm.state()
        obs, distance = self._observe(state)
        self.clock.start()
        return obs, {"distance": distance, **self._counters()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Send one speedj (after sanitising and safety), run 5 ticks, observe and reward."""
        a, clipped, refused = sanitize_action(action, self._act_low, self._act_high)
        self.clipped_actions += clipped
        self.refused_actions += refused
        state = self.arm.state()
        kind = "none"
        if self._motion_allowed(state):
            qd = self._qd
            qd[:] = 0.0
            qd[JOINTS] = a * self.speed_max
            decision = self.guard.filter(qd, state.q_actual, state.q_target, state.qd_target)
            kind = decision.kind
            if kind != "none":
                self.safety_overrides += 1
            self.arm.speedj(decision.qd, decision.accel, SPEEDJ_T_MIN)
        state = self._run_ticks(TICKS_PER_STEP)
        self.clock.wait_next()
        self._prev_action[:] = a
        obs, distance = self._observe(state)
        reward = precision_reward(distance)
        self._steps += 1
        truncated = self._steps >= self.episode_steps
        info = {"distance": distance, "safety_override": kind, **self._counters()}
        return obs, reward, False, truncated, info

    def render(self) -> np.ndarray | None:
        """The arm and its target as an RGB array (render_mode "rgb_array"), else None."""
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from ppor.ur5.sim.render import ArmRenderer

            self._renderer = ArmRenderer(*self._render_size)
        return self._renderer.render(self.arm.state().q_actual, self._target_xyz)

    def halt(self) -> np.ndarray:
        """Stop the arm where it is, mid-episode, and observe afresh.

        For an actor that must hold between steps (lockstep): a real arm would otherwise
        keep executing its last speedj, unchecked by the safety guard, until the link's
        timeout. The episode goes on from the returned observation.
        """
        if self._motion_allowed(self.arm.state(), count=False):
            self.arm.stopj(RESET_STOP_ACCEL)
            self._wait_ticks(HALT_TICKS)
        self._prev_action = np.zeros(2)
        obs, _ = self._observe(self.arm.state())
        return obs

    def close(self) -> None:
        """Bring the arm to rest (and free the renderer)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._motion_allowed(self.arm.state(), count=False):
            self.arm.stopj(RESET_STOP_ACCEL)

    # ---- helpers -------------------------------------------------------------------------
    @property
    def target(self) -> np.ndarray:
        """The current target (y, z) in the base frame."""
        return self._target.copy()

    def _counters(self) -> dict[str, int]:
        return {
            "clipped_actions": self.clipped_actions,
            "refused_actions": self.refused_actions,
            "safety_overrides": self.safety_overrides,
        }

    def _observe(self, state: Any) -> tuple[np.ndarray, float]:
        _, y, z = forward_xyz(state.q_actual)
        dy, dz = y - self._target_y, z - self._target_z
        q, qd, inv = state.q_actual, state.qd_actual, 1.0 / self.speed_max
        prev = self._prev_action
        obs = np.array(
            [q[1], q[2], qd[1] * inv, qd[2] * inv, dy, dz, prev[0], prev[1]], dtype=np.float32
        )
        np.clip(obs, self.observation_space.low, self.observation_space.high, out=obs)
        return obs, math.hypot(dy, dz)

    def _run_ticks(self, n: int) -> Any:
        """n controller ticks; a backend's optional ``advance(n)`` skips the states between."""
        if self._advance is not None:
            return self._advance(n)
        for _ in range(n):
            state = self.arm.tick()
        return state

    def _wait_ticks(self, n: int) -> int:
        clock = self._tick_clock
        if clock is None:
            if n > 0:
                self._run_ticks(n)
            return n
        clock.start()
        for _ in range(n):
            self.arm.tick()
            clock.wait_next()
        return n

    def _motion_allowed(self, state: Any, *, count: bool = True) -> bool:
        """SenseAct's safety-mode rules: wait out and unlock protective stops, fail on others."""
        mode = int(state.safety_mode)
        if mode in (SafetyMode.NORMAL, SafetyMode.REDUCED, 0):
            self._pstop_since = None
            return True
        if mode == SafetyMode.PROTECTIVE_STOP:
            if not count:
                return False
            if self._pstop_since is None:
                self._pstop_since = float(state.time)
                self._pstop_times.append(self._pstop_since)
                self.protective_stops += 1
                recent = [t for t in self._pstop_times if self._pstop_since - t < PSTOP_WINDOW]
                self._pstop_times = recent
                if len(recent) > MAX_PSTOPS:
                    raise SafetyFault(
                        f"more than {MAX_PSTOPS} protective stops within {PSTOP_WINDOW:.0f} s"
                    )
            elif float(state.time) - self._pstop_since >= PSTOP_UNLOCK_AFTER:
                self.arm.unlock_protective_stop()
            return False
        if count:
            raise SafetyFault(f"UR5 in safety mode {mode}: stopping")
        return False

    def _clear_protective_stop(self) -> None:
        """At reset, wait out a protective stop (in controller ticks) and unlock it."""
        for _ in range(round((PSTOP_UNLOCK_AFTER + 1.0) / TICK) * (MAX_PSTOPS + 1)):
            if self._motion_allowed(self.arm.state()):
                return
            self._wait_ticks(1)
        raise SafetyFault("protective stop could not be unlocked")


def make_ur5_reacher(
    *, seed: int | None = None, clock: str = "fast", arm: Any = None, **options: Any
) -> gym.Env:
    """The UR5-2D reacher; ``options``: setup, episode_steps, lookahead, render_mode, width,
    height (see UR5Reacher2D)."""
    return UR5Reacher2D(seed=seed, clock=clock, arm=arm, **options)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=make_ur5_reacher, max_episode_steps=EPISODE_STEPS)
