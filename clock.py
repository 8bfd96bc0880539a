"""Cycle pacing for the actor loop: as fast as possible, or paced to wall-clock dt.

``RealtimeClock`` keeps a fixed grid of deadlines (no drift): it sleeps until shortly before
the next one and busy-waits the last stretch on ``time.perf_counter_ns`` (monotonic), since
``time.sleep`` alone wakes up to a millisecond late. A cycle that starts after its deadline
plus a tolerance does not wait: the grid re-anchors at that moment instead of firing a burst
of catch-up cycles. What an overrun is, is ``OverrunRule``'s alone, for this clock and the
actor's loop. Every cycle's period and busy time go into a preallocated ring buffer, so a
cycle allocates nothing; ``stats()`` summarises them on demand.
"""

from __future__ import annotations

import gc
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

_NS = 1_000_000_000
# The GIL switch interval of a process with a time-critical thread (the actor's loop, the UR5
# link): another thread holding the GIL gives it up after this long, not after 5 ms.
REALTIME_SWITCH_INTERVAL_S = 0.0005
OVERRUN_TOLERANCE = 0.1  # of dt: how far past its deadline a cycle may wake


@dataclass(frozen=True)
class OverrunRule:
    """The one definition of an overrun, for every paced loop (this clock, the actor's loop).

    A cycle overran when it woke, measured after the wake-up returned, more than
    ``tolerance_ns`` past its deadline, ``dt_ns`` after the previous cycle's wake-up: its
    period was over dt + tolerance. Measured after the wake, a sleep that itself wakes late
    counts as much as work that ran long. From the previous wake-up, not a fixed grid, so a
    loop paced by another clock (the UR5 controller's stream) cannot drift into overruns.
    """

    dt_ns: int
    tolerance_ns: int

    @classmethod
    def of(cls, dt: float, tolerance: float = OVERRUN_TOLERANCE) -> OverrunRule:
        """The rule for period ``dt`` (s), ``tolerance`` a fraction of dt."""
        return cls(round(dt * _NS), round(dt * tolerance * _NS))

    def lateness(self, last_wake_ns: int, wake_ns: int) -> int | None:
        """How far past its deadline the cycle woke (ns) when that is an overrun, else None
        (and always None unpaced, dt = 0)."""
        late = wake_ns - last_wake_ns - self.dt_ns
        return late if self.dt_ns > 0 and late > self.tolerance_ns else None


@dataclass(frozen=True)
class CycleStats:
    """Summary of recorded cycles, in seconds; jitter is |period - dt|."""

    count: int
    dt: float
    mean: float
    p50: float
    p99: float
    max: float
    jitter_p50: float
    jitter_p99: float
    jitter_max: float
    busy_p50: float
    busy_p99: float
    busy_max: float
    overruns: int

    def as_dict(self) -> dict[str, float | int]:
        """Plain dict, for JSON and status messages."""
        return asdict(self)


class _CycleRecorder:
    """Ring buffers of cycle periods and busy times (ns) with an overrun count."""

    def __init__(self, dt: float, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.dt = float(dt)
        self._periods = np.zeros(capacity, dtype=np.int64)
        self._busy = np.zeros(capacity, dtype=np.int64)
        self._n = 0
        self.overruns = 0
        self._last_wake: int | None = None
        # the latest cycle's work between wake-ups and how late its wake-up came after its
        # deadline (ns), read by the loop when that cycle overran
        self.last_busy_ns = 0
        self.last_late_ns = 0
        # (deadline, lateness) of the latest overruns, for stall attribution (bench.stalls)
        self._overrun_log = np.zeros((256, 2), dtype=np.int64)

    def _record_overrun(self, deadline: int, lateness: int) -> None:
        self._overrun_log[self.overruns % len(self._overrun_log)] = (deadline, lateness)
        self.overruns += 1

    def periods_ns(self) -> np.ndarray:
        """The recorded periods (ns), a copy: the latest ``capacity`` of them."""
        return self._periods[: min(self._n, len(self._periods))].copy()

    def overrun_events(self) -> list[tuple[int, int]]:
        """The latest overruns as (deadline ns, lateness ns), oldest first."""
        n, cap = self.overruns, len(self._overrun_log)
        idx = range(max(0, n - cap), n)
        return [
            (int(self._overrun_log[i % cap, 0]), int(self._overrun_log[i % cap, 1])) for i in idx
        ]

    def _record(self, wake: int, busy: int) -> None:
        self.last_busy_ns = busy
        if self._last_wake is not None:
            i = self._n % len(self._periods)
            self._periods[i] = wake - self._last_wake
            self._busy[i] = busy
            self._n += 1
        self._last_wake = wake

    def reset_stats(self) -> None:
        """Drop every recorded cycle (the schedule is kept)."""
        self._n = 0
        self.overruns = 0

    def stats(self) -> CycleStats:
        """Percentiles over the recorded cycles (the latest ``capacity`` of them)."""
        n = min(self._n, len(self._periods))
        if n == 0:
            return CycleStats(0, self.dt, *([0.0] * 10), self.overruns)
        periods = self._periods[:n] / _NS
        busy = self._busy[:n] / _NS
        jitter = np.abs(periods - self.dt)
        p = np.percentile
        return CycleStats(
            count=n,
            dt=self.dt,
            mean=float(periods.mean()),
            p50=float(p(periods, 50)),
            p99=float(p(periods, 99)),
            max=float(periods.max()),
            jitter_p50=float(p(jitter, 50)),
            jitter_p99=float(p(jitter, 99)),
            jitter_max=float(jitter.max()),
            busy_p50=float(p(busy, 50)),
            busy_p99=float(p(busy, 99)),
            busy_max=float(busy.max()),
            overruns=self.overruns,
        )


class FastClock(_CycleRecorder):
    """No pacing: ``wait_next`` returns at once, but cycles are still timed (dt = 0)."""

    def __init__(self, capacity: int = 65536) -> None:
        super().__init__(0.0, capacity)

    def start(self) -> None:
        """Begin a run of cycles; the gap before it is not counted as a period."""
        self._last_wake = time.perf_counter_ns()

    def wait_next(self) -> None:
        """Return immediately, recording the cycle."""
        now = time.perf_counter_ns()
        busy = now - self._last_wake if self._last_wake is not None else 0
        self._record(now, busy)


class RealtimeClock(_CycleRecorder):
    """Paces cycles to a fixed wall-clock period ``dt`` (sleep, then spin)."""

    def __init__(
        self,
        dt: float,
        *,
        spin: float = 0.002,
        tolerance: float | None = None,
        capacity: int = 65536,
    ) -> None:
        """``spin``: final stretch busy-waited (s); ``tolerance``: lateness that is an overrun
        (s; default ``OVERRUN_TOLERANCE`` of dt), and that a cycle may start late and still
        wait for its deadline."""
        if dt <= 0:
            raise ValueError("dt must be > 0")
        super().__init__(dt, capacity)
        self._dt_ns = round(dt * _NS)
        self._spin_ns = round(spin * _NS)
        tol = OVERRUN_TOLERANCE * dt if tolerance is None else tolerance
        self.rule = OverrunRule(self._dt_ns, round(tol * _NS))
        self._tol_ns = self.rule.tolerance_ns
        self._deadline: int | None = None

    def start(self) -> None:
        """Anchor the grid now: the first ``wait_next`` returns one dt from here."""
        now = time.perf_counter_ns()
        self._deadline = now + self._dt_ns
        self._last_wake = now

    def wait_next(self) -> None:
        """Block until the next cycle boundary (starts the clock if needed)."""
        if self._deadline is None:
            self.start()
        assert self._deadline is not None
        now = time.perf_counter_ns()
        busy = now - self._last_wake if self._last_wake is not None else 0
        deadline = self._deadline
        if now > deadline + self._tol_ns:
            deadline = now  # re-anchor: start this cycle late rather than bursting
        else:
            remaining = deadline - now - self._spin_ns
            if remaining > 0:
                time.sleep(remaining / _NS)
            while time.perf_counter_ns() < deadline:
                pass
        wake = time.perf_counter_ns()
        if self._last_wake is not None:  # counted after the wake: a late sleep is an overrun
            late = self.rule.lateness(self._last_wake, wake)
            if late is not None:
                self._record_overrun(wake - late, late)
        self._record(wake, busy)
        self.last_late_ns = wake - self._deadline
        self._deadline = deadline + self._dt_ns


def make_clock(kind: str, dt: float) -> FastClock | RealtimeClock:
    """``"fast"`` or ``"realtime"`` clock for a loop of period ``dt``."""
    if kind == "fast":
        return FastClock()
    if kind == "realtime":
        return RealtimeClock(dt)
    raise ValueError(f"clock must be 'fast' or 'realtime', got {kind!r}")


def set_realtime_priority(priority: int) -> str:
    """Put the calling thread under SCHED_FIFO at `priority`; what happened, for the log.

    Only for a paced loop (it sleeps every cycle): on a loaded machine the default
    scheduler wakes a sleeping thread milliseconds late, FIFO within tens of microseconds.
    Threads started earlier keep the normal policy; later ones would inherit FIFO. The
    actor's helper threads (outbox, weights, stats) take a lower FIFO priority each, so a
    helper holding the GIL is not preempted by other processes while the loop waits for it.
    """
    if priority <= 0:
        return "real-time priority off"
    if not hasattr(os, "sched_setscheduler"):
        return "no real-time scheduling on this platform"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as e:
        return f"no real-time priority ({e}; needs CAP_SYS_NICE): jitter depends on the load"
    return f"RT loop at SCHED_FIFO priority {priority}"


def freeze_heap() -> None:
    """Collect once, then move every object alive now out of the collector's sight.

    A time-critical process has imported torch or MuJoCo: about 190,000 objects, which a
    full collection traverses in 100-200 ms on this machine. Python starts one whenever the
    long-lived objects have grown by a quarter, so sooner or later mid-cycle. Frozen, they
    are never traversed again; the collector still frees the cycle's own garbage, which
    takes microseconds. Call it once, after set-up and right before the loop.
    """
    gc.collect()
    gc.freeze()


class GcPauses:
    """Every pause of the garbage collector in this process (``gc.callbacks``).

    A collection stops every thread of the process, the loop's too, so a late cycle that
    overlaps one is explained by it. Pauses over 1 ms are kept as ``(start_ns,
    duration_ns)`` events for stall attribution (the newest ``capacity``).
    """

    KEEP_NS = 1_000_000

    def __init__(self, capacity: int = 256) -> None:
        self.collections = 0
        self.max_ns = 0
        self.kept = 0  # pauses over 1 ms, all of them (the log keeps the newest)
        self._log = np.zeros((capacity, 2), dtype=np.int64)
        self._start = 0

    def _on_gc(self, phase: str, info: dict) -> None:
        now = time.perf_counter_ns()
        if phase == "start":
            self._start = now
            return
        took = now - self._start
        self.collections += 1
        self.max_ns = max(self.max_ns, took)
        if took > self.KEEP_NS:
            self._log[self.kept % len(self._log)] = (self._start, took)
            self.kept += 1

    def install(self) -> GcPauses:
        gc.callbacks.append(self._on_gc)
        return self

    def remove(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)

    def events(self) -> list[tuple[int, int]]:
        """The kept pauses as (start ns, duration ns), oldest first."""
        n, cap = self.kept, len(self._log)
        return [tuple(int(x) for x in self._log[i % cap]) for i in range(max(0, n - cap), n)]

    def stats(self) -> dict[str, float | int]:
        return {
            "gc_collections": self.collections,
            "gc_pause_max_ms": self.max_ns / 1e6,
            "gc_pauses_over_1ms": self.kept,
        }


def clear_realtime_priority() -> None:
    """Back to the normal scheduler (after a benchmark that ran under SCHED_FIFO)."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (PermissionError, OSError):
            pass


class RunQueueWait:
    """How long the calling thread waited for a CPU while runnable, from the kernel.

    ``/proc/thread-self/schedstat``'s second field is the thread's time on a run queue, not
    running: for a SCHED_FIFO thread only a thread of higher priority, or kernel work that a
    ``PREEMPT_NONE`` kernel will not preempt, can hold it there. So a real-time thread that
    answers late can tell a wait for the CPU (the host's) from its own work. Open it in the
    thread it measures; ``lap`` is one ``pread``. ``available`` is False where the kernel
    has no schedstat (``lap`` then says 0).
    """

    def __init__(self) -> None:
        self._fd: int | None = None
        self._last = 0
        try:
            self._fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            self._last = self._read()
        except (OSError, ValueError, IndexError):
            self.close()

    @property
    def available(self) -> bool:
        return self._fd is not None

    def _read(self) -> int:
        assert self._fd is not None
        return int(os.pread(self._fd, 96, 0).split()[1])

    def lap(self) -> float:
        """Seconds this thread waited on a run queue since the last lap (or the start)."""
        if self._fd is None:
            return 0.0
        try:
            now = self._read()
        except (OSError, ValueError, IndexError):
            return 0.0
        waited, self._last = now - self._last, now
        return waited / _NS

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
