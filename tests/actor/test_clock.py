"""Fast and realtime clocks: pacing and cycle statistics (no timing thresholds here)."""

from __future__ import annotations

import gc
import time
import types
import weakref

import numpy as np
import pytest

import ppor.clock
from ppor.clock import (
    CycleStats,
    FastClock,
    GcPauses,
    OverrunRule,
    RealtimeClock,
    freeze_heap,
    make_clock,
)


def test_fast_clock_returns_at_once_and_counts_cycles() -> None:
    clock = FastClock()
    clock.start()
    t0 = time.perf_counter()
    for _ in range(1000):
        clock.wait_next()
    assert time.perf_counter() - t0 < 1.0
    stats = clock.stats()
    assert stats.count == 1000 and stats.overruns == 0 and stats.dt == 0.0


def test_realtime_clock_run_of_a_few_hundred_cycles_reports_jitter() -> None:
    dt = 0.004
    clock = RealtimeClock(dt)
    clock.start()
    t0 = time.perf_counter()
    for _ in range(300):
        clock.wait_next()
    elapsed = time.perf_counter() - t0
    stats = clock.stats()
    assert isinstance(stats, CycleStats)
    assert stats.count == 300 and stats.dt == dt
    # Sane, not a timing goal: a grid of 300 periods takes about 300 dt, and the summary
    # statistics are ordered and non-negative.
    assert elapsed >= 299 * dt
    assert stats.mean == pytest.approx(dt, rel=0.5)
    assert 0.0 < stats.p50 <= stats.p99 <= stats.max
    assert 0.0 <= stats.jitter_p50 <= stats.jitter_p99 <= stats.jitter_max
    # however many this machine made: the overruns are exactly the periods over dt + 10 %,
    # each logged with its lateness past the deadline (the period minus dt)
    periods = clock.periods_ns()
    limit = round(dt * 1e9) + clock.rule.tolerance_ns
    assert stats.overruns == int(np.sum(periods > limit)) == len(clock.overrun_events())
    late = sorted(int(p) - round(dt * 1e9) for p in periods if p > limit)
    assert sorted(d for _, d in clock.overrun_events()) == late
    assert set(stats.as_dict()) >= {"jitter_p99", "overruns", "count"}


class VirtualTime:
    """A stand-in for the ``time`` module inside ``ppor.clock``: perf_counter_ns moves 1 µs
    a read, and a sleep wakes exactly when asked, or ``oversleep_ns`` later for the sleeps
    chosen, as a loaded kernel wakes a sleeper late."""

    def __init__(self, late_sleeps: dict[int, int]) -> None:
        self.now, self.sleeps, self.late_sleeps = 10**12, 0, late_sleeps

    def perf_counter_ns(self) -> int:
        self.now += 1_000
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += round(seconds * 1e9) + self.late_sleeps.get(self.sleeps, 0)
        self.sleeps += 1


def virtual_time(monkeypatch: pytest.MonkeyPatch, late_sleeps: dict[int, int]) -> VirtualTime:
    fake = VirtualTime(late_sleeps)
    monkeypatch.setattr(ppor.clock, "time", types.SimpleNamespace(
        perf_counter_ns=fake.perf_counter_ns, sleep=fake.sleep))  # fmt: skip
    return fake


def test_a_sleep_that_wakes_late_is_an_overrun(monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop enters every wait on time; one sleep wakes 8 ms late. That cycle's period is
    48 ms and it is one overrun, 8 ms past its deadline (the rule counts after the wake: a
    clock that looked only at when the wait began saw none)."""
    fake = virtual_time(monkeypatch, {5: 10_000_000})  # it ends 2 ms early, to spin: 8 ms past
    clock = RealtimeClock(0.04)
    clock.start()
    for _ in range(10):
        clock.wait_next()
    stats = clock.stats()
    assert stats.count == 10 and stats.overruns == 1
    ((_, late),) = clock.overrun_events()
    assert 8_000_000 <= late < 8_100_000 and stats.max == pytest.approx(0.048, abs=1e-4)
    assert fake.sleeps == 10


def test_the_rule_is_lateness_past_dt_after_the_last_wake() -> None:
    rule = OverrunRule.of(0.04)
    assert rule.tolerance_ns == 4_000_000
    assert rule.lateness(0, 44_000_000) is None  # 4 ms late: within the tolerance
    assert rule.lateness(0, 44_000_001) == 4_000_001
    assert rule.lateness(0, 48_000_000) == 8_000_000
    assert OverrunRule.of(0.0).lateness(0, 10**9) is None  # unpaced: never an overrun


def test_overruns_are_counted_and_the_grid_re_anchors(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = virtual_time(monkeypatch, {})
    clock = RealtimeClock(0.002, tolerance=0.0005)
    clock.start()
    clock.wait_next()
    fake.now += 10_000_000  # a cycle whose work took 5 dt
    clock.wait_next()
    t0 = fake.now
    clock.wait_next()  # the next cycle gets a whole dt again, not a catch-up burst
    assert fake.now - t0 >= 2_000_000
    stats = clock.stats()
    assert stats.overruns == 1 and stats.count == 3
    assert stats.busy_max >= 0.01
    ((_, late),) = clock.overrun_events()
    assert late == pytest.approx(8_000_000, abs=50_000)  # 10 ms of work, less the 2 ms dt


def test_ring_buffer_keeps_the_latest_cycles() -> None:
    clock = FastClock(capacity=16)
    clock.start()
    for _ in range(100):
        clock.wait_next()
    assert clock.stats().count == 16
    clock.reset_stats()
    assert clock.stats().count == 0


def test_make_clock() -> None:
    assert isinstance(make_clock("fast", 0.04), FastClock)
    assert isinstance(make_clock("realtime", 0.04), RealtimeClock)
    with pytest.raises(ValueError):
        make_clock("slow", 0.04)


def test_gc_pauses_records_every_collection_and_keeps_the_long_ones() -> None:
    class Node:
        def __init__(self) -> None:
            self.me = self  # a cycle: only the collector frees it

    pauses = GcPauses().install()
    gc.disable()  # the explicit collection below is then the only one
    try:
        garbage = [Node() for _ in range(200_000)]
        del garbage
        t0 = time.perf_counter_ns()
        gc.collect()
        took = time.perf_counter_ns() - t0
    finally:
        gc.enable()
        pauses.remove()
    assert pauses.collections == 1
    assert 0 < pauses.max_ns <= took
    if took > 2 * GcPauses.KEEP_NS:  # 200,000 cycles to free: milliseconds on any machine
        start, length = pauses.events()[-1]
        assert t0 <= start and length > GcPauses.KEEP_NS
    assert pauses.stats()["gc_pauses_over_1ms"] == pauses.kept == len(pauses.events())
    seen = pauses.collections
    gc.collect()
    assert pauses.collections == seen  # removed: no longer called


def test_freeze_heap_takes_every_live_object_out_of_collections() -> None:
    """Garbage made before it is collected by it; what was alive then, the collector no
    longer traverses: a cycle frozen alive survives a full collection once unreachable,
    and is freed only after ``gc.unfreeze``."""

    class Node:
        def __init__(self) -> None:
            self.me = self  # a reference cycle: only the collector frees it

    dead, alive = Node(), Node()
    dead_ref, alive_ref = weakref.ref(dead), weakref.ref(alive)
    del dead
    try:
        freeze_heap()
        assert dead_ref() is None  # the one collection before the freeze freed it
        del alive
        gc.collect()
        assert alive_ref() is not None  # frozen: out of the collector's sight
    finally:
        gc.unfreeze()
    gc.collect()
    assert alive_ref() is None


_RUN_QUEUE_PROBE = """
import json, os, subprocess, sys, time
from ppor.clock import RunQueueWait

cpu = int(sys.argv[1])
os.sched_setaffinity(0, {cpu})
waits = RunQueueWait()
assert waits.available
hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
try:
    os.sched_setaffinity(hog.pid, {cpu})
    time.sleep(0.2)  # the hog is running
    waits.lap()
    cpu0, wall0 = time.thread_time(), time.monotonic()
    while time.monotonic() < wall0 + 0.3:
        pass
    wait = waits.lap()
    result = {"wait": wait, "cpu": time.thread_time() - cpu0, "wall": time.monotonic() - wall0}
finally:
    hog.kill()
    hog.wait()
    waits.close()
print(json.dumps(result))
"""


def test_run_queue_wait_sees_a_thread_kept_off_its_cpu() -> None:
    """A busy process pinned to the same CPU as a spinning thread: for 0.3 s of wall time
    the thread runs about half of it and waits on the run queue for the rest. A thread that
    never sleeps is either running or waiting, so its CPU time and its wait add up to the
    wall time, however loaded the machine is. The spinner is the only thread of a fresh
    interpreter: in pytest's process another Python thread can take the GIL, and a thread
    asleep on the GIL is neither running nor waiting (clean-clone CI: 37 ms of 310 ms)."""
    import json
    import os
    import subprocess
    import sys

    if not os.path.exists("/proc/thread-self/schedstat"):
        pytest.skip("this kernel has no schedstat")
    cpu = min(os.sched_getaffinity(0))
    probe = subprocess.run(
        [sys.executable, "-c", _RUN_QUEUE_PROBE, str(cpu)],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    )
    result = json.loads(probe.stdout)
    assert result["wait"] > 0.08, result  # about 0.15 s under a fair share
    assert abs(result["wait"] + result["cpu"] - result["wall"]) < 0.1 * result["wall"], result
