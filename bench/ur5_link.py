"""``ppor bench ur5-link``: the communicator against a local emulator, over real TCP.

Measures what the issue's targets name: the gaps between commands as the emulator receives
them (p99, max, and how many exceed 16 ms, i.e. a missed tick) over N ticks, and the stop
per fault kind: from the fault on the wire to the ``stopj`` the emulator receives
(detection included), with the link's own part (its detection -> ``stopj`` sent) beside
it, as p50/p99/max over repeated injections of a protective stop, a stale stream and a
malformed packet, and one e-stop (fatal, so last). By default the emulator runs in its own
process, as a controller would, so the two do not share a GIL, at SCHED_FIFO where the
host allows.

``comm`` picks the communicator: ``process`` (its own process, what ``ppor actor`` runs) or
``thread`` (a thread of this process, as before). ``gil_load`` adds what shares the actor's
GIL: a thread running a policy forward pass (the 64x64 Agent of the UR5 task) and a msgpack
decode of its Weights message in a tight loop. The run uses the actor's switch interval
(0.5 ms), so the thread figure is the one the actor would see.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from ppor.bench.common import other_cpu, report, training_load
from ppor.bench.stalls import StallProbe, probe_summary
from ppor.clock import REALTIME_SWITCH_INTERVAL_S
from ppor.errors import PporError
from ppor.ur5.link.arm import Communicator
from ppor.ur5.link.comm_process import LINK_PRIORITY, ProcessCommunicator
from ppor.ur5.link.communicator import FaultEvent, LinkConfig, UR5Communicator
from ppor.ur5.link.dashboard import DashboardClient
from ppor.ur5.link.versions import format_version, parse_version

FAULTS = (("pstop", "protective stop"), ("stall 0.4", "stale stream"), ("truncate", "malformed"))
ESTOP = ("estop", "e-stop")
FAULT_REPEATS = 10  # each recoverable fault kind, for its p99 and max
STOP_TARGET_MS = 8.0  # one controller tick: the fault's packet to the stopj at the controller
COMMS = ("process", "thread")
EMULATOR_PRIORITY = 20  # above the link process (11) and the actor's loop (10)


def _firmware_text(firmware: str | tuple[int, ...]) -> str:
    """The version as text for the emulator's command line; a float is refused (VersionError),
    since 3.10 and 3.1 are the same float."""
    return format_version(parse_version(firmware))


@contextlib.contextmanager
def local_emulator(
    firmware: str | tuple[int, ...],
    in_process: bool = False,
    limits: str = "physical",
    info: dict[str, Any] | None = None,
) -> Iterator[tuple[int, int]]:
    """A local emulator (``limits``: its joint-limit preset); yields (realtime port,
    dashboard port); ``info`` gets its ready line (the RTDE port, the packet size)."""
    firmware = _firmware_text(firmware)
    info = {} if info is None else info
    if in_process:
        from ppor.ur5.link.emulator import EmulatorConfig, UR5Emulator

        config = EmulatorConfig(
            port=0, dashboard_port=0, rtde_port=0, firmware=firmware, limits=limits
        )
        emu = UR5Emulator(config).start()
        info.update(rtde_port=emu.rtde_port, packet_size=emu.packet_size)
        try:
            yield emu.port, emu.dashboard_port
        finally:
            emu.close()
        return
    cmd = [sys.executable, "-m", "ppor.ur5.link.commands", "ur5-emulator"]
    cmd += ["--port", "0", "--dashboard-port", "0", "--rtde-port", "0", "--firmware", firmware]
    cmd += ["--joint-limits", limits]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    _as_controller(proc.pid)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 20.0)
        line = proc.stdout.readline() if ready else ""
        if not line:
            raise PporError("the ur5 emulator process did not start")
        info.update(json.loads(line))
        yield int(info["realtime_port"]), int(info["dashboard_port"])
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _as_controller(pid: int) -> None:
    """SCHED_FIFO for the emulator, where allowed: a controller has a machine to itself, and
    the emulator's clock and receive times are the measurement. Set before it starts its
    threads (it is still importing), so they all inherit it."""
    with contextlib.suppress(AttributeError, PermissionError, OSError):
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(EMULATOR_PRIORITY))


def _wave(t: float) -> list[float]:
    """A gentle joint-velocity action, as a policy would send (rad/s)."""
    w = 2 * math.pi / 4.0
    return [0.0, 0.2 * math.sin(w * t), -0.2 * math.sin(w * t), 0.0, 0.0, 0.0]


class _GilLoad:
    """A thread that keeps this process's GIL busy the way the actor's work does."""

    def __init__(self) -> None:
        import msgpack
        import numpy as np
        import torch

        from ppor.policy.networks import Agent
        from ppor.policy.weights import agent_to_weights
        from ppor.protocol.messages import Encoder

        torch.set_num_threads(1)
        self._agent = Agent(8, 2)
        self._payload = Encoder("bench", "learner/bench").encode(agent_to_weights(self._agent, 0))
        self._unpack = msgpack.unpackb
        self._obs = np.zeros(8, dtype=np.float32)
        self._rng = np.random.default_rng(0)
        self.iterations = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gil-load", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._agent.act(self._obs, self._rng)
            self._unpack(self._payload)
            self.iterations += 1

    def __enter__(self) -> _GilLoad:
        self._started = time.monotonic()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.rate = self.iterations / max(1e-9, time.monotonic() - self._started)


def _communicator(comm: str, config: LinkConfig, rt_priority: int) -> Communicator:
    """``comm`` is one of COMMS (run_ur5_link_bench checks it before anything starts)."""
    if comm == "thread":
        return UR5Communicator(config).start(wait=5.0)
    return ProcessCommunicator(config, rt_priority=rt_priority).start(wait=5.0)


def _new_fault(comm: Communicator, before: int, timeout: float) -> FaultEvent | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        faults = comm.faults()
        if len(faults) > before:
            return faults[before]
        time.sleep(0.002)
    return None


def _inject(comm: Communicator, control: DashboardClient, command: str) -> float | None:
    """Inject one fault through the emulator's control channel; the communicator's own
    detection -> stopj-sent time for it, in seconds (None: no fault reported in 2 s)."""
    before = len(comm.faults())
    control.command(f"emulator {command}")
    fault = _new_fault(comm, before, 2.0)
    return None if fault is None else fault.stop_latency


def _stop_response(control: DashboardClient) -> float | None:
    """The emulator's view of the fault just injected: its packet (or bytes, or last packet
    before a stall) on the wire -> the stopj it received, in seconds."""
    time.sleep(0.05)  # the emulator's reader logs the stopj a moment after the link sends it
    return json.loads(control.command("emulator stop-response"))["stop_response_s"]


def _quantiles(values: list[float | None]) -> dict[str, Any]:
    got = sorted(1000.0 * v for v in values if v is not None)
    if not got:
        return {"n": 0, "missed": len(values), "p50": None, "p99": None, "max": None}
    return {
        "n": len(got),
        "missed": len(values) - len(got),
        "p50": round(float(np.percentile(got, 50)), 3),
        "p99": round(float(np.percentile(got, 99)), 3),
        "max": round(got[-1], 3),
    }


def stop_summary(
    wire: dict[str, list[float | None]], own: dict[str, list[float | None]]
) -> dict[str, Any]:
    """Per fault kind, p50/p99/max of the end-to-end stop (fault on the wire -> stopj at the
    emulator; the stale stream's past its limit) and of the link's own part (its detection
    -> stopj sent), in ms, and the verdict against STOP_TARGET_MS: every fault answered, the
    worst end-to-end within the target."""
    response = {name: _quantiles(v) for name, v in wire.items()}
    maxima = [q["max"] for q in response.values()]
    missed = sum(q["missed"] for q in response.values())
    worst = None if missed or any(m is None for m in maxima) else max(maxima)
    return {
        "stop_response_ms": response,
        "stop_response_max_ms": worst,
        "stop_response_target_ms": STOP_TARGET_MS,
        "stop_response_within_target": worst is not None and worst <= STOP_TARGET_MS,
        "stop_latency_ms": {name: _quantiles(v) for name, v in own.items()},
    }


def _late_packet_overlaps(start: float, length: float, stream: dict[str, Any]) -> bool:
    """Whether a late state packet (a packet gap over 1.5 stream periods) overlaps this
    interval (s)."""
    late = stream.get("packet_gap_events_late", [])
    return any(p < start + length and start < p + p_len for p, p_len in late)


def _link_gaps(stream: dict[str, Any]) -> int:
    """Command gaps over 16 ms that no late packet overlaps: not the emulator's."""
    gaps = stream.get("gap_events_over_16ms", [])
    return sum(not _late_packet_overlaps(start, length, stream) for start, length in gaps)


def gap_attribution(stream: dict[str, Any], probe: StallProbe) -> dict[str, Any]:
    """Every command gap over 16 ms, by cause: the host (the stall probe was late too, or the
    loop core's steal counter moved), the emulator (a late state packet overlaps it), or our
    own (the rest)."""
    events = [(round(s * 1e9), round(d * 1e9)) for s, d in stream.get("gap_events_over_16ms", [])]
    rest, host = probe.explain(events)
    emulator = [e for e in rest if _late_packet_overlaps(e[0] / 1e9, e[1] / 1e9, stream)]
    own = [e for e in rest if e not in emulator]
    t0 = probe.started_ns
    return {
        "gaps_over_16ms_own": len(own),
        "gaps_over_16ms_host": len(host),
        "gaps_over_16ms_emulator": len(emulator),
        "gaps_over_16ms_own_events_ms": [_ms_pair(e, t0) for e in own],
        "gaps_over_16ms_host_evidence_ms": [
            {"gap": _ms_pair(e, t0), kind: _ms_pair(q, t0)} for e, kind, q in host
        ],
        "gaps_over_16ms_host_by_steal": sum(kind == "steal" for _, kind, _ in host),
        "emulator_packets_late": stream.get("packets_late"),
        "emulator_stream_period_ms": stream.get("stream_period_ms"),
        "emulator_packet_interval_p99_ms": stream.get("packet_intervals_ms", {}).get("p99"),
    }


def _ms_pair(e: tuple[int, int], t0: int) -> list[float]:
    return [round((e[0] - t0) / 1e6, 3), round(e[1] / 1e6, 3)]


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else round(1000.0 * seconds, 3)


def run_ur5_link_bench(
    ticks: int = 10_000,
    *,
    firmware: str = "3.5",
    in_process: bool = False,
    comm: str = "process",
    gil_load: bool = False,
    rt_priority: int = LINK_PRIORITY,
    train_load: bool = False,
    state: str = "realtime",
    fault_repeats: int = FAULT_REPEATS,
) -> dict[str, Any]:
    """Run the measurement and return its figures (times in ms); ``train_load`` runs a real
    ``ppor train`` on the other core meanwhile; each recoverable fault kind is injected
    ``fault_repeats`` times, the fatal e-stop once."""
    if ticks < 10:
        raise PporError("--ticks must be at least 10")
    if fault_repeats < 1:
        raise PporError("--fault-repeats must be at least 1")
    if comm not in COMMS:
        raise PporError(f"unknown --comm {comm!r} (choose from {', '.join(COMMS)})")
    started = time.monotonic()
    info: dict[str, Any] = {}
    switch = sys.getswitchinterval()
    sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    load = _GilLoad() if gil_load else contextlib.nullcontext()
    affinity = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    mine, other = other_cpu()
    if mine is not None:  # bench, link and emulator on one core; probe and load on the other
        os.sched_setaffinity(0, {mine})
    try:
        with (
            training_load(other) if train_load else contextlib.nullcontext(),
            StallProbe(priority=max(1, rt_priority), cpu=other, watch_cpu=mine) as probe,
            local_emulator(firmware, in_process, info=info) as (port, dash_port),
        ):
            config = LinkConfig(
                port=port,
                dashboard_port=dash_port,
                unlock_delay=0.2,
                state=state,
                rtde_port=info.get("rtde_port") or 30004,
            )
            link = _communicator(comm, config, rt_priority)
            try:
                with load:
                    result = _measure(link, dash_port, ticks, state, fault_repeats)
            finally:
                link.close()
    finally:
        sys.setswitchinterval(switch)
        if affinity:
            os.sched_setaffinity(0, affinity)
    stream = result.pop("_stream")
    result.update(gap_attribution(stream, probe))
    result.update(probe_summary(probe))
    return {
        "comm": comm,
        "link_scheduling": (
            link.priority if isinstance(link, ProcessCommunicator) else "a thread of this process"
        ),
        "gil_load": gil_load,
        "load": "ppor train on the other core" if train_load else "none",
        "gil_load_per_s": round(load.rate, 1) if isinstance(load, _GilLoad) else None,
        "emulator": "in-process" if in_process else "subprocess",
        "firmware": firmware,
        "state_source": state,
        "packet_size": info.get("packet_size"),
        **result,
        "wall_s": round(time.monotonic() - started, 1),
    }


def _measure(
    comm: Communicator,
    dash_port: int,
    ticks: int,
    state: str = "realtime",
    fault_repeats: int = FAULT_REPEATS,
) -> dict[str, Any]:
    """Stream ``ticks`` ticks with a new action every 40 ms, then inject the faults (garbage
    for the malformed one under RTDE, which the emulator does not truncate)."""
    control = DashboardClient("127.0.0.1", dash_port)
    try:
        time.sleep(0.2)
        control.command("emulator reset-stats")
        per_tick = max(1, round(0.008 / (comm.stats.stream_period or 0.008)))  # 4 at 500 Hz
        seq0, _, _ = comm.latest()
        seq, t0 = seq0, time.monotonic()
        while seq - seq0 < ticks * per_tick:
            got = comm.wait_state(seq, 1.0)
            if got is None:
                break
            if (got[0] - seq0) // (5 * per_tick) != (seq - seq0) // (5 * per_tick):  # 40 ms
                comm.speedj(_wave(time.monotonic() - t0))
            seq = got[0]
        measured = (seq - seq0) // per_tick
        stream: dict[str, Any] = json.loads(control.command("emulator stats"))
        run_faults = comm.pop_faults()
        own: dict[str, list[float | None]] = {name: [] for _, name in (*FAULTS, ESTOP)}
        wire: dict[str, list[float | None]] = {name: [] for _, name in (*FAULTS, ESTOP)}
        for _ in range(fault_repeats):
            for command, name in FAULTS:
                if command == "truncate" and state != "realtime":
                    command = "garbage"
                comm.recover(5.0)
                comm.speedj(_wave(0.5))
                time.sleep(0.1)
                own[name].append(_inject(comm, control, command))
                wire[name].append(_stop_response(control))
                time.sleep(0.5)
        comm.recover(5.0)  # an e-stop is fatal to the link: once, last
        own[ESTOP[1]].append(_inject(comm, control, ESTOP[0]))
        wire[ESTOP[1]].append(_stop_response(control))
    finally:
        control.close()
    gaps = stream["gaps"]
    # the stale stream's response runs from its last packet: take its limit off, so every
    # kind is held against the same target, the time the link adds after it could know
    past = comm.stale_after()
    wire["stale stream"] = [None if v is None else v - past for v in wire["stale stream"]]
    return {
        "ticks": measured,
        "commands": gaps["n"] + 1,
        "gap_p50_ms": round(gaps["p50_ms"], 3),
        "gap_p99_ms": round(gaps["p99_ms"], 3),
        "gap_max_ms": round(gaps["max_ms"], 3),
        "gaps_over_16ms": gaps["over_16ms"],
        "gaps_over_16ms_packets_on_time": _link_gaps(stream),
        "packet_gap_p99_ms": round(stream["packet_gaps"]["p99_ms"], 3),
        "packet_gap_max_ms": round(stream["packet_gaps"]["max_ms"], 3),
        "packet_gaps_over_16ms": stream["packet_gaps"]["over_16ms"],
        "response_p99_ms": round(stream["response_ms"]["p99"], 3),
        "response_max_ms": round(stream["response_ms"]["max"], 3),
        "faults_during_run": [f"{f.kind.value}: {f.message}" for f in run_faults],
        "emulator_late_ticks": stream["late_ticks"],
        "fault_repeats": fault_repeats,
        "stale_limit_ms": _ms(past),
        **stop_summary(wire, own),
        "_stream": stream,
    }


def render(result: dict[str, Any], as_json: bool) -> None:
    """A rich table, or one JSON line."""
    load = "off" if not result["gil_load"] else f"on, {result['gil_load_per_s']:.0f} iterations/s"
    rows = [
        ("communicator", f"{result['comm']} ({result['link_scheduling']})"),
        ("GIL load in this process", load),
        ("ticks measured", str(result["ticks"])),
        (
            "emulator",
            f"{result['emulator']}, firmware {result['firmware']}, "
            f"{result['packet_size']}-byte packets every {result['emulator_stream_period_ms']} ms",
        ),
        ("state source", result["state_source"]),
        ("commands received", str(result["commands"])),
        ("command gap p50 / p99 / max", _gap_row(result)),
        ("gaps > 16 ms", str(result["gaps_over_16ms"])),
        ("  of them with the packets on time", str(result["gaps_over_16ms_packets_on_time"])),
        ("  own / host / emulator", _causes(result)),
        (
            "stall probe: stalls / max",
            f"{result['probe_stalls']} / {result['probe_stall_max_ms']} ms",
        ),
        (
            "  host gaps seen as steal of the link's core",
            str(result["gaps_over_16ms_host_by_steal"]),
        ),
        ("steal of the link's core (hypervisor)", f"{result['loop_core_steal_ms']} ms"),
        ("state packet gap p99 / max (emulator clock)", _pair(result, "packet_gap")),
        ("state packets late > 16 ms", str(result["packet_gaps_over_16ms"])),
        ("packet sent -> command received p99 / max", _pair(result, "response")),
        ("faults during the run", str(len(result["faults_during_run"]))),
    ]
    verdict = "within" if result["stop_response_within_target"] else "NOT within"
    rows.append(
        (
            "fault on the wire -> stopj at the emulator, worst",
            f"{_fmt_ms(result['stop_response_max_ms'])} ({verdict} "
            f"{result['stop_response_target_ms']:.0f} ms; stale stream past its "
            f"{result['stale_limit_ms']:.0f} ms limit)",
        )
    )
    for name, q in result["stop_response_ms"].items():
        rows.append((f"  {name}: n, p50 / p99 / max", _quantile_row(q)))
    for name, q in result["stop_latency_ms"].items():
        rows.append((f"link's own part (detected -> stopj sent): {name}", _quantile_row(q)))
    rows.append(("wall", f"{result['wall_s']} s"))
    report("ppor bench ur5-link", rows, result, as_json)


def _causes(result: dict[str, Any]) -> str:
    return " / ".join(str(result[f"gaps_over_16ms_{k}"]) for k in ("own", "host", "emulator"))


def _gap_row(result: dict[str, Any]) -> str:
    return (
        f"{result['gap_p50_ms']:.2f} / {result['gap_p99_ms']:.2f} / {result['gap_max_ms']:.2f} ms"
    )


def _pair(result: dict[str, Any], key: str) -> str:
    return f"{result[key + '_p99_ms']:.2f} / {result[key + '_max_ms']:.2f} ms"


def _quantile_row(q: dict[str, Any]) -> str:
    missed = f", {q['missed']} unanswered" if q["missed"] else ""
    if not q["n"]:
        return f"0{missed}"
    return f"{q['n']}{missed}, {q['p50']:.3f} / {q['p99']:.3f} / {q['max']:.3f} ms"


def _fmt_ms(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f} ms"
