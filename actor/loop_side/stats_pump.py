"""The loop's numbers into shared memory, about once a second, on a thread beside the loop.

`StatsPump` runs at the helpers' priority (below the loop's), on the cores the bus keeps
to (``--bus-cores``, `bus_handle.keep_off_loop_core`) when given. Each summary (the
percentile work of the loop's telemetry, the slot's and the ring's numbers) goes into the
block's stats record (``actor.shared_memory``), which the bus publishes as Stats; its CPU
time, which is the time it holds the GIL, is reported as ``stats_thread_ms_*``. The loop
itself never writes the record.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ppor.actor.loop_side.bus_handle import keep_off_loop_core
from ppor.actor.shared_memory import LOOP_STATS, ActorBlock, encode_stats
from ppor.clock import set_realtime_priority


class StatsPump:
    """A thread that summarises the loop's numbers into the block's stats record."""

    def __init__(
        self,
        block: ActorBlock,
        source: Callable[[], dict[str, Any]],
        period_s: float,
        priority: int = 0,
        cores: frozenset[int] | None = None,
    ) -> None:
        self.block = block
        self.cores = cores  # to keep to, off the loop's (None: the process's own)
        self.source = source
        self.period_s = period_s
        self.priority = priority
        self._vec = np.zeros(len(LOOP_STATS))
        self._lock = threading.Lock()  # one writer of the record at a time (pump, final)
        self._stop = threading.Event()
        self.runs = 0
        self.cpu_ns_total = 0
        self.cpu_ns_max = 0
        self._thread = threading.Thread(target=self._loop, name="ppor-actor-stats", daemon=True)

    def start(self) -> StatsPump:
        self._thread.start()
        return self

    def _loop(self) -> None:
        keep_off_loop_core(self.cores)
        if self.priority:
            set_realtime_priority(self.priority)
        while not self._stop.wait(self.period_s):
            self.publish()

    def publish(self) -> dict[str, Any]:
        """One summary now; what it wrote."""
        with self._lock:
            t0 = time.thread_time_ns()
            values = self.source()
            if self.runs:
                values["stats_thread_ms_max"] = self.cpu_ns_max / 1e6
                values["stats_thread_ms_mean"] = self.cpu_ns_total / self.runs / 1e6
            self.block.stats.write(encode_stats(values, self._vec))
            ns = time.thread_time_ns() - t0
            self.runs += 1
            self.cpu_ns_total += ns
            self.cpu_ns_max = max(self.cpu_ns_max, ns)
            return values

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
