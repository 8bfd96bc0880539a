"""Stall attribution for the real-time benchmarks: was a late cycle ours, or the machine's?

Beside the process under test, a probe process at the same SCHED_FIFO priority sleeps
1 ms at a time and records every wake-up later than ``threshold`` (3 ms), on another core
than the loop's. The probe runs
none of our code, so when the loop under test is late at the same moment (within 5 ms)
as the probe, the machine stopped both (the hypervisor descheduling the VM, the kernel):
that stall is the ``host``'s. A stall the probe did not see is ``own``: ours to remove.

A host can also stop one core alone: on this 2-core VM, with nothing of ours running, each
core's probe sees a 3-11 ms stall the other's does not about every 5 s
(``docs/results/realtime.md``, section 4). A second probe on the loop's own core, one priority
above the loop (``core_probe``), tells those apart: the loop cannot delay a task that
outranks it, so a loop stall that probe shared is the ``core``'s (the host took that core,
or kernel code ran there without yielding; ``ServicePlan.loop_cpu`` keeps our other
processes off the core, so it is none of theirs). Only what neither probe saw is ``own``.

Both probes must run under a real-time policy: one left to the normal scheduler stalls often
on a loaded core by itself, and its stalls would pass for the host's. Each probe reports the
policy it got (``policy``), and attribution is refused when one did not get SCHED_FIFO.
Every split comes with how many matches chance alone would give (``*_by_chance_expected``).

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
# The loop-core probe wakes every 1 ms, so a stall of s ms shows as s-1 to s ms late. An
# overrun is 4 ms late; 2 ms catches every core stall that can make one, at the price of
# more chance meetings (reported as overruns_core_by_chance_expected).
CORE_PROBE_THRESHOLD_S = 0.002


def attribute(
    events: list[Event], stalls: list[Event], window_ns: int = WINDOW_NS
) -> tuple[list[Event], list[tuple[Event, Event]]]:
    """Split ``events`` into (own, host): a host event comes with the probe stall it met.

    Two intervals coincide when they overlap once each is widened by ``window_ns``. Where
    several probe stalls meet one event, the evidence is the longest: a loaded machine
    also gives the probe small stalls near a big one, and the first of them in time would
    show a 3 ms stall as the cause of a 55 ms one.
    """
    own: list[Event] = []
    host: list[tuple[Event, Event]] = []
    for ev in events:
        s, d = ev
        hits = [p for p in stalls if p[0] - window_ns <= s + d and s - window_ns <= p[0] + p[1]]
        if not hits:
            own.append(ev)
        else:
            host.append((ev, max(hits, key=lambda p: p[1])))
    return own, host


TICK_NS = 1_000_000_000 // (os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100)


class StealCounter:
    """The steal time of one core, from ``/proc/stat`` (one 6 µs read); None where absent."""

    def __init__(self, cpu: int, path: str = "/proc/stat") -> None:
        self.prefix = f"cpu{cpu} ".encode()
        try:
            self._fd: int | None = os.open(path, os.O_RDONLY)
        except OSError:
            self._fd = None

    def read(self) -> int | None:
        """Steal so far, in clock ticks (the 8th number of the core's line)."""
        if self._fd is None:
            return None
        text = os.pread(self._fd, 4096, 0)
        at = text.find(self.prefix)
        if at < 0:
            return None
        fields = text[at : text.find(b"\n", at)].split()
        return int(fields[8]) if len(fields) > 8 else None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _record(buf: mp.Array, count: mp.Value, start: int, length: int) -> None:  # type: ignore[valid-type]
    i = count.value
    if i < len(buf) // 2:
        buf[2 * i], buf[2 * i + 1] = start, length
    count.value = i + 1


REALTIME_POLICIES = {"SCHED_FIFO", "SCHED_RR"}


def policy_name(code: int) -> str:
    """``os.sched_getscheduler``'s number as its name (SCHED_FIFO, SCHED_OTHER, ...)."""
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE"):
        if getattr(os, name, None) == code:
            return name
    return f"policy {code}"


def _probe_main(
    policy: mp.Value,  # type: ignore[valid-type]
    buf: mp.Array,  # type: ignore[valid-type]
    count: mp.Value,  # type: ignore[valid-type]
    steal_buf: mp.Array,  # type: ignore[valid-type]
    steal_count: mp.Value,  # type: ignore[valid-type]
    stop: mp.Event,  # type: ignore[valid-type]
    ready: mp.Event,  # type: ignore[valid-type]
    priority: int,
    period_ns: int,
    threshold_ns: int,
    watch_cpu: int,
) -> None:
    """The probe: sleep one period, note how late the wake-up was and whether the watched
    core's steal counter moved, again until stopped."""
    from ppor.clock import set_realtime_priority

    set_realtime_priority(priority)
    with contextlib.suppress(AttributeError, OSError):
        policy.value = os.sched_getscheduler(0)  # what it got, not what it asked for
    steal = StealCounter(watch_cpu) if watch_cpu >= 0 else None
    stolen = steal.read() if steal is not None else None
    ready.set()
    parent = os.getppid()
    due = time.perf_counter_ns() + period_ns
    while not stop.is_set() and os.getppid() == parent:  # a killed bench leaves no probe
        time.sleep(max(0, due - time.perf_counter_ns()) / 1e9)
        now = time.perf_counter_ns()
        late = now - due
        if late > threshold_ns:
            _record(buf, count, due, late)
            due = now  # re-anchor after a stall, as the loops under test do
        due += period_ns
        if stolen is not None:
            now_stolen = steal.read()  # type: ignore[union-attr]
            if now_stolen is not None and now_stolen > stolen:
                length = (now_stolen - stolen) * TICK_NS
                _record(steal_buf, steal_count, now - length, length)
                stolen = now_stolen
    if steal is not None:
        steal.close()


@dataclass
class StallProbe:
    """A probe process for the duration of a ``with`` block; ``stalls`` afterwards."""

    priority: int = 10
    cpu: int | None = None  # pin the probe here: not the loop's own core at the loop's
    # priority, which would make the loop's busy stretches look like the machine's (above
    # it, the loop cannot delay the probe: a ``core_probe``)
    watch_cpu: int | None = None  # the loop's core, whose steal counter the probe follows
    period_s: float = 0.001
    threshold_s: float = 0.003
    capacity: int = 65536  # a 2 ms probe on a stolen core can see 14 stalls a second
    stalls: list[Event] = field(default_factory=list)
    steals: list[Event] = field(default_factory=list)  # the watched core's counter moving
    dropped: int = 0  # stalls and steals beyond ``capacity`` (counted, not kept)
    started_ns: int = 0  # when the probe was up, and when it stopped (perf_counter_ns)
    stopped_ns: int = 0
    policy: str = ""  # the scheduling policy the probe process got ("" until it ran)

    @property
    def realtime(self) -> bool:
        """Whether the probe ran under a real-time policy, so that its stalls are the host's."""
        return self.policy in REALTIME_POLICIES

    def __enter__(self) -> StallProbe:
        ctx = mp.get_context("spawn")
        self._policy = ctx.Value("q", -1, lock=False)
        self._buf = ctx.Array("q", 2 * self.capacity, lock=False)
        self._count = ctx.Value("q", 0, lock=False)
        self._steal_buf = ctx.Array("q", 2 * self.capacity, lock=False)
        self._steal_count = ctx.Value("q", 0, lock=False)
        self._stop = ctx.Event()
        ready = ctx.Event()
        watch = -1 if self.watch_cpu is None else self.watch_cpu
        args = (self._policy, self._buf, self._count, self._steal_buf, self._steal_count,
                self._stop, ready, self.priority, round(self.period_s * 1e9),
                round(self.threshold_s * 1e9), watch)  # fmt: skip
        self._proc = ctx.Process(target=_probe_main, args=args, name="ppor-stall-probe")
        self._proc.daemon = True
        self._proc.start()
        if self.cpu is not None and hasattr(os, "sched_setaffinity"):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(self._proc.pid, {self.cpu})
        if not ready.wait(30.0):
            self._proc.kill()
            raise PporError("the stall probe process did not start")
        self.policy = policy_name(int(self._policy.value)) if self._policy.value >= 0 else "unknown"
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
        self.stalls, lost = _events(self._buf, int(self._count.value))
        self.steals, lost_steals = _events(self._steal_buf, int(self._steal_count.value))
        self.dropped = lost + lost_steals
        self.stopped_ns = time.perf_counter_ns()

    def explain(self, events: list[Event]) -> tuple[list[Event], list[tuple[Event, str, Event]]]:
        """(own, host): each host event with its evidence, ``probe`` (a probe stall) or
        ``steal`` (the loop core's steal counter moved), probe first."""
        rest, by_probe = attribute(events, self.stalls)
        own, by_steal = attribute(rest, self.steals)
        host = [(e, "probe", p) for e, p in by_probe] + [(e, "steal", p) for e, p in by_steal]
        return own, sorted(host)


def _events(buf: mp.Array, n: int) -> tuple[list[Event], int]:  # type: ignore[valid-type]
    kept = min(n, len(buf) // 2)
    return [(int(buf[2 * i]), int(buf[2 * i + 1])) for i in range(kept)], n - kept


def attribution_report(
    name: str,
    events: list[Event],
    probe: StallProbe,
    origin_ns: int | None = None,
    gc_pauses: list[Event] | None = None,
    core_probe: StallProbe | None = None,
) -> dict:
    """The JSON fields of one kind of event: totals, own/host split, and every host
    stall with the probe's evidence (times in ms from ``origin_ns``). With the process's
    ``gc_pauses``, also how many own events a collection explains (still ours).

    With ``core_probe``, a probe on the loop's own core at a priority above the loop's, an
    event the other core's probe missed but that one shared is ``core``: every task on the
    loop's core woke late together, which the loop's code cannot do to a task that outranks
    it (the host took that one core, or the kernel ran code there that does not yield).

    Each split comes with the matches chance alone would give (``_by_chance_expected``).
    A probe that did not run real-time refuses the split: every count is None, and
    ``{name}_attribution_refused`` says why."""
    refused = refusal(probe, core_probe)
    t0 = probe.started_ns if origin_ns is None else origin_ns
    policies = {f"{name}_probe_policy": probe.policy}
    if core_probe is not None:
        policies[f"{name}_core_probe_policy"] = core_probe.policy
    if refused is not None:
        split = ["own", "host", "host_by_steal", "host_by_chance_expected"]
        split += ["core", "core_by_chance_expected"] if core_probe is not None else []
        split += ["own_in_gc"] if gc_pauses is not None else []
        return {
            **policies,
            f"{name}_attribution_refused": refused,
            **{f"{name}_{k}": None for k in split},
            f"{name}_own_events_ms": [_ms_event(e, t0) for e in events],
        }
    own, host, core = split_events(events, probe, core_probe)
    core_fields: dict = {}
    if core_probe is not None:
        chance = chance_coincidences(own + [e for e, _ in core], core_probe)
        core_fields = {
            f"{name}_core": len(core),
            f"{name}_core_by_chance_expected": round(chance, 3),
            f"{name}_core_evidence_ms": [
                {"loop": _ms_event(e, t0), "core_probe": _ms_event(p, t0)} for e, p in core
            ],
        }
    gc_fields = {}
    if gc_pauses is not None:
        gc_fields = {f"{name}_own_in_gc": len(attribute(own, gc_pauses, window_ns=0)[1])}
    return {
        **policies,
        **core_fields,
        **gc_fields,
        f"{name}_own": len(own),
        f"{name}_host": len(host),
        f"{name}_host_by_steal": sum(kind == "steal" for _, kind, _ in host),
        f"{name}_host_by_chance_expected": round(host_by_chance(events, probe), 3),
        f"{name}_own_events_ms": [_ms_event(e, t0) for e in own],
        f"{name}_host_evidence_ms": [
            {"loop": _ms_event(e, t0), kind: _ms_event(p, t0)} for e, kind, p in host
        ],
    }


def unaccounted(name: str, fields: dict, total: int) -> str | None:
    """Why ``attribution_report``'s split does not add up to the loop's own count of
    ``name`` (own + host + core, or the events logged where attribution was refused), or
    None when it does. A bench fails on it: a missing event log or a ring that overflowed
    would otherwise undercount ``own`` silently."""
    if fields.get(f"{name}_attribution_refused"):
        split, what = len(fields[f"{name}_own_events_ms"]), "logged"
    else:
        split = fields[f"{name}_own"] + fields[f"{name}_host"] + (fields.get(f"{name}_core") or 0)
        what = "attributed (own + host + core)"
    if split == total:
        return None
    ring = f"; the loop logs only its latest {EVENT_RING}" if total > EVENT_RING else ""
    return f"{split} {name} {what}, but the loop counted {total}{ring}"


EVENT_RING = 256  # overrun events each loop keeps (clock._CycleRecorder, actor.loop.ActorLoop)


def refusal(probe: StallProbe, core_probe: StallProbe | None = None) -> str | None:
    """Why the probes' stalls cannot attribute anything, or None: a probe not real-time, or
    one whose log filled (every event after that would pass for own)."""
    for what, p in (("the other core's probe", probe), ("the loop core's probe", core_probe)):
        if p is not None and not p.realtime:
            return (
                f"{what} ran under {p.policy or 'an unknown policy'}, not SCHED_FIFO: its "
                "stalls would be its own scheduling, not the host's (needs CAP_SYS_NICE)"
            )
        if p is not None and p.dropped:
            return (
                f"{what} kept only {p.capacity} stalls and {p.capacity} steals ({p.dropped} "
                "dropped): later events would pass for own"
            )
    return None


def split_events(
    events: list[Event], probe: StallProbe, core_probe: StallProbe | None = None
) -> tuple[list[Event], list[tuple[Event, str, Event]], list[tuple[Event, Event]]]:
    """(own, host, core): ``probe.explain``'s split, then the own events that the loop
    core's probe shared taken out as ``core`` (each with its stall); no core probe, none."""
    own, host = probe.explain(events)
    if core_probe is None:
        return own, host, []
    own, core = attribute(own, core_probe.stalls)
    return own, host, core


def chance_coincidences(
    events: list[Event], probe: StallProbe, window_ns: int = WINDOW_NS
) -> float:
    """How many of ``events`` would meet one of the probe's stalls by chance."""
    return chance_meetings(events, probe.stalls, probe.stopped_ns - probe.started_ns, window_ns)


def host_by_chance(events: list[Event], probe: StallProbe, window_ns: int = WINDOW_NS) -> float:
    """How many of ``events`` would be matched as the host's by chance: each meets the other
    core's probe stalls, or the loop core's steal events, at their rates over the run."""
    span = probe.stopped_ns - probe.started_ns
    return chance_meetings(events, probe.stalls, span, window_ns) + chance_meetings(
        events, probe.steals, span, window_ns
    )


def chance_meetings(
    events: list[Event], stalls: list[Event], span_ns: int, window_ns: int = WINDOW_NS
) -> float:
    """How many of ``events`` would meet one of ``stalls`` by chance: each event's widened
    span times the stalls' rate (spread evenly over ``span_ns``)."""
    if span_ns <= 0 or not stalls:
        return 0.0
    rate = len(stalls) / span_ns
    mean = sum(d for _, d in stalls) / len(stalls)
    return sum((d + mean + 2 * window_ns) * rate for _, d in events)


def probe_summary(probe: StallProbe, over_ms: float = 20.0) -> dict:
    """What the probe saw: its stalls, and those over ``over_ms`` (the machine's own)."""
    big = [d for _, d in probe.stalls if d > over_ms * 1e6]
    return {
        "probe_stalls": len(probe.stalls) + probe.dropped,
        f"probe_stalls_over_{over_ms:g}ms": len(big),
        "probe_stall_max_ms": round(max((d for _, d in probe.stalls), default=0) / 1e6, 3),
        "probe_policy": probe.policy,
        "loop_core_steal_ms": round(sum(d for _, d in probe.steals) / 1e6, 3)
        if probe.watch_cpu is not None
        else None,
        "kernel_preemption": kernel_preemption(),
    }


def kernel_preemption() -> str:
    """The kernel's preemption model: under ``none`` an RT task woken while another task is
    in kernel code waits for that code to yield, which a probe on another core cannot see."""
    with contextlib.suppress(OSError):
        with open("/sys/kernel/debug/sched/preempt") as f:  # "none (voluntary) full"
            text = f.read()
        if "(" in text:
            return text[text.index("(") + 1 : text.index(")")]
    with contextlib.suppress(OSError):
        with open("/proc/cmdline") as f:
            for word in f.read().split():
                if word.startswith("preempt="):
                    return word.split("=", 1)[1]
    with contextlib.suppress(OSError):
        import gzip

        with gzip.open("/proc/config.gz", "rt") as f:
            config = set(f.read().split())
        for model, key in (("rt", "CONFIG_PREEMPT_RT=y"), ("full", "CONFIG_PREEMPT=y"),
                           ("voluntary", "CONFIG_PREEMPT_VOLUNTARY=y"),
                           ("none", "CONFIG_PREEMPT_NONE=y")):  # fmt: skip
            if key in config:
                return model
    return "unknown"


def probe_floor(seconds: float, priority: int = 10) -> dict:
    """The machine's own floor: the probe alone for ``seconds``, nothing of ours running."""
    with StallProbe(priority=priority) as probe:
        time.sleep(seconds)
    return {"floor_seconds": seconds, **probe_summary(probe)}


def _ms_event(e: Event, t0: int) -> list[float]:
    return [round((e[0] - t0) / 1e6, 3), round(e[1] / 1e6, 3)]
