"""A UR controller emulator: the realtime (30003) and dashboard (29999) servers of a CB3 or an
e-series controller, backed by the MuJoCo :class:`~ppor.ur5.sim.arm.SimulatedArm`.

It lets every test and demo run the real communicator over real TCP. Every 8 ms it ticks the
arm; it streams a state packet in the chosen firmware's layout at that firmware's rate: every
8 ms for a CB3 (3.x), every 2 ms for an e-series (5.x). The arm integrates at 125 Hz, so at
500 Hz four packets carry each tick's state, with the controller time 2 ms apart (a real
e-series interpolates; nothing here reads between ticks). It executes the speedj/stopj/
movej lines it receives and logs and ignores anything else, as a controller rejects a
program it cannot compile. Like a controller it protective-stops when starved of commands
while moving under speedj, or when a joint moves further past its limit.

Faults are injected on demand, through the Python API, through ``emulator ...`` lines on the
dashboard port (a control channel), or scheduled from the command line (``--fault``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ppor.ur5.link.arrival import STAMP_SPACE, arrival_time, stamp_arrivals
from ppor.ur5.link.dashboard import DashboardServer
from ppor.ur5.link.packets import build_packet, layout_for_firmware, layout_for_size
from ppor.ur5.link.rtde_server import RtdeServer
from ppor.ur5.link.urscript import MoveJ, SpeedJ, StopJ, URScriptError, parse_command
from ppor.ur5.link.versions import (
    Version,
    format_version,
    parse_version,
    stream_period,
)
from ppor.ur5.sim.arm import TICK, ArmState, RobotMode, SafetyMode, SimulatedArm
from ppor.ur5.sim.controller_safety import ControllerSafety, joint_limits
from ppor.ur5.sim.monitor import SafetyMonitor

__all__ = [
    "FAULT_KINDS",
    "EmulatorConfig",
    "ReceivedCommand",
    "UR5Emulator",
    "gap_stats",
    "joint_limits",
    "parse_fault_spec",
    "serve",
]

log = logging.getLogger(__name__)

JOINT_MODE_RUNNING = 253.0
JOINT_MODE_POWER_OFF = 239.0
FAULT_KINDS = ("drop", "latency", "truncate", "garbage", "stall", "resume", "pstop", "estop")


@dataclass
class EmulatorConfig:
    """Where the emulator listens and how strict its controller is."""

    host: str = "127.0.0.1"
    port: int = 30003  # 0 picks a free port
    dashboard_port: int = 29999
    firmware: str | Version = "3.5"  # a version string or tuple, never a float
    starve_limit: float = 0.2  # s without a command while moving under speedj -> pstop
    moving_speed: float = 0.05  # rad/s: faster than this counts as moving
    limits: str = "physical"
    seed: int | None = None
    q0: np.ndarray | None = None
    history: int = 200_000  # received commands kept for inspection
    # SCHED_FIFO priority of the 125 Hz tick thread (0: normal scheduling). Above the
    # actor's (10): it stands in for a controller, whose clock nothing of ours delays.
    rt_priority: int = 20
    # bytes of zeros after the layout's fields: a newer minor version's longer packet
    packet_extra: int = 0
    rtde_port: int | None = 30004  # 0: a free port; None: no RTDE server

    def __post_init__(self) -> None:
        self.firmware = parse_version(self.firmware)
        if self.packet_extra < 0 or self.packet_extra % 8:
            raise ValueError(f"packet_extra {self.packet_extra} is not a multiple of 8 bytes")

    @property
    def version(self) -> Version:
        return parse_version(self.firmware)


@dataclass(frozen=True)
class ReceivedCommand:
    """One URScript line as the emulator received it (``kind`` 'other' if not understood)."""

    t: float  # monotonic time it reached this host's socket (the kernel's stamp)
    kind: str
    line: str
    accepted: bool
    packet_seq: int  # sequence number of the last packet sent before it arrived


@dataclass
class _Client:
    sock: socket.socket
    addr: tuple[str, int]
    alive: bool = True
    lock: threading.Lock = field(default_factory=threading.Lock)


def gap_stats(times: np.ndarray) -> dict[str, float]:
    """p50/p99/max gap (ms) between consecutive times and the count of gaps over 16 ms."""
    gaps = np.diff(np.asarray(times, dtype=float)) * 1000.0
    if gaps.size == 0:
        return {"n": 0, "p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0, "over_16ms": 0}
    return {
        "n": int(gaps.size),
        "p50_ms": float(np.percentile(gaps, 50)),
        "p99_ms": float(np.percentile(gaps, 99)),
        "max_ms": float(gaps.max()),
        "over_16ms": int((gaps > 16.0).sum()),
    }


def gap_events(times: np.ndarray, over_s: float = 0.016) -> list[tuple[float, float]]:
    """(start, length) in seconds of every gap between consecutive times longer than over_s."""
    t = np.asarray(times, dtype=float)
    if t.size < 2:
        return []
    gaps = np.diff(t)
    idx = np.flatnonzero(gaps > over_s)
    return [(float(t[i]), float(gaps[i])) for i in idx]


def _percentiles(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(values.max())}


class UR5Emulator:
    """The emulated controller; ``start()`` it, point a communicator at ``port``."""

    def __init__(self, config: EmulatorConfig | None = None) -> None:
        self.config = config or EmulatorConfig()
        self.version = self.config.version
        self.layout = layout_for_firmware(self.version)
        self.packet_size = self.layout.size + self.config.packet_extra
        self.period = stream_period(self.version)  # s between packets
        self._per_tick = round(TICK / self.period)  # packets per arm tick
        self._safety = ControllerSafety(
            self.config.limits, self.config.starve_limit, self.config.moving_speed
        )
        self.arm = SimulatedArm(self.config.q0, seed=self.config.seed)
        # UR5_default's box and speed_max, watched every tick in wall time (under _arm_lock)
        self.monitor = SafetyMonitor()
        self._arm_lock = threading.Lock()
        self._clients: list[_Client] = []
        self._clients_lock = threading.Lock()
        self._stop = threading.Event()
        self._listener = socket.create_server((self.config.host, self.config.port))
        self._listener.settimeout(0.2)
        self.port: int = self._listener.getsockname()[1]
        self._dashboard = DashboardServer(
            self.handle_dashboard, self.config.host, self.config.dashboard_port
        )
        self.dashboard_port = self._dashboard.port
        self.rtde: RtdeServer | None = None
        if self.config.rtde_port is not None:
            rate = 1.0 / self.period
            self.rtde = RtdeServer(self.config.host, self.config.rtde_port, self.version, rate)
        self.rtde_port = None if self.rtde is None else self.rtde.port
        self._commands: deque[ReceivedCommand] = deque(maxlen=self.config.history)
        self._commands_cv = threading.Condition()
        self._packet_seq = 0
        self._packet_log: deque[tuple[int, float, int]] = deque(maxlen=self.config.history)
        # (due time, bytes, safety mode, whether the bytes carry an injected malformation)
        self._outbox: deque[tuple[float, bytes, int, bool]] = deque()
        # When each injected malformation (truncated packet, garbage) went on the wire.
        self._malformed_sent: deque[float] = deque(maxlen=64)
        # Fault-injection state, read by the tick thread.
        self._latency = 0.0
        self._streaming = True
        self._stall_until: float | None = None
        self._inject_truncate: int | None = None
        self._inject_garbage: int | None = None
        self._rng = np.random.default_rng(self.config.seed)
        self._powered = True
        self._brakes_released = True
        self._speed_active = False
        self._last_motion_cmd = time.monotonic()
        self.pstop_reasons: list[str] = []
        self.events: list[tuple[float, str]] = []
        self.ticks = 0
        self.late_ticks = 0
        self._threads = [
            threading.Thread(target=self._accept_loop, name="emu-accept", daemon=True),
            threading.Thread(target=self._tick_loop, name="emu-tick", daemon=True),
        ]

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> UR5Emulator:
        self._dashboard.start()
        if self.rtde is not None:
            self.rtde.start()
        for thread in self._threads:
            thread.start()
        log.info(
            "ur5 emulator: realtime %s:%d, dashboard %d, firmware %s (%d-byte packets, %.0f Hz)",
            self.config.host,
            self.port,
            self.dashboard_port,
            format_version(self.version),
            self.packet_size,
            1.0 / self.period,
        )
        return self

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self._listener.close()
        self.drop_connections(record=False)
        if self.rtde is not None:
            self.rtde.close()
        self._dashboard.close()
        for thread in self._threads:
            if thread.is_alive():
                thread.join(timeout=1.0)

    def __enter__(self) -> UR5Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ fault injection
    def _event(self, what: str) -> None:
        self.events.append((time.monotonic(), what))
        log.warning("ur5 emulator fault injected: %s", what)

    def drop_connections(self, record: bool = True) -> None:
        """Close every realtime connection at once (a cable pull, a controller reboot).

        The clients are marked dead before the event is stamped, and a reader checks its
        client after stamping what it read: so a command stamped after the drop is never
        the old connection's (its bytes, read late, are lost as on a pulled cable)."""
        with self._clients_lock:
            clients, self._clients = self._clients, []
        for client in clients:
            client.alive = False
        if record:
            self._event("drop")
        for client in clients:
            with contextlib.suppress(OSError):
                client.sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                client.sock.close()
        if record and self.rtde is not None:
            self.rtde.drop()

    def set_latency(self, seconds: float) -> None:
        """Delay every outgoing state packet by ``seconds``."""
        self._event(f"latency {seconds}")
        self._latency = max(0.0, float(seconds))

    def send_truncated(self, nbytes: int | None = None) -> None:
        """Send only the first ``nbytes`` of the next packet, then carry on streaming."""
        self._event("truncate")
        self._inject_truncate = nbytes if nbytes is not None else self.packet_size // 2 + 3

    def send_garbage(self, nbytes: int = 64) -> None:
        """Send ``nbytes`` of random bytes (with an impossible size header) before the next
        packet."""
        self._event("garbage")
        self._inject_garbage = max(4, int(nbytes))

    def stop_streaming(self, seconds: float | None = None) -> None:
        """Stop sending packets (the arm keeps running), forever or for ``seconds``."""
        self._event(f"stall {seconds}")
        self._stall_until = None if seconds is None else time.monotonic() + seconds
        self._streaming = False

    def resume_streaming(self) -> None:
        self._event("resume")
        self._streaming = True
        self._stall_until = None

    def raise_protective_stop(self, reason: str = "injected") -> None:
        self._event("pstop")
        with self._arm_lock:
            self._pstop_locked(reason)

    def raise_estop(self, mode: int = SafetyMode.ROBOT_EMERGENCY_STOP) -> None:
        """Press an emergency stop (robot e-stop by default; any other safety mode works)."""
        self._event(f"estop {int(mode)}")
        with self._arm_lock:
            self.arm.set_safety_mode(int(mode))

    def clear_estop(self) -> None:
        """Release the e-stop and reset the safety system (a person at the pendant)."""
        self._event("clear-estop")
        with self._arm_lock:
            self.arm.set_safety_mode(SafetyMode.NORMAL)

    def inject(self, kind: str, arg: float | None = None) -> None:
        """Inject a fault by name (see FAULT_KINDS): the CLI and control channel use this."""
        if kind == "drop":
            self.drop_connections()
        elif kind == "latency":
            self.set_latency(0.05 if arg is None else arg)
        elif kind == "truncate":
            self.send_truncated(None if arg is None else int(arg))
        elif kind == "garbage":
            self.send_garbage(64 if arg is None else int(arg))
        elif kind == "stall":
            self.stop_streaming(arg)
        elif kind == "resume":
            self.resume_streaming()
        elif kind == "pstop":
            self.raise_protective_stop()
        elif kind == "estop":
            self.raise_estop(SafetyMode.ROBOT_EMERGENCY_STOP if arg is None else int(arg))
        elif kind == "clear-estop":
            self.clear_estop()
        else:
            raise ValueError(f"unknown fault {kind!r} (known: {', '.join(FAULT_KINDS)})")

    # ------------------------------------------------------------------ inspection
    def commands(self, since: float = 0.0) -> list[ReceivedCommand]:
        """Received command lines at or after monotonic time ``since``, oldest first."""
        with self._commands_cv:
            return [c for c in self._commands if c.t >= since]

    def wait_command(self, kind: str, since: float, timeout: float) -> ReceivedCommand | None:
        """The first command of ``kind`` received at or after ``since``, waiting up to
        ``timeout`` s."""
        deadline = time.monotonic() + timeout
        with self._commands_cv:
            while True:
                for cmd in self._commands:
                    if cmd.t >= since and cmd.kind == kind:
                        return cmd
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._commands_cv.wait(left)

    def packets_sent(self) -> list[tuple[int, float, int]]:
        """Recent packets as (sequence, monotonic send time, safety mode).

        A copy made in one C call: a Python loop over the deque while the tick thread
        appends raises "deque mutated during iteration" (``emulator stats`` did, after
        10 minutes of packets on a loaded host)."""
        return list(self._packet_log)

    def fault_on_wire(self, since: float, kind: str) -> float | None:
        """When the fault injected at ``since`` (of ``kind``, a FAULT_KINDS name) first
        showed on the wire: the first packet in a stop-worthy safety mode (pstop, estop); the
        garbage's send; for a truncated packet the next packet's send, whose bytes are the
        first a client can find wrong (a short packet on a stream is only a pause until
        then); or, for a stall, the last packet before the silence, the stream's last sign of
        life (a client can only notice the silence after its own stale limit)."""
        if kind in ("pstop", "estop"):
            sent = [t for _, t, mode in self.packets_sent() if t >= since and mode not in (1, 2)]
            return sent[0] if sent else None
        if kind == "stall":  # the tick thread may send one more packet after the event
            stop = next((c for c in self.commands(since) if c.kind == "stopj"), None)
            end = since if stop is None else stop.t
            before = [t for _, t, _ in self.packets_sent() if t <= end]
            return before[-1] if before else None
        if kind not in ("truncate", "garbage"):
            return None
        bad = next((t for t in list(self._malformed_sent) if t >= since), None)
        if kind == "garbage" or bad is None:
            return bad
        # a short packet shows only when the next one's bytes arrive
        return next((t for _, t, _ in self.packets_sent() if t > bad), None)

    def stop_response(self, since: float, kind: str) -> float | None:
        """Seconds from the fault on the wire (``fault_on_wire``) to the first stopj received
        after it: the controller-side view of the stop latency, detection included."""
        sent = self.fault_on_wire(since, kind)
        if sent is None:
            return None
        stop = next((c for c in self.commands(max(sent, since)) if c.kind == "stopj"), None)
        return None if stop is None else stop.t - sent

    def clear_commands(self) -> None:
        with self._commands_cv:
            self._commands.clear()

    def stats(self) -> dict[str, object]:
        """Command-stream gaps, counts and controller state, for tests and the bench."""
        cmds = self.commands()
        kinds: dict[str, int] = {}
        for c in cmds:
            kinds[c.kind] = kinds.get(c.kind, 0) + 1
        state = self.state()
        start = cmds[0].t if cmds else math.inf
        packets = [(seq, t) for seq, t, _ in self.packets_sent() if t >= start]
        sent_at = dict(packets)
        response = [c.t - sent_at[c.packet_seq] for c in cmds if c.packet_seq in sent_at]
        cmd_times = np.array([c.t for c in cmds])
        packet_times = np.array([t for _, t in packets])
        intervals = np.diff(packet_times) * 1000.0
        period_ms = 1000.0 * self.period
        return {
            "gaps": gap_stats(cmd_times),
            "gap_events_over_16ms": gap_events(cmd_times),
            "packet_gaps": gap_stats(packet_times),
            # the emulator's own timekeeping: a controller streams every period, on time;
            # a packet over 1.1 periods apart is late, one over 1.5 periods a hiccup
            "stream_period_ms": period_ms,
            "packet_intervals_ms": _percentiles(intervals),
            "packets_late": int((intervals > 1.1 * period_ms).sum()),
            "packet_gap_events_late": gap_events(packet_times, 1.5 * self.period),
            # the same at 125 Hz's fixed bounds, which bench.safety and its tests read
            "packets_late_over_8_8ms": int((intervals > 8.8).sum()),
            "packet_gap_events_over_12ms": gap_events(packet_times, 0.012),
            "response_ms": _percentiles(np.array(response) * 1000.0),
            "commands": kinds,
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "packets": self._packet_seq,
            "clients": len(self._clients),
            "safety_mode": state.safety_mode,
            "robot_mode": self._robot_mode(state),
            "pstop_reasons": list(self.pstop_reasons),
        }

    def state(self) -> ArmState:
        with self._arm_lock:
            return self.arm.state()

    # ------------------------------------------------------------------ dashboard
    def handle_dashboard(self, text: str) -> str:
        """Answer one dashboard line the way a CB3 does (plus ``emulator ...`` controls)."""
        cmd = " ".join(text.lower().split())
        if cmd.startswith("emulator"):
            return self._control(cmd.split()[1:])
        with self._arm_lock:
            mode = self.arm.state().safety_mode
            if cmd == "unlock protective stop":
                if mode != SafetyMode.PROTECTIVE_STOP:
                    return "Protective stop releasing"
                if self.arm.unlock_protective_stop():
                    self._speed_active = False
                    return "Protective stop releasing"
                return "Cannot unlock protective stop: the robot is still moving"
            if cmd == "close safety popup":
                return "closing safety popup"
            if cmd == "polyscopeversion":
                return f"URSoftware {self._software()} (Jan 01 2024)"
            if cmd == "get robot model":
                return "UR5"
            if cmd == "robotmode":
                return f"Robotmode: {RobotMode(self._robot_mode(self.arm.state())).name}"
            if cmd == "safetymode":
                return f"Safetymode: {SafetyMode(mode).name}"
            if cmd == "power on":
                self._powered = True
                return "Powering on"
            if cmd == "power off":
                self._powered = False
                self._brakes_released = False
                self.arm.stopj(10.0)
                return "Powering off"
            if cmd == "brake release":
                if not self._powered:
                    return "Cannot release brakes: robot is powered off"
                self._brakes_released = True
                return "Brake releasing"
        log.info("ur5 emulator: unknown dashboard command %r", text)
        return f"could not understand: '{text}'"

    def _control(self, words: list[str]) -> str:
        if not words:
            controls = (*FAULT_KINDS, "stats", "reset-stats", "safety")
            return "emulator: expected one of " + ", ".join(controls)
        if words[0] == "stats":
            return json.dumps(self.stats())
        if words[0] == "stop-response":  # of the last fault injected
            since, what = self.events[-1] if self.events else (0.0, "none")
            kind = what.split()[0]
            return json.dumps({"kind": kind, "stop_response_s": self.stop_response(since, kind)})
        if words[0] == "safety":  # the monitor's figures since the last call, by phase
            with self._arm_lock:
                return json.dumps(self.monitor.take())
        if words[0] == "reset-stats":
            self.clear_commands()
            return "ok"
        try:
            arg = float(words[1]) if len(words) > 1 else None
            self.inject(words[0], arg)
        except ValueError as exc:
            return f"emulator: {exc}"
        return "ok"

    def _software(self) -> str:
        """The full version PolyScope prints: major.minor.bugfix.build."""
        parts = (*self.version, 0, 0)[:4] if len(self.version) < 4 else self.version
        return format_version(tuple(parts))

    # ------------------------------------------------------------------ realtime server
    def _robot_mode(self, state: ArmState) -> int:
        if not self._powered:
            return int(RobotMode.POWER_OFF)
        if not self._brakes_released:
            return int(RobotMode.IDLE)
        return state.robot_mode

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(sock, addr)
            with self._clients_lock:
                self._clients.append(client)
            log.info("ur5 emulator: realtime client %s:%d connected", *addr)
            threading.Thread(
                target=self._reader, args=(client,), name="emu-reader", daemon=True
            ).start()

    def _reader(self, client: _Client) -> None:
        buf = b""
        sock = client.sock
        sock.settimeout(0.5)  # also bounds the tick thread's sendall to a stuck client
        stamp_arrivals(sock)  # a command's time is when it arrived, not when it was read
        while client.alive and not self._stop.is_set():
            try:
                chunk, ancdata, _, _ = sock.recvmsg(65536, STAMP_SPACE)
            except TimeoutError:
                continue
            except OSError:
                break
            now = time.monotonic()
            if not chunk or not client.alive:  # closed, or dropped while these bytes came
                break
            arrived = arrival_time(ancdata, now)
            buf += chunk
            while b"\n" in buf:
                raw, _, buf = buf.partition(b"\n")
                self._execute(raw.decode("ascii", "replace").strip(), arrived)
        client.alive = False
        with self._clients_lock:
            if client in self._clients:
                self._clients.remove(client)
        with contextlib.suppress(OSError):
            sock.close()

    def _execute(self, line: str, now: float) -> None:
        if not line:
            return
        kind, accepted = "other", False
        try:
            cmd = parse_command(line)
        except URScriptError as exc:
            log.info("ur5 emulator: ignored %r (%s)", line, exc)
            cmd = None
        if cmd is not None:
            kind = type(cmd).__name__.lower()
            with self._arm_lock:
                accepted = (
                    self._powered
                    and self._brakes_released
                    and (self.arm.state().safety_mode in (SafetyMode.NORMAL, SafetyMode.REDUCED))
                )
                if accepted:
                    self._last_motion_cmd = now
                    if isinstance(cmd, SpeedJ):
                        self.arm.speedj(cmd.qd, cmd.a, cmd.t_min)
                        self._speed_active = any(abs(v) > 0.0 for v in cmd.qd)
                        self.monitor.command(kind, now, cmd.qd)
                    elif isinstance(cmd, StopJ):
                        self.arm.stopj(cmd.a)
                        self._speed_active = False
                        self.monitor.command(kind, now)
                    elif isinstance(cmd, MoveJ):
                        self.arm.movej(cmd.q, cmd.a, cmd.v, cmd.t)
                        self._speed_active = False
                        self.monitor.command(kind, now)
        with self._arm_lock:
            seq = self._seq_at(now)
        record = ReceivedCommand(now, kind, line, accepted, seq)
        with self._commands_cv:
            self._commands.append(record)
            self._commands_cv.notify_all()

    def _seq_at(self, t: float) -> int:
        """The last packet sent at or before ``t`` (a command can be read after newer ones
        left); under ``_arm_lock``, which the packet log is appended under."""
        seq = self._packet_seq
        for logged, sent_at, _ in reversed(self._packet_log):
            if sent_at <= t:
                return logged
            seq = logged - 1
        return seq

    def _pstop_locked(self, reason: str) -> None:
        if self.arm.state().safety_mode == SafetyMode.PROTECTIVE_STOP:
            return
        self.arm.protective_stop()
        self._speed_active = False
        self.pstop_reasons.append(reason)
        log.warning("ur5 emulator: protective stop (%s)", reason)
        if self.rtde is not None:  # a controller says so on its text channel too
            self.rtde.text(f"protective stop: {reason}", level=3)

    def _controller_checks(self, state: ArmState, now: float) -> None:
        """The controller's own safety (``ControllerSafety``), in wall time."""
        if state.safety_mode not in (SafetyMode.NORMAL, SafetyMode.REDUCED):
            return
        starved = now - self._last_motion_cmd if self._speed_active else None
        reason = self._safety.violation(state.q_actual, state.qd_actual, starved)
        if reason is not None:
            self._pstop_locked(reason)

    def _packet(self, state: ArmState, time_s: float) -> bytes:
        robot_mode = self._robot_mode(state)
        running = robot_mode == RobotMode.RUNNING
        values = {
            "time": time_s,
            "q_target": state.q_target,
            "qd_target": state.qd_target,
            "qdd_target": state.qdd_target,
            "q_actual": state.q_actual,
            "qd_actual": state.qd_actual,
            "tool_vector_actual": state.tool_vector_actual,
            "tool_vector_target": state.tool_vector_target,
            "robot_mode": float(robot_mode),
            "safety_mode": float(state.safety_mode),
            "joint_modes": np.full(6, JOINT_MODE_RUNNING if running else JOINT_MODE_POWER_OFF),
            "motor_temperatures": np.full(6, 30.0),
            "controller_timer": 0.0005,
            "speed_scaling": 1.0,
            "v_main": 48.0,
            "v_robot": 48.0 if self._powered else 0.0,
            "v_actual": np.full(6, 48.0 if self._powered else 0.0),
        }
        if self.layout.size >= 1060:
            values["program_state"] = 1.0
        if self.layout.size >= 1116:  # safety status: the safety mode's number, or more
            values["safety_status"] = float(state.safety_mode)
        return build_packet(self.layout.size, values, self.packet_size)

    def _rtde_values(self, state: ArmState, time_s: float) -> dict[str, object]:
        """The RTDE outputs of this tick (registers and unlisted variables are zero)."""
        robot_mode = self._robot_mode(state)
        mode = int(state.safety_mode)
        bits = {1: 0x1, 2: 0x2, 3: 0x4, 4: 0x8, 5: 0x10, 6: 0xA0, 7: 0xC0, 8: 0x100, 9: 0x200}
        running = robot_mode == RobotMode.RUNNING
        return {
            "timestamp": time_s,
            "target_q": state.q_target,
            "target_qd": state.qd_target,
            "target_qdd": state.qdd_target,
            "actual_q": state.q_actual,
            "actual_qd": state.qd_actual,
            "actual_TCP_pose": state.tool_vector_actual,
            "target_TCP_pose": state.tool_vector_target,
            "robot_mode": robot_mode,
            "joint_mode": [int(JOINT_MODE_RUNNING if running else JOINT_MODE_POWER_OFF)] * 6,
            "safety_mode": mode,
            "safety_status": mode,
            "joint_temperatures": [30.0] * 6,
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0 if self._powered else 0.0,
            "runtime_state": 1,  # stopped: no program runs; URScript lines still move it
            "robot_status_bits": 0x1 if self._powered else 0x0,
            "safety_status_bits": bits.get(mode, 0),
        }

    def _tick_loop(self) -> None:
        from ppor.clock import set_realtime_priority

        # Sleeping under SCHED_FIFO wakes within tens of µs; no spin, which would hold the
        # GIL of an in-process emulator's neighbours.
        log.info("ur5 emulator tick thread: %s", set_realtime_priority(self.config.rt_priority))
        next_at = time.monotonic()
        sub = 0  # packets sent since the arm's last tick
        while not self._stop.is_set():
            next_at += self.period
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:  # far behind (a stalled host): resynchronise, do not burst
                self.late_ticks += 1
                next_at = time.monotonic()
            now = time.monotonic()
            with self._arm_lock:
                if sub == 0:
                    state = self.arm.tick()
                    self._controller_checks(state, now)
                    self.monitor.observe(self.arm.state(), now)
                state = self.arm.state()
                stamp = state.time + sub * self.period
                packet = self._packet(state, stamp)
                rtde = None
                if self.rtde is not None and self.rtde.streaming:
                    rtde = self._rtde_values(state, stamp)
            sub = (sub + 1) % self._per_tick
            self.ticks += 1
            self._stream(packet, state.safety_mode, now, rtde)

    def _stream(
        self, packet: bytes, safety_mode: int, now: float, rtde: dict[str, object] | None
    ) -> None:
        if not self._streaming:
            if self._stall_until is None or now < self._stall_until:
                return
            self.resume_streaming()
        prefix = b""
        malformed = False
        if self._inject_garbage is not None:
            garbage = bytearray(self._rng.integers(0, 256, self._inject_garbage, dtype=np.uint8))
            while layout_for_size(int.from_bytes(garbage[:4], "big", signed=True)) is not None:
                garbage[0] ^= 0x55
            garbage[2] = 0  # no RTDE message type either
            prefix = bytes(garbage)
            packet = prefix + packet
            self._inject_garbage = None
            malformed = True
        if self._inject_truncate is not None:  # the realtime stream only
            packet = packet[: self._inject_truncate]
            self._inject_truncate = None
            malformed = True
        if rtde is not None and self.rtde is not None:
            if prefix:  # the RTDE client reads the garbage here, not on the realtime stream
                self._malformed_sent.append(time.monotonic())
            self.rtde.publish(rtde, prefix)
        self._outbox.append((now + self._latency, packet, safety_mode, malformed and rtde is None))
        while self._outbox and self._outbox[0][0] <= now:
            _, data, mode, marked = self._outbox.popleft()
            with self._clients_lock:
                clients = list(self._clients)
            # Logged before sending: a fast client may react before sendall returns.
            self._packet_seq += 1
            sent_at = time.monotonic()
            with self._arm_lock:  # the monitor's clock of the arm is when its state left
                self._packet_log.append((self._packet_seq, sent_at, mode))
                self.monitor.sent(sent_at)
            if marked:
                self._malformed_sent.append(sent_at)
            for client in clients:
                if not client.alive:
                    continue
                try:
                    with client.lock:
                        client.sock.sendall(data)
                except OSError:
                    client.alive = False


def parse_fault_spec(spec: str) -> tuple[float, str, float | None]:
    """``KIND[:ARG]@SECONDS`` (e.g. ``stall:0.5@10``) -> (seconds, kind, arg)."""
    what, at, when = spec.partition("@")
    kind, _, arg = what.partition(":")
    if not at or kind not in (*FAULT_KINDS, "clear-estop"):
        raise ValueError(
            f"bad fault {spec!r}: expected KIND[:ARG]@SECONDS, KIND one of {', '.join(FAULT_KINDS)}"
        )
    try:
        return float(when), kind, (float(arg) if arg else None)
    except ValueError:
        raise ValueError(f"bad fault {spec!r}: ARG and SECONDS must be numbers") from None


def serve(
    emu: UR5Emulator,
    schedule: list[tuple[float, str, float | None]],
    duration: float | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Run a started emulator, injecting scheduled faults, until ``duration`` s or ``stop``."""
    from ppor.clock import freeze_heap

    freeze_heap()  # no full collection under the tick thread, which keeps controller time
    stop = stop or threading.Event()
    start = time.monotonic()
    pending = sorted(schedule)
    while not stop.is_set():
        elapsed = time.monotonic() - start
        while pending and pending[0][0] <= elapsed:
            _, kind, arg = pending.pop(0)
            emu.inject(kind, arg)
        if duration is not None and elapsed >= duration:
            return
        stop.wait(0.01)
