"""Stall attribution for the real-time benchmarks: was a late cycle ours, or the machine's?

Beside the process under test, a probe process at the same SCHED_FIFO priority sleeps
1 ms at a time and records every wake-up later than ``threshold`` (3 ms), on another core
than the loop's. The probe runs
none of our code, so when the loop under test is late at the same moment (within 5 ms)
as the probe, the machine stopped both (the hypervisor descheduling the VM, the kernel):
that stall is the ``host``'s. A stall the probe did not see is ``own``: ours to remove.

Times are CLOCK_MONOTONIC nanoseconds (``time.perf_counter_ns`` on Linux), which every
process on the machine shares. An event is ``(start_ns, duration_ns)``: for a late cycle,
from when it should have started to when it did.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from types import TracebackType

from ppor.errors import PporError

Event = tuple[int, int]  # (start_ns, duration_ns), CLOCK_MONOTONIC
WINDOW_NS = 5_000_000  # a loop stall within 5 ms of a probe stall is the host's


def attribute(
    events: list[Event], stalls: list[Event], window_ns: int = WINDOW_NS
) -> tuple[list[Event], list[tuple[Event, Event]]]:
    """Split ``events`` into (own, host): a host event comes with the probe stall it met.

    Two intervals coincide when they overlap once each is widened by ``window_ns``.
    """
    own: list[Event] = []
    host: list[tuple[Event, Event]] = []
    for ev in events:
        s, d = ev
        hit = next(
            (p for p in stalls if p[0] - window_ns <= s + d and s - window_ns <= p[0] + p[1]),
            None,
        )
        if hit is None:
            own.append(ev)
        else:
            host.append((ev, hit))
    return own, host


def _probe_main(
    buf: mp.Array,  # type: ignore[valid-type]
    count: mp.Value,  # type: ignore[valid-type]
    stop: mp.Event,  # type: ignore[valid-type]
    ready: mp.Event,  # type: ignore[valid-type]
    priority: int,
    period_ns: int,
    threshold_ns: int,
) -> None:
    """The probe: sleep one period, note how late the wake-up was, again until stopped."""
    from ppor.clock import set_realtime_priority

    set_realtime_priority(priority)
    cap = len(buf) // 2
    ready.set()
    due = time.perf_counter_ns() + period_ns
    while not stop.is_set():
        time.sleep(max(0, due - time.perf_counter_ns()) / 1e9)
        now = time.perf_counter_ns()
        late = now - due
        if late > threshold_ns:
            i = count.value
            if i < cap:
                buf[2 * i], buf[2 * i + 1] = due, late
            count.value = i + 1
            due = now  # re-anchor after a stall, as the loops under test do
        due += period_ns


@dataclass
class StallProbe:
    """A probe process for the duration of a ``with`` block; ``stalls`` afterwards."""

    priority: int = 10
    cpu: int | None = None  # pin the probe here: never the loop's own core, which would
    # make the loop's own busy stretches look like the machine's
    period_s: float = 0.001
    threshold_s: float = 0.003
    capacity: int = 8192
    stalls: list[Event] = field(default_factory=list)
    dropped: int = 0  # stalls beyond ``capacity`` (counted, not kept)

    def __enter__(self) -> StallProbe:
        ctx = mp.get_context("spawn")
        self._buf = ctx.Array("q", 2 * self.capacity, lock=False)
        self._count = ctx.Value("q", 0, lock=False)
        self._stop = ctx.Event()
        ready = ctx.Event()
        args = (self._buf, self._count, self._stop, ready, self.priority,
                round(self.period_s * 1e9), round(self.threshold_s * 1e9))  # fmt: skip
        self._proc = ctx.Process(target=_probe_main, args=args, name="ppor-stall-probe")
        self._proc.daemon = True
        self._proc.start()
        if self.cpu is not None and hasattr(os, "sched_setaffinity"):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(self._proc.pid, {self.cpu})
        if not ready.wait(30.0):
            self._proc.kill()
            raise PporError("the stall probe process did not start")
        self.started_ns = time.perf_counter_ns()
        return self

    def __exit__(
        self,
        typ: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        n = int(self._count.value)
        kept = min(n, self.capacity)
        self.stalls = [(int(self._buf[2 * i]), int(self._buf[2 * i + 1])) for i in range(kept)]
        self.dropped = n - kept
        self.stopped_ns = time.perf_counter_ns()


def attribution_report(
    name: str, events: list[Event], probe: StallProbe, origin_ns: int | None = None
) -> dict:
    """The JSON fields of one kind of event: totals, own/host split, and every host
    stall with the probe's evidence (times in ms from ``origin_ns``)."""
    own, host = attribute(events, probe.stalls)
    t0 = probe.started_ns if origin_ns is None else origin_ns
    return {
        f"{name}_own": len(own),
        f"{name}_host": len(host),
        f"{name}_own_events_ms": [_ms_event(e, t0) for e in own],
        f"{name}_host_evidence_ms": [
            {"loop": _ms_event(e, t0), "probe": _ms_event(p, t0)} for e, p in host
        ],
    }


def probe_summary(probe: StallProbe, over_ms: float = 20.0) -> dict:
    """What the probe saw: its stalls, and those over ``over_ms`` (the machine's own)."""
    big = [d for _, d in probe.stalls if d > over_ms * 1e6]
    return {
        "probe_stalls": len(probe.stalls) + probe.dropped,
        f"probe_stalls_over_{over_ms:g}ms": len(big),
        "probe_stall_max_ms": round(max((d for _, d in probe.stalls), default=0) / 1e6, 3),
    }


def probe_floor(seconds: float, priority: int = 10) -> dict:
    """The machine's own floor: the probe alone for ``seconds``, nothing of ours running."""
    with StallProbe(priority=priority) as probe:
        time.sleep(seconds)
    return {"floor_seconds": seconds, **probe_summary(probe)}


def _ms_event(e: Event, t0: int) -> list[float]:
    return [round((e[0] - t0) / 1e6, 3), round(e[1] / 1e6, 3)]
