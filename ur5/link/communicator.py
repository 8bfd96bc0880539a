"""The real-robot communicator: a SenseAct-style thread between a UR controller and the actor.

The thread owns the realtime socket (port 30003). Every state packet the controller streams
(125 Hz on a CB3, 500 Hz on an e-series) is framed, parsed and published to a shared buffer,
so the newest state is always the one read. One command line per control tick
(``command_period``, 8 ms, counted on the controller's own clock) answers it, built from the
newest action in another shared buffer: ``speedj`` while the action is fresh, ``stopj`` once
it is older than ``speedj_timeout``. A speedj's ``t`` is at least the command period, so it
never runs out between two commands. Callers never block on the socket; they write actions
and read the newest state under a lock. The stale-stream limit scales with the stream's
period, which the controller's clock tells (the smallest step of its ``time`` field).

The realtime layout follows the controller's own version: before each connection the
dashboard is asked ``PolyscopeVersion`` (RTDE says it on that path), and the first packet's
size must be that version's, or the link refuses the stream with one line naming both. A
configured ``firmware`` overrides the question; a dashboard that cannot answer leaves the
first packet's size to decide, as before.

Every fault (disconnect, stale stream, malformed packet, protective stop, e-stop or another
fatal safety mode) is detected in the thread, answered at once with ``stopj`` where the link
is up, recorded as a typed :class:`FaultEvent`, and latches a *halt*: motion commands are
refused until the caller calls :meth:`UR5Communicator.recover`, which is the episode reset.
So an episode that saw a fault can never silently carry on moving the arm.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from ppor.clock import RunQueueWait
from ppor.ur5.link.arrival import STAMP_SPACE, arrival_time, stamp_arrivals
from ppor.ur5.link.dashboard import DashboardClient, DashboardError, ProtectiveStopPolicy
from ppor.ur5.link.faults import (
    SAFETY_NAMES,
    FaultEvent,
    FaultKind,
    LinkConfig,
    LinkError,
    LinkStats,
)
from ppor.ur5.link.packets import (
    PacketError,
    PacketFramer,
    RealtimeState,
    layout_for_version,
    parse_packet,
)
from ppor.ur5.link.rtde import RtdeError, RtdeState
from ppor.ur5.link.rtde_client import RtdeSource
from ppor.ur5.link.urscript import URScriptError, format_movej, format_speedj, format_stopj
from ppor.ur5.link.versions import (
    CB3_PERIOD,
    Version,
    VersionError,
    format_version,
    parse_polyscope_reply,
    stream_period,
)

__all__ = [
    "FaultEvent",
    "FaultKind",
    "LinkConfig",
    "LinkError",
    "LinkStats",
    "UR5Communicator",
]

log = logging.getLogger(__name__)

SAFETY_NORMAL = 1
SAFETY_REDUCED = 2
SAFETY_PROTECTIVE_STOP = 3
HOST_WAIT_RECORD_S = 0.001  # a hold-up by the host this long before reading a state is kept


@dataclass(frozen=True)
class _Command:
    kind: str  # "none", "speedj", "stopj", "movej"
    line: str
    stamp: float


class UR5Communicator:
    """Owns the realtime link in its own thread; see the module docstring for the contract."""

    def __init__(self, config: LinkConfig | None = None) -> None:
        self.config = config or LinkConfig()
        self.stats = LinkStats()
        self._lock = threading.Lock()
        self._state_cv = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._state: RealtimeState | RtdeState | None = None
        # as RTDE or the dashboard reported it (None: configured, or not known yet)
        self.controller_version: tuple[int, ...] | None = None
        self._dashboard_silent = False  # said once: the dashboard could not tell the version
        self._state_seq = 0
        self._state_at = 0.0
        self._cmd = _Command("none", "", 0.0)
        self._movej_sent = False
        self._halt: str | None = None
        self._fatal: FaultEvent | None = None
        self._in_pstop = False
        self._stale = False
        self._connected = False
        self._faults: list[FaultEvent] = []
        self._fault_cursor = 0
        self._closing = threading.Event()
        self._sock: socket.socket | None = None
        self._policy = ProtectiveStopPolicy(
            self.config.unlock_delay, self.config.max_stops, self.config.stop_window
        )
        self._dashboard = DashboardClient(self.config.host, self.config.dashboard_port)
        self._unlock_at: float | None = None
        self._unlock_cv = threading.Condition(threading.Lock())
        self._thread = threading.Thread(target=self._run, name="ur5-communicator", daemon=True)
        self._unlocker = threading.Thread(target=self._unlock_loop, name="ur5-unlock", daemon=True)
        self._last_time: float | None = None
        self._period = stream_period(self.config.version)
        self._last_cmd_t: float | None = None  # controller time of the last tick's command
        # (monotonic time, seconds): each state the thread read after the host held it up
        # that long (over HOST_WAIT_RECORD_S), which is the host's time, not the link's
        self._host_waits: deque[tuple[float, float]] = deque(maxlen=4096)

    # ------------------------------------------------------------------ lifecycle
    def start(self, wait: float | None = 2.0) -> UR5Communicator:
        """Start the thread; with ``wait``, block until the first state or raise LinkError."""
        self._thread.start()
        self._unlocker.start()
        if wait is not None and not self._wait_first_state(wait):
            faults = self.faults()
            why = f": {faults[-1].message}" if faults else ""
            self.close()
            raise LinkError(
                f"no state from the UR controller at {self.config.host}:{self.config.port} "
                f"within {wait} s{why}"
            )
        return self

    def _wait_first_state(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.wait_state(0, 0.05) is not None:
                return True
            if not self._thread.is_alive():  # gave up (reconnect=False): no point waiting
                return False
        return False

    def close(self) -> None:
        """Send a last stopj (if connected) and stop the threads."""
        if self._closing.is_set():
            return
        self._send_line(format_stopj(self.config.fault_stop_a), "stopj")
        self._closing.set()
        with self._unlock_cv:
            self._unlock_cv.notify_all()
        for thread in (self._thread, self._unlocker):
            if thread.is_alive() and thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._dashboard.close()
        with self._state_cv:
            self._state_cv.notify_all()

    def __enter__(self) -> UR5Communicator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ caller side
    def state(self) -> RealtimeState | None:
        """The newest parsed state (None before the first packet)."""
        with self._lock:
            return self._state

    def latest(self) -> tuple[int, RealtimeState | None, float]:
        """(sequence number, newest state, its arrival time in monotonic s)."""
        with self._lock:
            return self._state_seq, self._state, self._state_at

    def wait_state(self, after_seq: int, timeout: float) -> tuple[int, RealtimeState] | None:
        """Block until a state newer than ``after_seq`` arrives; None on timeout or close."""
        deadline = time.monotonic() + timeout
        with self._state_cv:
            while self._state_seq <= after_seq or self._state is None:
                left = deadline - time.monotonic()
                if left <= 0 or self._closing.is_set():
                    return None
                self._state_cv.wait(left)
            return self._state_seq, self._state

    def speedj(self, qd: Sequence[float], a: float = 1.4, t_min: float = 0.008) -> bool:
        """Set the newest velocity action; False (and nothing sent) while halted."""
        try:
            line = self.speedj_line(qd, a, t_min)
        except URScriptError as exc:
            log.error("speedj refused: %s", exc)
            return self._refuse()
        return self._set_command("speedj", line)

    def speedj_line(self, qd: Sequence[float], a: float, t_min: float) -> str:
        """The speedj line, its ``t`` raised to the command period so that it lasts until the
        next command (raises URScriptError on a non-finite value)."""
        return format_speedj(qd, a, max(t_min, self.config.command_period))

    def stopj(self, a: float = 2.0) -> None:
        """Decelerate to rest; always accepted, sent on every tick until another command."""
        self._set_command("stopj", format_stopj(a), force=True)

    def movej(
        self, q: Sequence[float], a: float = 1.4, v: float = 1.05, t: float = 0.0, r: float = 0.0
    ) -> bool:
        """Queue one movej (a reset move); False while halted."""
        try:
            line = format_movej(q, a, v, t, r)
        except URScriptError as exc:
            log.error("movej refused: %s", exc)
            return self._refuse()
        return self._set_command("movej", line)

    @property
    def halted(self) -> str | None:
        """Why motion is refused (None when it is allowed)."""
        with self._lock:
            return self._halt

    @property
    def fatal(self) -> FaultEvent | None:
        """The fatal fault, if one happened: only a person can clear it."""
        with self._lock:
            return self._fatal

    @property
    def connected(self) -> bool:
        with self._lock:
            return self._connected

    @property
    def stream_period(self) -> float:
        """Seconds between the controller's state packets (8 ms until it shows otherwise)."""
        return self._period

    def stale_after(self) -> float:
        """No packet for this long is a stale stream: ``stale_limit`` at 125 Hz, scaled."""
        return self.config.stale_limit * self._period / CB3_PERIOD

    def healthy(self) -> bool:
        """Connected, streaming, in a normal or reduced safety mode, and no fatal fault."""
        with self._lock:
            state = self._state
            return (
                self._fatal is None
                and self._connected
                and not self._stale
                and not self._in_pstop
                and state is not None
                and state.safety_mode in (SAFETY_NORMAL, SAFETY_REDUCED)
                and time.monotonic() - self._state_at < self.stale_after()
            )

    def recover(self, timeout: float = 5.0) -> bool:
        """Wait until the link is healthy, then lift the halt; False on a fatal fault/timeout.

        Call it at an episode reset, after reading the faults that aborted the episode.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._closing.is_set():
            if self.fatal is not None:
                return False
            if self.healthy():
                with self._lock:
                    if self._halt is not None:
                        log.info("ur5 link recovered (was: %s)", self._halt)
                    self._halt = None
                return True
            time.sleep(0.004)
        return False

    def faults(self) -> list[FaultEvent]:
        """Every fault since start, oldest first."""
        with self._lock:
            return list(self._faults)

    def host_waits(self) -> list[tuple[float, float]]:
        """(monotonic time, seconds) of each state the thread read after the host held it up
        that long; the most recent 4096, oldest first.

        Held up is the longer of two kernel records: the thread's wait on a run queue
        (``RunQueueWait``; a SCHED_FIFO thread waits there only for the kernel or a thread
        above it) and how late it woke for a state that arrived while it slept in
        ``select`` (the segment's kernel stamp, ``arrival_time``; an idle virtual CPU halted
        to its hypervisor wakes milliseconds late; when it slept through a state, the first
        of the burst it then read dates the wake-up, by the controller's clock). Neither
        counts the link's own work."""
        with self._lock:
            return list(self._host_waits)

    def pop_faults(self) -> list[FaultEvent]:
        """Faults not returned by an earlier pop_faults call."""
        with self._lock:
            new = self._faults[self._fault_cursor :]
            self._fault_cursor = len(self._faults)
            return new

    def unlock_protective_stop(self) -> str:
        """Ask the dashboard to unlock a protective stop now (manual path)."""
        reply = self._dashboard.unlock_protective_stop()
        self.stats.unlocks += 1
        return reply

    # ------------------------------------------------------------------ internals
    def _refuse(self) -> bool:
        self.stats.refused += 1
        return False

    def _set_command(self, kind: str, line: str, force: bool = False) -> bool:
        with self._lock:
            if not force and (self._halt is not None or self._fatal is not None):
                self.stats.refused += 1
                return False
            self._cmd = _Command(kind, line, time.monotonic())
            if kind == "movej":
                self._movej_sent = False
            return True

    def _send_line(self, line: str, kind: str) -> float | None:
        """Send one line; the monotonic time it left, or None if the link is down."""
        with self._send_lock:
            sock = self._sock
            if sock is None:
                return None
            try:
                sock.sendall(line.encode("ascii"))
            except OSError as exc:
                log.warning("ur5 send failed: %s", exc)
                return None
            sent = time.monotonic()
        if kind == "speedj":
            self.stats.speedj_sent += 1
        elif kind == "stopj":
            self.stats.stopj_sent += 1
        elif kind == "movej":
            self.stats.movej_sent += 1
        return sent

    def _fault(
        self, kind: FaultKind, message: str, detected: float, safety_mode: int | None = None
    ) -> FaultEvent:
        """Stop at once (if the link is up), then record and latch the fault."""
        sent = self._send_line(format_stopj(self.config.fault_stop_a), "stopj")
        event = FaultEvent(kind, message, detected, sent, safety_mode)
        with self._lock:
            self._faults.append(event)
            self._halt = f"{kind.value}: {message}"
            self._cmd = _Command("stopj", format_stopj(self.config.fault_stop_a), detected)
            if kind.fatal and self._fatal is None:
                self._fatal = event
        level = logging.ERROR if kind.fatal else logging.WARNING
        stop = "stopj sent" if sent is not None else "link down, no stopj possible"
        log.log(level, "ur5 fault %s: %s (%s)", kind.value, message, stop)
        return event

    def _tick_line(self, now: float) -> tuple[str, str] | None:
        """The command answering this tick (kind, line), or None to send nothing."""
        with self._lock:
            cmd = self._cmd
            stopped = self._fatal is not None or self._in_pstop or self._halt is not None
            if stopped:
                return "stopj", format_stopj(self.config.fault_stop_a)
            if cmd.kind == "speedj":
                if now - cmd.stamp > self.config.speedj_timeout:
                    return "stopj", format_stopj(self.config.timeout_stop_a)
                return "speedj", cmd.line
            if cmd.kind == "stopj":
                return "stopj", cmd.line
            if cmd.kind == "movej" and not self._movej_sent:
                self._movej_sent = True
                return "movej", cmd.line
            return None

    def _run(self) -> None:
        self._waits = RunQueueWait()  # this thread's; one pread per burst of states
        try:
            self._connect_and_serve()
        finally:
            self._waits.close()

    def _connect_and_serve(self) -> None:
        delay = self.config.reconnect_delay
        outage_reported = False
        while not self._closing.is_set():
            self._ask_version()
            try:
                sock = socket.create_connection(
                    (self.config.host, self.config.port), timeout=self.config.connect_timeout
                )
            except OSError as exc:
                if not outage_reported:
                    self._fault(
                        FaultKind.CONNECT_FAILED,
                        f"cannot connect to {self.config.host}:{self.config.port}: {exc}",
                        time.monotonic(),
                    )
                    outage_reported = True
                if not self.config.reconnect:
                    break
                self._closing.wait(delay)
                delay = min(1.0, delay * 2)
                continue
            outage_reported = False
            delay = self.config.reconnect_delay
            try:
                self._serve(sock)
            except Exception as exc:  # a bug here must still end in a stop, never a crash
                log.exception("ur5 communicator thread error")
                self._fault(FaultKind.DISCONNECTED, f"internal error: {exc!r}", time.monotonic())
            finally:
                with self._send_lock:
                    self._sock = None
                close_after_last_command(sock)
                with self._lock:
                    self._connected = False
            if not self.config.reconnect:
                break
            self._closing.wait(delay)

    def _serve(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(0.5)
        with self._send_lock:
            self._sock = sock
        self.stats.connects += 1
        with self._lock:
            self._connected = True
            halted = self._halt is not None
        if halted:  # coming back from a fault: the first thing the controller hears is a stop
            self._send_line(format_stopj(self.config.fault_stop_a), "stopj")
        source = self._open_rtde()
        if source is False:
            return
        try:
            self._stream(sock, source)
        finally:
            if isinstance(source, RtdeSource):
                source.close()

    def _ask_version(self) -> None:
        """Ask the dashboard which software the controller runs, for the realtime layout.

        Asked before 30003 is opened, so the stream does not pile up while the dashboard
        answers; not asked when ``firmware`` is configured (it overrides) or RTDE alone
        carries the states (it says the version itself), and only until one answer came."""
        cfg = self.config
        if cfg.version is not None or cfg.state == "rtde" or self.controller_version is not None:
            return
        try:
            version = parse_polyscope_reply(self._dashboard.polyscope_version())
            layout = layout_for_version(version)  # PacketError before 3.0
        except (DashboardError, VersionError, PacketError) as exc:
            if not self._dashboard_silent:
                self._dashboard_silent = True
                log.warning("ur5: %s; the first realtime packet's size decides the layout", exc)
            return
        self.controller_version = version
        self._period = stream_period(version)
        log.info(
            "ur5 dashboard: software %s (PolyscopeVersion), %s",
            format_version(version),
            "no settled layout" if layout is None else f"{layout.size}-byte realtime packets",
        )

    def _framer(self) -> PacketFramer:
        """The realtime framer, expecting the configured firmware's size, else the size of
        the version the dashboard reported (None: the first packet decides)."""
        cfg = self.config
        if cfg.version is not None or self.controller_version is None:
            return PacketFramer(cfg.expected_size(), cfg.firmware_label())
        version: Version = self.controller_version
        layout = layout_for_version(version)
        return PacketFramer(
            None if layout is None else layout.size,
            format_version(version),
            reported_by="the dashboard (PolyscopeVersion)",
        )

    def _open_rtde(self) -> RtdeSource | None | bool:
        """The RTDE source the configuration asks for; None: read the realtime stream;
        False: RTDE was required and failed (the fault is recorded)."""
        cfg = self.config
        if cfg.state == "realtime":
            return None
        try:
            source = RtdeSource.open(cfg.host, cfg.rtde_port, cfg.connect_timeout)
        except (OSError, RtdeError, PacketError) as exc:
            if cfg.state == "auto" and isinstance(exc, ConnectionRefusedError):
                log.info(
                    "ur5: no RTDE at %s:%d (%s); reading the realtime stream",
                    cfg.host,
                    cfg.rtde_port,
                    exc,
                )
                return None
            self._fault(
                FaultKind.DISCONNECTED,
                f"RTDE at {cfg.host}:{cfg.rtde_port}: {exc}",
                time.monotonic(),
            )
            return False
        wanted = cfg.version
        if wanted is not None and wanted[:2] != source.version[:2]:
            source.close()
            self._fault(
                FaultKind.MALFORMED_PACKET,
                f"the controller runs software {format_version(source.version)}, but firmware "
                f"{cfg.firmware_label()} was configured",
                time.monotonic(),
            )
            return False
        self._period = stream_period(source.version)
        self.controller_version = source.version
        log.info(
            "ur5 RTDE: software %s, protocol %d, %.0f Hz",
            format_version(source.version),
            source.protocol,
            1.0 / self._period,
        )
        return source

    def _stream(self, sock: socket.socket, source: RtdeSource | None) -> None:
        """Read states (from RTDE, or the realtime stream) and answer each control tick on
        the realtime socket; with RTDE the realtime stream is read and dropped."""
        framer = self._framer()
        state_sock = sock if source is None else source.sock
        socks = [state_sock] if source is None else [state_sock, sock]
        what = "state packet" if source is None else "RTDE data package"
        last_rx = time.monotonic()
        self._last_time = None
        self._last_cmd_t = None
        with self._lock:
            self._stale = False
        self._waits.lap()  # from this stream's start
        stamp_arrivals(state_sock)  # to tell a late wake-up from the state's arrival
        while not self._closing.is_set():
            now = time.monotonic()
            limit = self.config.reconnect_after if self._stale else self.stale_after()
            wait = max(0.0, min(0.05, last_rx + limit - now))
            entered = time.monotonic()
            readable, _, _ = select.select(socks, [], [], wait)
            now = time.monotonic()
            if not readable:
                if now - last_rx >= limit:
                    if not self._stale:
                        with self._lock:
                            self._stale = True
                        self._fault(
                            FaultKind.STALE_STREAM,
                            f"no {what} for {now - last_rx:.3f} s "
                            f"(limit {self.stale_after():.3f} s)",
                            now,
                        )
                    else:
                        self._fault(
                            FaultKind.DISCONNECTED,
                            f"stream silent for {now - last_rx:.3f} s; reconnecting",
                            now,
                        )
                        return
                continue
            states: list[RealtimeState | RtdeState] = []
            arrived = now
            for ready in readable:
                name = "RTDE" if ready is not sock else "realtime"
                try:
                    if ready is state_sock:
                        data, ancdata, _, _ = ready.recvmsg(65536, STAMP_SPACE)
                        arrived = arrival_time(ancdata, now)
                    else:
                        data = ready.recv(65536)
                except (TimeoutError, BlockingIOError):
                    continue
                except OSError as exc:
                    self._fault(
                        FaultKind.DISCONNECTED, f"{name} connection lost: {exc}", time.monotonic()
                    )
                    return
                if not data:
                    # The peer closed; the stop attempt will find no socket if it was 30003.
                    if ready is sock:
                        with self._send_lock:
                            self._sock = None
                    self._fault(
                        FaultKind.DISCONNECTED, f"controller closed the {name} connection", now
                    )
                    return
                if ready is not state_sock:
                    continue  # the realtime stream, while RTDE carries the states
                try:
                    if source is None:
                        states += [parse_packet(p) for p in framer.feed(data)]
                    else:
                        states += source.feed(data)
                    for state in states:
                        self._check_time(state)
                except (PacketError, RtdeError) as exc:
                    self._fault(
                        FaultKind.MALFORMED_PACKET, f"{exc}; reconnecting", time.monotonic()
                    )
                    return
            if not states:
                continue
            last_rx = now
            # held off by the host: woken late for a state that had arrived while it waited
            # in select, or runnable but kept off a CPU, whichever is longer. The kernel
            # stamps the newest segment of a read; a burst's first state arrived earlier by
            # the controller's own clock (a wake-up slept through is a burst of two)
            first = arrived - (states[-1].time - states[0].time)
            held = max(now - max(first, entered), self._waits.lap())
            if held > HOST_WAIT_RECORD_S:
                with self._lock:
                    self._host_waits.append((now, held))
            if self._stale:
                with self._lock:
                    self._stale = False
                log.info("ur5 state stream resumed")
            newest = states[-1]
            self.stats.packets += len(states)
            self.stats.packet_size = newest.message_size
            self.stats.stream_period = self._period
            with self._state_cv:
                self._state = newest
                self._state_seq += len(states)
                self._state_at = now
                self._state_cv.notify_all()
            self._check_safety(newest, now)
            if not self._answer(newest.time, now):
                return

    def _answer(self, controller_time: float, now: float) -> bool:
        """Send this tick's command if one is due; False when the send failed (link down).

        Called for every burst of packets, so the hooks see every state; a command leaves
        once per ``command_period`` of controller time (a movej at once)."""
        last = self._last_cmd_t
        due = last is None or (
            controller_time - last >= self.config.command_period - 0.5 * self._period - 1e-6
        )
        answer = self._tick_line(now)
        if answer is None or not (due or answer[0] == "movej"):
            return True
        if answer[0] != "movej":
            self._last_cmd_t = controller_time
        if self._send_line(answer[1], answer[0]) is None:
            with self._send_lock:
                self._sock = None
            self._fault(FaultKind.DISCONNECTED, "sending a command failed", time.monotonic())
            return False
        return True

    def _check_time(self, state: RealtimeState | RtdeState) -> None:
        last = self._last_time
        if last is not None:
            if not (last <= state.time < last + 60.0):
                raise PacketError(f"controller time jumped from {last} to {state.time}")
            step = state.time - last
            if 0.0005 < step < 0.75 * self._period:  # a faster stream than assumed
                self._period = round(step, 4)
        self._last_time = state.time

    def _check_safety(self, state: RealtimeState | RtdeState, now: float) -> None:
        mode = state.safety_mode
        if mode in (SAFETY_NORMAL, SAFETY_REDUCED):
            if self._in_pstop:
                with self._lock:
                    self._in_pstop = False
                log.info("ur5 protective stop cleared")
            return
        name = SAFETY_NAMES.get(mode, f"mode {mode}")
        if mode == SAFETY_PROTECTIVE_STOP:
            if self._in_pstop:
                return
            with self._lock:
                self._in_pstop = True
            if not self._policy.record_stop(now):
                self._fault(
                    FaultKind.PROTECTIVE_STOP_LIMIT,
                    f"more than {self._policy.max_stops} protective stops within "
                    f"{self._policy.window_s:.0f} s; giving up, inspect the robot",
                    now,
                    mode,
                )
                return
            self._fault(
                FaultKind.PROTECTIVE_STOP, "controller reports a protective stop", now, mode
            )
            if self.config.auto_unlock:
                with self._unlock_cv:
                    self._unlock_at = now + self._policy.unlock_delay_s
                    self._unlock_cv.notify_all()
            return
        if self.fatal is None:
            self._fault(
                FaultKind.FATAL_SAFETY, f"safety mode {mode} ({name}); stop and close", now, mode
            )

    def _unlock_loop(self) -> None:
        """Unlock protective stops off the real-time thread (dashboard I/O may block)."""
        while not self._closing.is_set():
            with self._unlock_cv:
                while self._unlock_at is None and not self._closing.is_set():
                    self._unlock_cv.wait(0.5)
                due = self._unlock_at
            if due is None or self._closing.is_set():
                continue
            if self._closing.wait(max(0.0, due - time.monotonic())):
                return
            with self._unlock_cv:
                self._unlock_at = None
            if self.fatal is not None:
                continue
            try:
                error = self._unlock_once()
            except Exception as exc:  # the unlocker must survive anything and say so
                log.exception("ur5 unlock thread error")
                error = f"internal error while unlocking: {exc!r}"
            if error is not None:
                with self._lock:
                    self._faults.append(
                        FaultEvent(FaultKind.UNLOCK_FAILED, error, time.monotonic(), None, 3)
                    )
                log.error("ur5 unlock failed: %s", error)

    def _unlock_once(self) -> str | None:
        """Unlock through the dashboard, up to 3 tries; None on success, else why not."""
        error: str | None = None
        for _attempt in range(3):
            try:
                self._dashboard.close_safety_popup()
                reply = self._dashboard.unlock_protective_stop()
            except DashboardError as exc:
                return str(exc)
            self.stats.unlocks += 1
            log.info("ur5 dashboard: %s", reply)
            if self._wait_unlocked(1.0):
                return None
            error = f"still in protective stop after unlock ({reply!r})"
        return error

    def _wait_unlocked(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._closing.is_set():
            with self._lock:
                if not self._in_pstop:
                    return True
            time.sleep(0.01)
        return False


def close_after_last_command(sock: socket.socket, drain_s: float = 0.1) -> None:
    """Close so that the controller still reads the last command (a stopj, after a fault).

    A plain close with unread input (the controller streams state at 125 Hz) sends a TCP
    reset, and a reset lets the peer discard what it has not read yet. So: FIN after the
    last command, read until the peer closes or ``drain_s`` passes, then close.
    """
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_WR)
        deadline = time.monotonic() + drain_s
        while (left := deadline - time.monotonic()) > 0:
            readable, _, _ = select.select([sock], [], [], left)
            if not readable or not sock.recv(65536):
                break
    with contextlib.suppress(OSError):
        sock.close()
