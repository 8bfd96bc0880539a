"""The loop's cycle timing: periods, jitter, act time, overruns and where they went, and
the weights-to-action latency; written by the loop at one point per cycle.

The loop hands `LoopTelemetry.cycle` the stamps it took anyway (when the cycle began, around
the policy's act, after the env's step, after the wait), once per cycle that stepped the
env, and says when cycling (re)starts (`anchor`, after a hold or a reset) and when it
adopted a policy (`adopted`); nothing else of the loop's is timed. A cycle is O(1) here:
three histogram adds (10 µs bins over the whole run, `Histogram`), an overrun check, and
for an overrun cycle (rare) a row of where its period went. Reading (`stats`, the overrun
lists) happens on the stats thread or at the end, and costs the loop nothing.

Periods run between the ends of consecutive cycles, on ``time.perf_counter_ns``, so they
mean the same whether the loop's clock or the env (a realtime reacher, the UR5 link's
125 Hz stream) paces the cycle. On Linux that is CLOCK_MONOTONIC, the clock of the
learner's ``time.monotonic_ns`` stamp on its weights and of the bus's arrival stamp: the
latency of a version runs from those (or from the end of the hold or reset it came in) to
the end of the first act with it.
"""

from __future__ import annotations

import numpy as np

from ppor.actor.loop_side.histogram import Histogram
from ppor.actor.loop_side.pacing import Pacer
from ppor.actor.loop_side.policy_slot import PolicyHandle
from ppor.clock import OverrunRule

_NS = 1_000_000_000
# Where an overrun cycle's period went, ns, from the previous cycle's end: the rest of that
# cycle (row write, bookkeeping), then this one's weights swap and hold checks, the policy's
# act, the env's step (with its own pacing, for an env that paces itself) and the loop's
# clock wait; then the pacing clock's own account of the cycle: its busy time (work between
# its wake-ups) and how late it woke after its deadline (-1: a clock that does not say).
OVERRUN_PHASES = ("tail", "swap", "act", "env", "wait", "clock_busy", "clock_late")
LATENCIES = 1024  # the latest weights latencies kept for their percentiles


class LoopTelemetry:
    """The loop's cycle timing (see the module docstring); `dt` 0: unpaced (no jitter or
    overruns)."""

    def __init__(self, dt: float, overrun_tolerance: float, pacer: Pacer) -> None:
        self.dt = dt
        self.pacer = pacer
        self._dt_ns = round(dt * _NS)
        self._overrun_rule = OverrunRule.of(dt, overrun_tolerance)
        self.cycles = 0
        self.overruns = 0
        self.period_hist = Histogram()  # 10 µs bins up to 200 ms
        self.jitter_hist = Histogram()
        self.act_hist = Histogram()
        # the latest overrun cycles, for stall attribution: (start, period) ns, then where the
        # period went (OVERRUN_PHASES), so that an own overrun names its phase
        self._overrun_log = np.zeros((256, 2 + len(OVERRUN_PHASES)), dtype=np.int64)
        self._latency_ns = np.zeros(LATENCIES, np.int64)
        self.latencies = 0
        self._arrival_ns = np.zeros(LATENCIES, np.int64)
        self.arrivals = 0
        self._latency_cache: dict[str, tuple[int, dict[str, float]]] = {}
        self._last_wake: int | None = None
        self._resumed_ns = 0  # when cycling last resumed (after a reset or hold)
        self._time_pending: int | None = None  # a swapped-in policy's t_ns, timed at its act
        self._arrival_pending: int | None = None  # and its arrived_ns

    # ---- the loop's calls ------------------------------------------------------------------
    def anchor(self, now: int) -> None:
        """Cycling (re)starts at `now`: the next period runs from it, and a policy that came
        during the gap is timed from it."""
        self._last_wake = now
        self._resumed_ns = now

    def adopted(self, handle: PolicyHandle) -> None:
        """Time `handle` at its first act (if it carries a send time)."""
        self._time_pending = handle.t_ns
        self._arrival_pending = handle.arrived_ns if handle.t_ns is not None else None

    def cycle(self, start: int, t0: int, t_act: int, t_env: int, wake: int) -> None:
        """One cycle's stamps: it began at `start`, acted from `t0` to `t_act`, the env's step
        returned at `t_env`, the wait at `wake`."""
        if self._time_pending is not None:
            self._record_latency(t_act)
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
                self._log_overrun(last, period, start, t0, t_act, t_env, wake)

    def _record_latency(self, now: int) -> None:
        assert self._time_pending is not None
        ns = now - max(self._time_pending, self._resumed_ns)
        self._latency_ns[self.latencies % LATENCIES] = max(ns, 0)
        self.latencies += 1
        self._time_pending = None
        if self._arrival_pending is not None:
            ns = now - max(self._arrival_pending, self._resumed_ns)
            self._arrival_ns[self.arrivals % LATENCIES] = max(ns, 0)
            self.arrivals += 1
            self._arrival_pending = None

    def _log_overrun(
        self, last: int, period: int, start: int, t0: int, t_act: int, t_env: int, wake: int
    ) -> None:
        """Where an overrun cycle's period went (rare: the only work is here, not per cycle).
        A cycle that began with a reset or a hold was re-anchored, so its start is `last`."""
        start = max(start, last)
        pacer = self.pacer
        self._overrun_log[self.overruns % len(self._overrun_log)] = (
            last, period, start - last, t0 - start, t_act - t0, t_env - t_act, wake - t_env,
            pacer.last_busy_ns, pacer.last_late_ns,
        )  # fmt: skip
        self.overruns += 1

    # ---- reading (any thread) --------------------------------------------------------------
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
        """The timing numbers for Stats messages (NaN-free: absent values are left out)."""
        out: dict[str, float | int] = {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "dt_ms": self.dt * 1e3,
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
        out.update(self._latency_summary("weights_latency", self._latency_ns, self.latencies))
        out.update(
            self._latency_summary("weights_arrival_latency", self._arrival_ns, self.arrivals)
        )
        return out
