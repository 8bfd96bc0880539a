"""The actor's real-time loop: act, step, record, hand off chunks; never touches the network.

One cycle: adopt a new policy if one is waiting in the slot (a reference swap between
cycles; the Agent was filled elsewhere: `PolicySlot` in this process, or
`actor.shared.SharedPolicySlot` from the bus process's shared memory), sample an action,
step the env, write the row to a `Rollouts` (`actor.rows`: into an in-process chunk that
goes to an outbox's non-blocking `put`, or into the shared ring to the bus process) saying
whether it ends its chunk (episode end, `chunk_max` rows or a lockstep batch boundary), and
wait for the next cycle. Nothing here does I/O, so the same loop runs in tests, in the
serial mode and in the actor process.

Holds: the loop does not step the env (and counts the time) while it has no policy yet,
while a lockstep run waits for the learner, while paused, or when the outbox (or ring) is full
(backpressure: the episode is finished first, no row is ever dropped). After a hold or a
reset the pacing clock is re-anchored, so those gaps are not counted as cycles.

Cycle statistics are the loop's own: histograms (10 µs bins, O(1) per cycle, over the whole
run) of the period between the ends of consecutive cycles (`time.perf_counter_ns`) and of
its jitter |period - dt|, so they mean the same whether the loop's clock or the env (a
realtime reacher, the UR5 link's 125 Hz stream) paces the cycle, and reading them from the
stats thread costs the loop nothing.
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

from ppor.actor.histogram import Histogram
from ppor.actor.rows import ChunkWriter, Outbox, Rollouts
from ppor.clock import OVERRUN_TOLERANCE, OverrunRule
from ppor.policy.networks import Agent

__all__ = [
    "ActorLoop", "EnvPaced", "Histogram", "LoopConfig", "Outbox", "Pacer", "PolicyHandle",
    "PolicySlot", "Rollouts", "StopFlag",
]  # fmt: skip

log = logging.getLogger("ppor.actor.loop")

_NS = 1_000_000_000
# Where an overrun cycle's period went, ns, from the previous cycle's end: the rest of that
# cycle (row write, bookkeeping), then this one's weights swap and hold checks, the policy's
# act, the env's step (with its own pacing, for an env that paces itself) and the loop's
# clock wait; then the pacing clock's own account of the cycle: its busy time (work between
# its wake-ups) and how late it woke after its deadline (-1: a clock that does not say).
OVERRUN_PHASES = ("tail", "swap", "act", "env", "wait", "clock_busy", "clock_late")


class Pacer(Protocol):
    """What the loop needs of a clock: re-anchor (`start`) and wait for the next cycle."""

    def start(self) -> None: ...

    def wait_next(self) -> None: ...


class StopFlag(Protocol):
    """A stop request the loop polls every cycle (a `threading.Event`, or one in shared memory)."""

    def is_set(self) -> bool: ...

    def set(self) -> None: ...


class EnvPaced:
    """The pacer of an env that paces itself (realtime reacher, real UR5 link).

    `wait_next` does nothing: the env's `step` already waited. `start` re-anchors the env's
    own clock (when it has one) after a hold, so the hold is not taken for an overrun.
    """

    def __init__(self, env_clock: Pacer | None = None) -> None:
        self.env_clock = env_clock

    def start(self) -> None:
        if self.env_clock is not None:
            self.env_clock.start()

    def wait_next(self) -> None:
        return None

    @property
    def last_busy_ns(self) -> int:
        """The env clock's account of the latest cycle (-1 without one)."""
        return getattr(self.env_clock, "last_busy_ns", -1)

    @property
    def last_late_ns(self) -> int:
        return getattr(self.env_clock, "last_late_ns", -1)


@dataclass(frozen=True)
class PolicyHandle:
    """A built policy and where it came from.

    `t_ns` is the Weights envelope's timestamp (the learner's `time.monotonic_ns`, same
    machine): the weights-to-action latency runs from it, or from the end of the reset or
    hold during which the weights came (the arm could not act on them sooner), to the first
    action taken with them. `arrived_ns`, when known, is when they reached this host (the
    actor's bus process stamps it): the latency from it is this host's own share.
    """

    agent: Agent
    version: int
    iteration: int
    t_ns: int | None = None  # None: don't time it (e.g. fetched from a stored reply)
    arrived_ns: int | None = None


class PolicySlot:
    """One-place mailbox from the weights thread to the RT loop: only the newest counts."""

    def __init__(self) -> None:
        self._pending: PolicyHandle | None = None
        self._taken: tuple[PolicyHandle | None, PolicyHandle | None] = (None, None)
        self._lock = threading.Lock()
        self._event = threading.Event()
        self.offered = 0

    def offer(self, handle: PolicyHandle) -> None:
        """Place a policy for the loop to adopt at its next cycle (replaces one not yet taken)."""
        with self._lock:
            self._pending = handle
            self.offered += 1
        self._event.set()

    def take(self) -> PolicyHandle | None:
        """The waiting policy, if any (and the slot is emptied)."""
        if self._pending is None:  # the common case: no lock taken
            return None
        with self._lock:
            got, self._pending = self._pending, None
            self._taken = (got, self._taken[0])
            self._event.clear()
        return got

    def in_use(self) -> list[Agent]:
        """Agents the loop may be acting with or about to take: the pending one and the
        last two taken (the loop's current policy is one of those). Any other may be reused."""
        with self._lock:
            handles = (self._pending, *self._taken)
        return [h.agent for h in handles if h is not None]

    def wait(self, timeout: float) -> bool:
        """Block up to `timeout` s until a policy is offered (used only while holding)."""
        return self._event.wait(timeout)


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
        slot: PolicySlot,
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
        self.cycles = 0
        self.episodes = 0
        self.halts = 0  # holds that stopped the arm first
        self.actions_non_finite = 0  # env steps taken with the safe action (not in `steps`)
        self.swaps = 0
        self.overruns = 0
        # the latest overrun cycles, for stall attribution: (start, period) ns, then where the
        # period went (OVERRUN_PHASES), so that an own overrun names its phase
        self._overrun_log = np.zeros((256, 2 + len(OVERRUN_PHASES)), dtype=np.int64)
        self._cycle_ns = 0  # when the cycle being run began (perf_counter_ns)
        self.returns: collections.deque[float] = collections.deque(maxlen=100)
        self.successes: collections.deque[float] = collections.deque(maxlen=100)
        self.return_last = float("nan")
        self.wait_s = {"weights": 0.0, "lockstep": 0.0, "backpressure": 0.0, "pause": 0.0}
        self.period_hist = Histogram()  # 10 µs bins up to 200 ms
        self.jitter_hist = Histogram()
        self.act_hist = Histogram()
        self._latency_ns = np.zeros(1024, np.int64)
        self.latencies = 0
        self._arrival_ns = np.zeros(1024, np.int64)
        self.arrivals = 0
        self._latency_cache: dict[str, tuple[int, dict[str, float]]] = {}
        self._dt_ns = round(cfg.dt * _NS)
        self._overrun_rule = OverrunRule.of(cfg.dt, cfg.overrun_tolerance)
        self._last_wake: int | None = None
        self._started_ns: int | None = None
        self._first_policy_ns: int | None = None
        self._hold_reason: str | None = None
        self._hold_started = 0
        self._time_pending: int | None = None  # a swapped-in policy's t_ns, timed at its act
        self._arrival_pending: int | None = None  # and its arrived_ns
        self._resumed_ns = 0  # monotonic ns when cycling last resumed (after a reset or hold)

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
        if self._started_ns is None:
            self._started_ns = time.perf_counter_ns()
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
                    getattr(self.rollouts, "held_what", "chunks"),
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
        self._last_wake = time.perf_counter_ns()
        self._resumed_ns = time.monotonic_ns()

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
        self._time_pending = handle.t_ns
        self._arrival_pending = handle.arrived_ns if handle.t_ns is not None else None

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
        if self._time_pending is not None:
            now = time.monotonic_ns()
            self._record_latency(now - max(self._time_pending, self._resumed_ns))
            self._time_pending = None
            if self._arrival_pending is not None:
                ns = max(now - max(self._arrival_pending, self._resumed_ns), 0)
                self._arrival_ns[self.arrivals % len(self._arrival_ns)] = ns
                self.arrivals += 1
                self._arrival_pending = None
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
        self._record_cycle(wake, t0, t_act, t_env)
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
        self._record_cycle(time.perf_counter_ns(), t0, t_act, t_env)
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

    def _record_cycle(self, wake: int, t0: int, t_act: int, t_env: int) -> None:
        """`t0`/`t_act`: around the policy's act; `t_env`: the env's step returned."""
        last, self._last_wake = self._last_wake, wake
        if last is None:
            return
        period = wake - last
        self.period_hist.add(period)
        self.act_hist.add(t_act - t0)
        self.cycles += 1
        if self._dt_ns:
            self.jitter_hist.add(abs(period - self._dt_ns))
            if self._overrun_rule.lateness(last, wake) is not None:
                self._log_overrun(last, period, t0, t_act, t_env, wake)

    def _log_overrun(
        self, last: int, period: int, t0: int, t_act: int, t_env: int, wake: int
    ) -> None:
        """Where an overrun cycle's period went (rare: the only work is here, not per cycle).
        A cycle that began with a reset or a hold was re-anchored, so its start is `last`."""
        start = max(self._cycle_ns, last)
        clock = self.clock
        self._overrun_log[self.overruns % len(self._overrun_log)] = (
            last, period, start - last, t0 - start, t_act - t0, t_env - t_act, wake - t_env,
            getattr(clock, "last_busy_ns", -1), getattr(clock, "last_late_ns", -1),
        )  # fmt: skip
        self.overruns += 1

    def overrun_events(self) -> list[tuple[int, int]]:
        """The latest overrun cycles, oldest first, each as the time it was late: (when it
        should have ended, by how long it did not), ns. A stall that made it late overlaps
        that stretch; one earlier in the period (while the loop slept) did not delay it."""
        dt = self._dt_ns
        return [(e[0] + dt, e[1] - dt) for e in self._overrun_rows()]

    def overrun_phases(self) -> list[dict[str, int]]:
        """Where each of the latest overrun cycles' period went, ns (OVERRUN_PHASES), oldest
        first: the same cycles as `overrun_events`."""
        return [dict(zip(OVERRUN_PHASES, e[2:], strict=True)) for e in self._overrun_rows()]

    def _overrun_rows(self) -> list[tuple[int, ...]]:
        n, cap = self.overruns, len(self._overrun_log)
        return [
            tuple(int(x) for x in self._overrun_log[i % cap]) for i in range(max(0, n - cap), n)
        ]

    def _record_latency(self, ns: int) -> None:
        self._latency_ns[self.latencies % len(self._latency_ns)] = max(ns, 0)
        self.latencies += 1

    # ---- statistics (any thread) -------------------------------------------------------------
    def _latency_summary(self, name: str, ring: np.ndarray, count: int) -> dict[str, float]:
        """p50/p99/max of a latency ring, recomputed only when it got new entries."""
        cached = self._latency_cache.get(name)
        if cached is not None and cached[0] == count:
            return cached[1]
        m = min(count, len(ring))
        out: dict[str, float] = {}
        if m:
            lat = ring[:m] / 1e6
            p50, p99 = np.percentile(lat, [50, 99])
            out = {f"{name}_p50_ms": float(p50), f"{name}_p99_ms": float(p99),
                   f"{name}_max_ms": float(lat.max())}  # fmt: skip
        self._latency_cache[name] = (count, out)
        return out

    def stats(self) -> dict[str, float | int]:
        """The loop's numbers for Stats messages (NaN-free: absent values are left out)."""
        out: dict[str, float | int] = {
            "cycles": self.cycles,
            "steps": self.steps,
            "episodes": self.episodes,
            "halts": self.halts,
            "actions_non_finite": self.actions_non_finite,
            "chunks": self.chunks,
            "held": len(self.held),
            "overruns": self.overruns,
            "swaps": self.swaps,
            "dt_ms": self.cfg.dt * 1e3,
        }
        if self.cycles:
            ph, jh = self.period_hist, self.jitter_hist
            out["cycle_mean_ms"] = ph.mean_ms()
            out["cycle_p99_ms"] = ph.quantile_ms(0.99)
            out["cycle_max_ms"] = ph.max_ns / 1e6
            if self._dt_ns:
                out["jitter_p50_ms"], out["jitter_p99_ms"] = jh.quantiles_ms(0.5, 0.99)
                out["jitter_max_ms"] = jh.max_ns / 1e6
            out["act_p99_ms"] = self.act_hist.quantile_ms(0.99)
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
        out.update(self._latency_summary("weights_latency", self._latency_ns, self.latencies))
        out.update(
            self._latency_summary("weights_arrival_latency", self._arrival_ns, self.arrivals)
        )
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
