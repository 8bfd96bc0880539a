"""The actor's real-time loop: act, step, record, hand off chunks; never touches the network.

One cycle: adopt a new policy if one is waiting in the slot (a reference swap between
cycles; the Agent was filled elsewhere: `policy_slot.PolicySlot` in this process, or
`shared_policy_slot.SharedPolicySlot` from the bus process's shared memory), sample an
action, step the env, write the row to a `Rollouts` (`loop_side.rollouts`: into an
in-process chunk that goes to an outbox's non-blocking `put`, or into the shared ring to the
bus process) saying whether it ends its chunk (episode end, `chunk_max` rows or a lockstep
batch boundary), wait for the next cycle (`pacing.Pacer`), and hand the cycle's stamps to
its `telemetry.LoopTelemetry`. Nothing here does I/O, so the same loop runs in tests, in the
safety bench and in the actor process.

Holds: the loop does not step the env (and counts the time) while it has no policy yet,
while a lockstep run waits for the learner, while paused, or when the outbox (or ring) is full
(backpressure: the episode is finished first, no row is ever dropped). After a hold or a
reset the pacing clock is re-anchored, so those gaps are not counted as cycles.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from ppor.actor.loop_side.pacing import Pacer
from ppor.actor.loop_side.policy_slot import PolicyHandle
from ppor.actor.loop_side.rollouts import ChunkWriter, Outbox, Rollouts
from ppor.actor.loop_side.telemetry import LoopTelemetry
from ppor.clock import OVERRUN_TOLERANCE

log = logging.getLogger("ppor.actor.loop")

_NS = 1_000_000_000


class StopFlag(Protocol):
    """A stop request the loop polls every cycle (a `threading.Event`, or one in shared memory)."""

    def is_set(self) -> bool: ...

    def set(self) -> None: ...


class PolicySource(Protocol):
    """Where the loop takes new policies from, at a cycle boundary: `PolicySlot` in this
    process, `SharedPolicySlot` over the bus's shared memory."""

    def take(self) -> PolicyHandle | None: ...

    def wait(self, timeout: float) -> bool: ...


@dataclass(frozen=True)
class LoopConfig:
    """Options of the loop; `dt` is the nominal period (0: unpaced) for jitter/overruns."""

    chunk_max: int = 256
    lockstep_batch: int | None = None
    dt: float = 0.0
    overrun_tolerance: float = OVERRUN_TOLERANCE  # of dt: clock.OverrunRule
    hold_poll_s: float = 0.002
    seed: int = 0
    deterministic: bool = False


class ActorLoop:
    """The RT loop over one env; `run` may be called repeatedly (state carries over)."""

    def __init__(
        self,
        env: gym.Env,
        clock: Pacer,
        slot: PolicySource,
        outbox: Outbox | Rollouts,
        *,
        actor_id: str = "actor",
        config: LoopConfig | None = None,
        seq_base: int = 0,
        episode_base: int = 0,
        stop: StopFlag | None = None,
        paused: Callable[[], bool] | None = None,
    ) -> None:
        """`outbox`: an Outbox (chunks are made here, numbered from `seq_base`) or a
        Rollouts, which numbers its chunks itself. `paused`: a pause request from outside
        (e.g. shared memory), besides `pause()`."""
        self.env = env
        self.clock = clock
        self.slot = slot
        self.actor_id = actor_id
        self.cfg = cfg = config or LoopConfig()
        if cfg.chunk_max < 1:
            raise ValueError("chunk_max must be >= 1")
        if cfg.lockstep_batch is not None and cfg.lockstep_batch < 1:
            raise ValueError("lockstep_batch must be >= 1")
        self.stop_event = stop or threading.Event()
        self.obs_dim = int(env.observation_space.shape[0])
        self.act_dim = int(env.action_space.shape[0])
        self._low = np.asarray(env.action_space.low, np.float32)
        self._high = np.asarray(env.action_space.high, np.float32)
        self._clipped = np.empty(self.act_dim, np.float32)
        self._finite = np.empty(self.act_dim, bool)  # the per-cycle check writes here, no alloc
        # what replaces a non-finite action: zero (for velocity control: hold), in the box
        self._safe = np.clip(np.zeros(self.act_dim, np.float32), self._low, self._high)
        self.rng = np.random.default_rng(cfg.seed)
        self._reset_seed: int | None = cfg.seed
        self.policy: PolicyHandle | None = None
        self.rollouts: Rollouts = (
            outbox
            if hasattr(outbox, "write")
            else ChunkWriter(outbox, actor_id, cfg.chunk_max, self.obs_dim, self.act_dim, seq_base)
        )  # type: ignore[assignment]
        self.next_episode = episode_base
        self._episode_id = -1
        self._obs: np.ndarray | None = None
        self._ep_ret = 0.0
        self._ep_len = 0
        self.paused = False
        self._paused_from = paused
        # counters (read by the stats thread; plain ints and floats)
        self.steps = 0
        self.episodes = 0
        self.halts = 0  # holds that stopped the arm first
        self.actions_non_finite = 0  # env steps taken with the safe action (not in `steps`)
        self.swaps = 0
        self.telemetry = LoopTelemetry(cfg.dt, cfg.overrun_tolerance, clock)
        self._cycle_ns = 0  # when the cycle being run began (perf_counter_ns)
        self.returns: collections.deque[float] = collections.deque(maxlen=100)
        self.successes: collections.deque[float] = collections.deque(maxlen=100)
        self.return_last = float("nan")
        self.wait_s = {"weights": 0.0, "lockstep": 0.0, "backpressure": 0.0, "pause": 0.0}
        self._first_policy_ns: int | None = None
        self._hold_reason: str | None = None
        self._hold_started = 0

    # ---- chunks ------------------------------------------------------------------------------
    @property
    def held(self) -> collections.deque[Any]:
        """What the outbox or ring could not take yet (chunks or rows), oldest first."""
        return self.rollouts.held

    @property
    def next_seq(self) -> int:
        return self.rollouts.next_seq

    @property
    def chunks(self) -> int:
        return self.rollouts.chunks

    def finish_chunk(self) -> None:
        """Close the chunk being filled (it goes out, or is held if there is no room)."""
        self.rollouts.finish()

    def flush_held(self) -> None:
        """Hand held chunks or rows on, oldest first, while there is room."""
        self.rollouts.flush()

    # ---- control (any thread) --------------------------------------------------------------
    @property
    def holding(self) -> str | None:
        """Why the loop is holding now (weights, lockstep, backpressure, pause), or None."""
        return self._hold_reason

    def request_stop(self) -> None:
        """Make `run` return after the current cycle (the partial chunk is handed off)."""
        self.stop_event.set()

    def pause(self) -> None:
        """Hold at the next episode boundary until `resume`."""
        self.paused = True

    def resume(self) -> None:
        self.paused = False

    # ---- the loop ----------------------------------------------------------------------------
    def run(self, max_steps: int | None = None, *, flush: bool = True) -> int:
        """Cycle until `max_steps` more transitions, or a stop request; returns steps taken.

        `flush` hands the partial chunk off at the end (a stop); without it the next `run`
        continues filling the same chunk.
        """
        start_steps = self.steps
        self._anchor()
        while not self.stop_event.is_set():
            if max_steps is not None and self.steps - start_steps >= max_steps:
                break
            self.cycle()
        self._end_hold()
        if flush:
            self.finish_chunk()
            self.flush_held()
        return self.steps - start_steps

    def cycle(self) -> None:
        """One control cycle, or one short hold."""
        self._cycle_ns = time.perf_counter_ns()
        got = self.slot.take()
        if got is not None:
            self._adopt(got)
        if self.held:
            self.flush_held()
        reason = self._hold_needed()
        if reason is not None:
            self._hold(reason)
            return
        if self._hold_reason is not None:
            self._end_hold()
            self._anchor()
        if self._obs is None:
            self._reset()
            # Weights that arrived during the reset (seconds on the robot) act from its
            # first step, not one cycle later.
            got = self.slot.take()
            if got is not None:
                self._adopt(got)
        self._step()

    def _hold_needed(self) -> str | None:
        if self.policy is None:
            return "weights"
        at_boundary = self._obs is None
        if at_boundary and self.held:
            return "backpressure"
        if at_boundary and (self.paused or (self._paused_from is not None and self._paused_from())):
            return "pause"
        b = self.cfg.lockstep_batch
        if b is not None and self.policy.iteration < self.steps // b:
            return "lockstep"
        return None

    def _hold(self, reason: str) -> None:
        now = time.perf_counter_ns()
        if self._hold_reason != reason:
            self._end_hold(now)
            self._hold_reason, self._hold_started = reason, now
            self._halt_arm()
            if reason == "weights":
                log.info("actor %s: waiting for the first weights", self.actor_id)
            elif reason == "backpressure":
                log.warning(
                    "actor %s: outbox full, holding with %d %s until there is room",
                    self.actor_id,
                    len(self.held),
                    self.rollouts.held_what,
                )
            else:
                log.debug("actor %s: holding (%s)", self.actor_id, reason)
        if reason in ("weights", "lockstep"):
            self.slot.wait(self.cfg.hold_poll_s)
        else:
            time.sleep(self.cfg.hold_poll_s)

    def _halt_arm(self) -> None:
        """Every hold stops the arm first, if the env can: a real arm would otherwise keep
        moving on its last command until the link's timeout. Inside an episode (lockstep)
        the episode resumes from the fresh observation; the gap shows as a segment end
        (next_obs != obs) in the data. Before the first weights there is nothing to stop."""
        halt = getattr(self.env.unwrapped, "halt", None)
        if halt is None or self.policy is None:
            return
        obs = halt()
        if self._obs is not None:
            self._obs = obs
        self.halts += 1

    def _end_hold(self, now: int | None = None) -> None:
        if self._hold_reason is None:
            return
        now = time.perf_counter_ns() if now is None else now
        self.wait_s[self._hold_reason] += (now - self._hold_started) / _NS
        self._hold_reason = None

    def _anchor(self) -> None:
        """Re-anchor pacing and period measurement (after a hold or a reset)."""
        self.clock.start()
        self.telemetry.anchor(time.perf_counter_ns())

    def _adopt(self, handle: PolicyHandle) -> None:
        if handle.agent.obs_dim != self.obs_dim or handle.agent.act_dim != self.act_dim:
            log.error(
                "actor %s: weights v%d are for obs %d / act %d, this env has %d / %d; ignored",
                self.actor_id,
                handle.version,
                handle.agent.obs_dim,
                handle.agent.act_dim,
                self.obs_dim,
                self.act_dim,
            )
            return
        if self.policy is None:
            self._first_policy_ns = time.perf_counter_ns()
            log.info("actor %s: acting with weights v%d", self.actor_id, handle.version)
        self.policy = handle
        self.swaps += 1
        self.telemetry.adopted(handle)

    def _reset(self) -> None:
        obs, _ = self.env.reset(seed=self._reset_seed)
        self._reset_seed = None
        self._obs = np.asarray(obs, dtype=np.float32)
        self._episode_id = self.next_episode
        self.next_episode += 1
        self._ep_ret, self._ep_len = 0.0, 0
        self._anchor()

    def _step(self) -> None:
        policy = self.policy
        assert policy is not None and self._obs is not None
        obs = self._obs
        t0 = time.perf_counter_ns()
        action, logp = policy.agent.act(obs, self.rng, self.cfg.deterministic)
        t_act = time.perf_counter_ns()
        if not (np.isfinite(action, out=self._finite).all() and math.isfinite(logp)):
            self._step_non_finite(t0, t_act)
            return
        np.clip(action, self._low, self._high, out=self._clipped)
        nxt, reward, terminated, truncated, info = self.env.step(self._clipped)
        t_env = time.perf_counter_ns()
        self.clock.wait_next()
        wake = time.perf_counter_ns()
        self.steps += 1
        self._ep_ret += float(reward)
        self._ep_len += 1
        done = bool(terminated or truncated)
        b = self.cfg.lockstep_batch
        end = (
            done
            or self.rollouts.pending + 1 >= self.cfg.chunk_max
            or (b is not None and self.steps % b == 0)
        )
        self.rollouts.write(obs, nxt, action, reward, terminated, truncated, logp,
                            policy.version, self._episode_id, end)  # fmt: skip
        self.telemetry.cycle(self._cycle_ns, t0, t_act, t_env, wake)
        if done:
            self._end_episode(info)
        else:
            self._obs = np.array(nxt, dtype=np.float32)

    def _step_non_finite(self, t0: int, t_act: int) -> None:
        """A NaN or inf from the policy (action or log-prob) never reaches the env: np.clip
        would pass a NaN on. The env gets the safe action instead (zero, into the action box:
        zero velocity holds the arm), so the arm is still commanded this cycle. No row is
        written and no transition counted: the step is no sample of the policy, and a chunk
        carrying a NaN could never be delivered (the codec refuses it whole). The data shows
        the gap as a segment end (next_obs != the next row's obs), as after a halt."""
        self.actions_non_finite += 1
        n = self.actions_non_finite
        if n & (n - 1) == 0:  # 1, 2, 4, 8, ...: said, never flooding the log
            log.warning(
                "actor %s: the policy gave a non-finite action or log-prob (%d so far); "
                "sent the safe action %s instead",
                self.actor_id,
                n,
                self._safe.tolist(),
            )
        nxt, reward, terminated, truncated, info = self.env.step(self._safe.copy())
        t_env = time.perf_counter_ns()
        self.clock.wait_next()
        self._ep_ret += float(reward)
        self.telemetry.cycle(self._cycle_ns, t0, t_act, t_env, time.perf_counter_ns())
        if terminated or truncated:
            self.finish_chunk()  # the episode's last row is already written
            self._end_episode(info)
        else:
            self._obs = np.array(nxt, dtype=np.float32)

    def _end_episode(self, info: dict[str, Any]) -> None:
        self.episodes += 1
        self.return_last = self._ep_ret
        self.returns.append(self._ep_ret)
        succ = info.get("is_success")
        if succ is not None:
            self.successes.append(float(succ))
        self._obs = None

    # ---- statistics (any thread) -------------------------------------------------------------
    def stats(self) -> dict[str, float | int]:
        """The loop's numbers for Stats messages (NaN-free: absent values are left out)."""
        out: dict[str, float | int] = {
            "steps": self.steps,
            "episodes": self.episodes,
            "halts": self.halts,
            "actions_non_finite": self.actions_non_finite,
            "chunks": self.chunks,
            "held": len(self.held),
            "swaps": self.swaps,
            **self.telemetry.stats(),
        }
        if self.returns:
            out["return_last"] = float(self.return_last)
            returns = list(self.returns)
            out["return_mean_100"] = sum(returns) / len(returns)
        if self.successes:
            successes = list(self.successes)
            out["success_mean_100"] = sum(successes) / len(successes)
        if self.policy is not None:
            out["policy_version"] = self.policy.version
            out["policy_iteration"] = self.policy.iteration
        waits = dict(self.wait_s)
        if self._hold_reason is not None:  # count a hold in progress
            waits[self._hold_reason] += (time.perf_counter_ns() - self._hold_started) / _NS
        for k, v in waits.items():
            out[f"{k}_wait_s"] = float(v)
        if self._first_policy_ns is not None:
            wall = (time.perf_counter_ns() - self._first_policy_ns) / _NS
            idle = waits["lockstep"] + waits["backpressure"]
            out["wall_s"] = float(wall)
            out["idle_fraction"] = float(idle / wall) if wall > 0 else 0.0
        return out
