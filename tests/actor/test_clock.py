"""Fast and realtime clocks: pacing and cycle statistics (no timing thresholds here)."""

from __future__ import annotations

import gc
import time

import pytest

from ppor.clock import CycleStats, FastClock, GcPauses, RealtimeClock, freeze_heap, make_clock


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
    assert 0 <= stats.overruns < 300
    assert set(stats.as_dict()) >= {"jitter_p99", "overruns", "count"}


def test_overruns_are_counted_and_the_grid_re_anchors() -> None:
    clock = RealtimeClock(0.002, tolerance=0.0005)
    clock.start()
    clock.wait_next()
    time.sleep(0.01)  # a cycle that took 5 dt
    clock.wait_next()
    t0 = time.perf_counter()
    clock.wait_next()  # the next cycle gets a whole dt again, not a catch-up burst
    assert time.perf_counter() - t0 >= 0.0015
    stats = clock.stats()
    assert stats.overruns == 1 and stats.count == 3
    assert stats.busy_max >= 0.009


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
    keep = [object() for _ in range(1000)]
    try:
        freeze_heap()
        assert gc.get_freeze_count() >= len(keep)
    finally:
        gc.unfreeze()
