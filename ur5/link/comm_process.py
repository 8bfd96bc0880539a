"""The communicator in its own process, so that nothing in the actor can delay a command.

:class:`ProcessCommunicator` has the public methods of
:class:`~ppor.ur5.link.communicator.UR5Communicator` and runs an unchanged
``UR5Communicator`` (socket, framing, faults, unlocker) in a child process started with
``spawn``, at SCHED_FIFO priority where the host allows it. The actor's policy, Zenoh
decoding and rollout encoding then share no GIL and no scheduler slot with the 125 Hz link.

Per tick nothing but shared memory is used, and neither side ever waits for the other. One
named block (:class:`LinkBlock`) holds three :class:`~ppor.ipc.seqlock.SeqlockRecord`:

- *state* (link -> actor): the newest packet's fields that the arm and the reacher read,
  with the packet count and arrival time. After each write the link writes a byte to a
  non-blocking pipe, so :meth:`ProcessCommunicator.wait_state` sleeps in ``select``
  instead of polling; a full pipe is skipped, never waited on.
- *motion* (actor -> link): the newest speedj or stopj (qd, a, t_min), its order number
  and the actor's ``time.monotonic()`` when it was set. The link answers each packet with
  it, and with ``stopj`` once it is older than ``speedj_timeout`` (the one monotonic clock
  of the host is shared by both processes).
- *status* (link -> actor), refreshed every 20 ms and at once on a fault: fault count,
  halt and fatal latches, connection flags, :class:`LinkStats` counters, and the record
  of the actor's death, if it came.

Rare requests (movej, recover, unlocking a protective stop, fetching new faults, close) go
over a pipe and are answered by a thread of the link process. Speedj, stopj and movej share
one order number, so the newest command wins whichever way it travelled.

The link keeps every safety of the thread version and adds one: when the actor process
dies, the link notices at the first packet after the death (on every packet it reads the
actor's ``/proc/<pid>/stat``: a queued SIGKILL or an exit in progress shows there at once,
while the request pipe reaches end-of-file only after the kernel has freed the dead
process's memory; the pipe and the parent pid are watched too), sends stopj at once, from
then on sends nothing but stopj until the arm is at rest (at most ``LOST_SETTLE_S``), and
closes. An actor that is alive but stalled (blocked, stopped, swapping) is the speedj
timeout's case: stopj, and the link stays up for when it resumes.
Seen from the actor, a link process that exited is a fatal fault (nothing would drive the
arm any more): ``fatal`` names it, and :class:`~ppor.ur5.link.arm.LinkArm` raises LinkFatal.
"""

from __future__ import annotations

import contextlib
import logging
import logging.handlers
import multiprocessing
import os
import queue
import resource
import select
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ppor.clock import REALTIME_SWITCH_INTERVAL_S, freeze_heap, set_realtime_priority
from ppor.ipc.seqlock import SeqlockRecord
from ppor.ipc.spawn import bare_main
from ppor.ur5.link.communicator import UR5Communicator, _Command
from ppor.ur5.link.faults import FaultEvent, FaultKind, LinkConfig, LinkError, LinkStats
from ppor.ur5.link.urscript import URScriptError, check_speedj, format_movej, format_stopj
from ppor.ur5.link.versions import CB3_PERIOD

__all__ = [
    "KILLED",
    "LINK_PRIORITY",
    "LOST_SETTLE_S",
    "ORPHANED",
    "PIPE_CLOSED",
    "LinkBlock",
    "ProcessWatch",
    "LinkState",
    "ProcessCommunicator",
]

log = logging.getLogger(__name__)

LINK_PRIORITY = 11  # one above the actor's RT loop (10): a tick preempts a policy step
LOST_SETTLE_S = 0.5  # after the actor dies: stopj on every tick until at rest, this long at most
SPAWN_S = 20.0  # time allowed for the interpreter to start, on top of the wait for a state
CALL_S = 5.0  # answer time allowed for a request (recover and unlock get their own)
STATUS_PERIOD_S = 0.02  # the link's main thread refreshes the status this often
SPEEDJ, STOPJ = 1.0, 2.0
PIPE_CLOSED, KILLED, ORPHANED = 1, 2, 3
LOST_REASONS = {
    PIPE_CLOSED: "its request pipe closed",
    KILLED: "it is being killed or is exiting",
    ORPHANED: "the link's parent pid changed",
}


class _Layout:
    """Names of a record's float64 fields -> an index (a scalar) or a slice (a vector)."""

    def __init__(self, *fields: tuple[str, int]) -> None:
        self.at: dict[str, Any] = {}
        n = 0
        for name, count in fields:
            self.at[name] = n if count == 1 else slice(n, n + count)
            n += count
        self.n = n

    def as_dict(self, values: NDArray[np.float64]) -> dict[str, Any]:
        return {name: values[ix] for name, ix in self.at.items()}


_VECTORS = (
    "q_actual",
    "qd_actual",
    "q_target",
    "qd_target",
    "qdd_target",
    "tool_vector_actual",
    "tool_vector_target",
)
STATE = _Layout(
    ("seq", 1),
    ("at", 1),
    ("message_size", 1),
    ("time", 1),
    *((name, 6) for name in _VECTORS),
    ("robot_mode", 1),
    ("safety_mode", 1),
)
MOTION = _Layout(("order", 1), ("kind", 1), ("qd", 6), ("a", 1), ("t_min", 1), ("stamp", 1))
_COUNTERS = ("connects", "packets", "speedj_sent", "stopj_sent", "movej_sent", "refused")
STATUS = _Layout(
    *((name, 1) for name in ("faults", "halted", "fatal", "connected", "stale", "in_pstop")),
    *((name, 1) for name in (*_COUNTERS, "unlocks", "packet_size", "stream_period")),
    *((name, 1) for name in ("alive_at", "alive_tick", "lost_at", "lost_tick", "lost_stopj_at")),
    ("lost_reason", 1),
    ("closed", 1),
)


@dataclass(frozen=True)
class LinkState:
    """The fields of a realtime packet that the arm and the reacher read (read-only arrays,
    the same names as :class:`~ppor.ur5.link.packets.RealtimeState`)."""

    message_size: int
    time: float
    q_actual: NDArray[np.float64]
    qd_actual: NDArray[np.float64]
    q_target: NDArray[np.float64]
    qd_target: NDArray[np.float64]
    qdd_target: NDArray[np.float64]
    tool_vector_actual: NDArray[np.float64]
    tool_vector_target: NDArray[np.float64]
    robot_mode: int
    safety_mode: int


def _to_state(v: NDArray[np.float64]) -> LinkState:
    at = STATE.at
    vectors = {}
    for name in _VECTORS:
        vector = v[at[name]]  # a view of the record's private copy
        vector.setflags(write=False)
        vectors[name] = vector
    return LinkState(
        message_size=int(v[at["message_size"]]),
        time=float(v[at["time"]]),
        robot_mode=int(v[at["robot_mode"]]),
        safety_mode=int(v[at["safety_mode"]]),
        **vectors,
    )


class LinkBlock:
    """The named shared-memory block of one link: a header and the three records."""

    MAGIC = 0x31_6B_6E_6C_72_6F_70_70  # b"pporlnk1", little-endian
    _HEADER = 16  # magic, words after it

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self.shm = shm
        self.owner = owner
        head = np.frombuffer(shm.buf, np.uint64, 2)
        words = self._words()
        if owner:
            head[:] = (self.MAGIC, words)
        elif int(head[0]) != self.MAGIC or int(head[1]) != words:
            raise LinkError(f"shared memory {shm.name!r} is not a ur5 link block of this version")
        offset = self._HEADER
        records = []
        for layout in (STATE, MOTION, STATUS):
            records.append(SeqlockRecord(shm.buf, offset, layout.n))
            offset += SeqlockRecord.nbytes(layout.n)
        self.state, self.motion, self.status = records

    @classmethod
    def _words(cls) -> int:
        return sum(SeqlockRecord.words(layout.n) for layout in (STATE, MOTION, STATUS))

    @classmethod
    def create(cls) -> LinkBlock:
        size = cls._HEADER + 8 * cls._words()
        return cls(shared_memory.SharedMemory(create=True, size=size), owner=True)

    @classmethod
    def attach(cls, name: str) -> LinkBlock:
        """Map an existing block (the link process does; so can a test or a tool)."""
        return cls(shared_memory.SharedMemory(name=name), owner=False)

    @property
    def name(self) -> str:
        return self.shm.name

    def read_status(self) -> dict[str, float] | None:
        """The newest status record by field name (None before the first)."""
        got = self.status.read()
        return None if got is None else {k: float(v) for k, v in STATUS.as_dict(got[1]).items()}

    def close(self) -> None:
        """Unmap; the owner also removes the name."""
        self.state = self.motion = self.status = None  # type: ignore[assignment]
        with contextlib.suppress(BufferError, OSError):
            self.shm.close()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


# ---------------------------------------------------------------------------- link process
class _Stop:
    """Why the link process stops; the SIGTERM handler only sets a flag (no locks)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reason: str | None = None
        self.rid: int | None = None
        self.signalled = False

    def set(self, reason: str, rid: int | None = None) -> None:
        if self.reason is None:
            self.reason, self.rid = reason, rid
        self.event.set()

    def wait(self, timeout: float) -> bool:
        if self.signalled:
            self.set("terminated")
        return self.event.wait(timeout)


class ProcessWatch:
    """Is a process dying? Its ``/proc/<pid>/stat`` says so the moment a SIGKILL is queued
    or it starts to exit. A pipe from it says so only once the kernel has torn down its
    memory and closed its files: 12-30 ms later for a 250 MB actor (torch), more than a
    tick. One ``pread`` of a file kept open, about 6 us. A stopped process is not dying."""

    _PF_EXITING = 0x4
    _SIGKILL = 1 << (signal.SIGKILL - 1)

    def __init__(self, pid: int) -> None:
        self.pid = pid
        try:
            self._fd: int | None = os.open(f"/proc/{pid}/stat", os.O_RDONLY)
        except OSError:  # no procfs: the pipe and the parent pid still tell, later
            self._fd = None

    def dying(self) -> bool:
        if self._fd is None:
            return False
        try:
            fields = os.pread(self._fd, 1024, 0).rpartition(b")")[2].split()
        except OSError:  # reaped already
            return True
        if len(fields) < 29:
            return True
        state, flags, pending = fields[0], int(fields[6]), int(fields[28])
        return state in (b"Z", b"X") or bool(flags & self._PF_EXITING or pending & self._SIGKILL)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class _ParentWatch(ProcessWatch):
    """The actor is the link's parent: it is gone once it dies or once it is not our parent."""

    def reason(self) -> int:
        """0 while the actor lives, else why not (KILLED or ORPHANED)."""
        if os.getppid() != self.pid:
            return ORPHANED
        return KILLED if self.dying() else 0


class _ChildCommunicator(UR5Communicator):
    """The thread communicator, fed from and publishing to the shared block.

    It hooks three points of its base class (the tick answer, the fault latch and the send)
    and touches the base's command and halt fields under the base's lock.
    """

    def __init__(
        self, config: LinkConfig, block: LinkBlock, bell: int, parent_pid: int, stop: _Stop
    ) -> None:
        super().__init__(config)
        self._send_lock = threading.RLock()  # held across "is the actor gone?" and the send
        self._block = block
        self._bell = bell
        # Spawned by the actor, so it is our parent; if not, only the pipe can tell.
        self.watch = _ParentWatch(parent_pid) if os.getppid() == parent_pid else None
        self._stop = stop
        self._status_lock = threading.Lock()
        self._order_lock = threading.Lock()
        self._applied = 0  # order number of the newest command taken
        self._motion_seen = 0
        self._state_values = np.zeros(STATE.n)
        self._status_values = np.zeros(STATUS.n)
        self._ticks = 0  # packets (or bursts of them) answered
        self._alive: tuple[float, int] = (time.monotonic(), 0)  # last seen alive: when, tick
        self._lost: tuple[int, float, int, float | None] | None = None
        self.closed = False

    # ---- hooks into UR5Communicator
    def _tick_line(self, now: float) -> tuple[str, str] | None:
        self._ticks += 1
        if self.watch is not None and self._lost is None:
            why = self.watch.reason()
            if why:
                self.actor_lost(why, now)
            else:
                self._alive = (now, self._ticks)
        # no status here: the main thread publishes it every STATUS_PERIOD_S, ticks or not,
        # and a fault publishes it at once (_fault)
        self._publish_state()
        self._take_motion()
        return super()._tick_line(now)

    def _fault(
        self, kind: FaultKind, message: str, detected: float, safety_mode: int | None = None
    ) -> FaultEvent:
        event = super()._fault(kind, message, detected, safety_mode)
        self.publish_status()
        return event

    def _send_line(self, line: str, kind: str) -> float | None:
        with self._send_lock:
            if self._lost is not None and kind != "stopj":
                line, kind = format_stopj(self.config.fault_stop_a), "stopj"
            return super()._send_line(line, kind)

    # ---- shared memory
    def _publish_state(self) -> None:
        state = self._state
        if state is None:
            return
        v, at = self._state_values, STATE.at
        v[at["seq"]] = self._state_seq
        v[at["at"]] = self._state_at
        v[at["message_size"]] = state.message_size
        v[at["time"]] = state.time
        for name in _VECTORS:
            v[at[name]] = getattr(state, name)
        v[at["robot_mode"]] = state.robot_mode
        v[at["safety_mode"]] = state.safety_mode
        self._block.state.write(v)
        with contextlib.suppress(OSError):  # a full doorbell is already ringing
            os.write(self._bell, b"\0")

    def publish_status(self) -> None:
        with self._status_lock:
            v, at = self._status_values, STATUS.at
            with self._lock:
                v[at["faults"]] = len(self._faults)
                v[at["halted"]] = self._halt is not None
                v[at["fatal"]] = self._fatal is not None
                v[at["connected"]] = self._connected
                v[at["stale"]] = self._stale
                v[at["in_pstop"]] = self._in_pstop
            stats = self.stats
            for name in (*_COUNTERS, "unlocks"):
                v[at[name]] = getattr(stats, name)
            v[at["packet_size"]] = stats.packet_size or 0
            v[at["stream_period"]] = self._period
            v[at["alive_at"]], v[at["alive_tick"]] = self._alive
            if self._lost is not None:
                reason, lost_at, lost_tick, stop_at = self._lost
                v[at["lost_reason"]], v[at["lost_at"]] = reason, lost_at
                v[at["lost_tick"]] = lost_tick
                v[at["lost_stopj_at"]] = -1.0 if stop_at is None else stop_at
            v[at["closed"]] = self.closed
            self._block.status.write(v)

    def _take_motion(self) -> None:
        record = self._block.motion
        if record.newest == self._motion_seen:
            return
        got = record.read()
        if got is None:
            return
        self._motion_seen, v = got
        at = MOTION.at
        with self._order_lock:
            order = int(v[at["order"]])
            if order <= self._applied:
                return
            self._applied = order
            stamp = float(v[at["stamp"]])
            if v[at["kind"]] == STOPJ:
                with self._lock:
                    self._cmd = _Command("stopj", format_stopj(float(v[at["a"]])), stamp)
                return
            try:
                line = self.speedj_line(v[at["qd"]], float(v[at["a"]]), float(v[at["t_min"]]))
            except URScriptError as exc:
                log.error("speedj refused: %s", exc)
                self.stats.refused += 1
                return
            with self._lock:
                if self._halt is not None or self._fatal is not None:
                    self.stats.refused += 1
                    return
                self._cmd = _Command("speedj", line, stamp)

    # ---- requests
    def movej_ordered(self, order: int, q: Sequence[float], *args: float) -> bool:
        """movej, unless a newer command already arrived through shared memory."""
        with self._order_lock:
            if order <= self._applied:
                return True  # replaced before it was sent, as in the thread version
            self._applied = order
            return self.movej(q, *args)

    def actor_lost(self, reason: int, now: float) -> None:
        """The actor is gone: stopj now; nothing but stopj leaves after it; then close."""
        stop = format_stopj(self.config.fault_stop_a)
        with self._send_lock:
            if self._lost is not None:
                return
            self._lost = (reason, now, self._ticks, None)
            sent = super()._send_line(stop, "stopj")
            self._lost = (reason, now, self._ticks, sent)
        with self._lock:
            self._halt = f"the actor process is gone ({LOST_REASONS[reason]})"
            self._cmd = _Command("stopj", stop, now)
        self.publish_status()
        message = (
            f"ur5 link: the actor process is gone ({LOST_REASONS[reason]}); "
            f"{'stopj sent' if sent is not None else 'link down, no stopj possible'}, closing"
        )
        log.error(message)
        print(message, file=sys.stderr, flush=True)  # nobody may be left to read the log
        self._stop.set("lost")

    def settle(self, limit: float) -> None:
        """Keep answering stopj until the arm is at rest (or ``limit`` s, or the link is down)."""
        deadline = time.monotonic() + limit
        while time.monotonic() < deadline and self.connected:
            state = self._state
            if state is not None and float(np.abs(state.qd_actual).max()) < 1e-3:
                return
            time.sleep(0.008)


def _answer(comm: _ChildCommunicator, op: str, args: tuple[Any, ...]) -> Any:
    if op == "sync":
        (start,) = args
        with comm._lock:
            return comm._faults[start:], comm._halt, comm._fatal
    if op == "movej":
        return comm.movej_ordered(*args)
    if op == "recover":
        ok = comm.recover(*args)
        comm.publish_status()
        return ok
    if op == "unlock":
        return comm.unlock_protective_stop()
    if op == "host_waits":
        return comm.host_waits()
    raise LinkError(f"unknown request {op!r} to the ur5 link process")


def _serve_requests(comm: _ChildCommunicator, conn: Connection, stop: _Stop) -> None:
    """Answer the actor's requests; its end of the pipe closing means the actor is gone."""
    while True:
        try:
            rid, op, args = conn.recv()
        except (EOFError, OSError):
            comm.actor_lost(PIPE_CLOSED, time.monotonic())
            return
        if op == "close":
            stop.set("close", rid)
            return
        try:
            reply: tuple[int, bool, Any] = (rid, True, _answer(comm, op, args))
        except Exception as exc:  # the actor raises it; the link goes on
            reply = (rid, False, exc)
        try:
            try:
                conn.send(reply)
            except (TypeError, AttributeError, ValueError):  # an exception that will not pickle
                conn.send((rid, False, LinkError(str(reply[2]))))
        except OSError:
            comm.actor_lost(PIPE_CLOSED, time.monotonic())
            return


def _send_logs(records: queue.SimpleQueue[logging.LogRecord | None], conn: Connection) -> None:
    """Ship log records to the actor off the link's threads (a full pipe blocks only this)."""
    while (record := records.get()) is not None:
        try:
            conn.send(record)
        except OSError:  # the actor is gone
            return


def _realtime(priority: int) -> str:
    """SCHED_FIFO at ``priority``, or at the host's rtprio limit if that is lower."""
    said = set_realtime_priority(priority)
    if priority > 0 and hasattr(os, "sched_getscheduler"):
        limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
        if os.sched_getscheduler(0) != os.SCHED_FIFO and 0 < limit < priority:
            said = set_realtime_priority(int(limit))
    return said.replace("RT loop at ", "")


def _link_main(
    config: LinkConfig,
    block_name: str,
    conn: Connection,
    bell: Connection,
    logs: Connection,
    parent_pid: int,
    priority: int,
    wait: float | None,
) -> None:
    """The link process: start the communicator, publish, answer, stop when told or orphaned."""
    stop = _Stop()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the actor's to handle, not ours

    def on_term(*_: object) -> None:
        stop.signalled = True

    signal.signal(signal.SIGTERM, on_term)
    # First, so that every thread inherits it: a thread of lower priority holding the GIL
    # would hold up the tick thread whenever the scheduler preempts it.
    said = _realtime(priority)
    records: queue.SimpleQueue[logging.LogRecord | None] = queue.SimpleQueue()
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(records)]
    root.setLevel(logging.INFO)
    shipper = threading.Thread(target=_send_logs, args=(records, logs), name="ur5-link-log")
    shipper.daemon = True
    shipper.start()
    sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    block = LinkBlock.attach(block_name)
    os.set_blocking(bell.fileno(), False)
    comm = _ChildCommunicator(config, block, bell.fileno(), parent_pid, stop)
    try:
        comm.start(wait=wait)
    except LinkError as exc:
        conn.send(("failed", str(exc), comm.faults()))
        # unmapped here, not by the garbage collector at exit, which would find the
        # records' views still exported and print a BufferError traceback on stderr
        block.close()
        records.put(None)
        shipper.join(1.0)
        return
    freeze_heap()  # the tick thread runs from here on
    if wait is not None:  # the first state is in; ready once the actor can read it too
        deadline = time.monotonic() + wait
        while block.state.newest == 0 and time.monotonic() < deadline:
            time.sleep(0.001)
    comm.publish_status()
    conn.send(("ready", os.getpid(), said))
    threading.Thread(
        target=_serve_requests, args=(comm, conn, stop), name="ur5-link-requests", daemon=True
    ).start()
    while not stop.wait(STATUS_PERIOD_S):
        why = comm.watch.reason() if comm.watch is not None else 0
        if why:
            comm.actor_lost(why, time.monotonic())
        comm.publish_status()
    if stop.reason == "lost":
        comm.settle(LOST_SETTLE_S)
    comm.close()
    comm.closed = True
    comm.publish_status()
    if stop.reason == "close":
        with contextlib.suppress(OSError):
            conn.send((stop.rid, True, None))
    block.close()
    records.put(None)
    shipper.join(1.0)


# ---------------------------------------------------------------------------- actor side
def _forward_logs(logs: Connection, stop: threading.Event) -> None:
    """Log the link process's records here, under their own logger names."""
    while not stop.is_set():
        try:
            if not logs.poll(0.25):
                continue
            record = logs.recv()
        except (EOFError, OSError):
            return
        logger = logging.getLogger(record.name)
        if logger.isEnabledFor(record.levelno):
            logger.handle(record)


class ProcessCommunicator:
    """:class:`UR5Communicator`'s interface, served by a link process; see the module
    docstring. States are :class:`LinkState` (the fields LinkArm and the reacher read)."""

    def __init__(
        self, config: LinkConfig | None = None, *, rt_priority: int = LINK_PRIORITY
    ) -> None:
        self.config = config or LinkConfig()
        self.rt_priority = rt_priority
        self.pid: int | None = None
        self.priority = ""  # what the link process said about its scheduling
        self._ctx = multiprocessing.get_context("spawn")
        self._block: LinkBlock | None = None
        self._proc: Any = None
        self._conn: Connection | None = None
        self._bell: Connection | None = None
        self._logs: Connection | None = None
        self._log_stop = threading.Event()
        self._rpc_lock = threading.Lock()
        self._motion_lock = threading.Lock()
        self._rid = 0
        self._order = 0
        self._motion_values = np.zeros(MOTION.n)
        # (record number, what it holds), replaced whole so that threads may share them
        self._state_record: tuple[int, tuple[int, LinkState | None, float]] = (0, (0, None, 0.0))
        self._status_record: tuple[int, NDArray[np.float64]] = (0, np.zeros(STATUS.n))
        self._faults: list[FaultEvent] = []
        self._child_faults = 0
        self._fault_cursor = 0
        self._synced: tuple[float, float, float] | None = None
        self._halt_text: str | None = None
        self._fatal_event: FaultEvent | None = None
        self._gone: FaultEvent | None = None
        self._refused = 0
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    def start(self, wait: float | None = 2.0) -> ProcessCommunicator:
        """Start the link process; with ``wait``, block until its first state or raise."""
        self._block = LinkBlock.create()
        conn, child_conn = self._ctx.Pipe()
        self._bell, bell = self._ctx.Pipe(duplex=False)
        self._logs, logs = self._ctx.Pipe(duplex=False)
        self._conn = conn
        args = (self.config, self._block.name, child_conn, bell, logs, os.getpid())
        self._proc = self._ctx.Process(
            target=_link_main,
            args=(*args, self.rt_priority, wait),
            name="ur5-link",
            daemon=True,  # terminated (SIGTERM: stopj, close) if this process exits unclosed
        )
        try:
            with bare_main():
                self._proc.start()
        except OSError as exc:
            self._proc = None
            self._shutdown()
            raise LinkError(f"cannot start the ur5 link process: {exc}") from exc
        for end in (child_conn, bell, logs):  # now end-of-file means the other side is gone
            end.close()
        forward = threading.Thread(
            target=_forward_logs, args=(self._logs, self._log_stop), name="ur5-link-log"
        )
        forward.daemon = True
        forward.start()
        limit = (wait or 0.0) + SPAWN_S
        try:
            hello = conn.recv() if conn.poll(limit) else None
        except (EOFError, OSError):
            hello = None
        if hello is None or hello[0] != "ready":
            self._proc.join(0.5)
            code = self._proc.exitcode
            if hello is not None:
                self._faults, message = list(hello[2]), hello[1]
            elif code is None:
                message = f"the ur5 link process did not start within {limit:.0f} s"
            else:
                message = f"the ur5 link process exited at start (code {code})"
            self._shutdown()
            raise LinkError(message)
        _, self.pid, self.priority = hello
        log.info("ur5 link process %d: %s", self.pid, self.priority)
        return self

    def close(self) -> None:
        """A last stopj (the link process sends it) and the process ends."""
        if self._closed or self._proc is None:
            return
        if self._proc.is_alive():
            with contextlib.suppress(LinkError):
                self._call("close", timeout=CALL_S)
        self._shutdown()

    def _shutdown(self) -> None:
        self._closed = True
        proc = self._proc
        if proc is not None:
            proc.join(3.0)
            if proc.is_alive():
                proc.terminate()  # its SIGTERM handler still sends stopj and closes
                proc.join(3.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
        self._log_stop.set()
        for conn in (self._conn, self._bell):
            if conn is not None:
                conn.close()
        self._conn = self._bell = None  # the log pipe is left to its reader, which ends on EOF
        if self._block is not None:
            self._block.close()
            self._block = None

    def __enter__(self) -> ProcessCommunicator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def block_name(self) -> str | None:
        """Name of the shared-memory block (:meth:`LinkBlock.attach` reads it elsewhere)."""
        return None if self._block is None else self._block.name

    # ------------------------------------------------------------------ state
    def latest(self) -> tuple[int, LinkState | None, float]:
        """(packet count, newest state, its arrival time in monotonic s)."""
        block, cached = self._block, self._state_record
        if block is not None and block.state.newest != cached[0]:
            got = block.state.read()
            if got is not None:
                number, v = got
                at = STATE.at
                cached = (number, (int(v[at["seq"]]), _to_state(v), float(v[at["at"]])))
                self._state_record = cached
        return cached[1]

    def state(self) -> LinkState | None:
        return self.latest()[1]

    def wait_state(self, after_seq: int, timeout: float) -> tuple[int, LinkState] | None:
        """Sleep until a state newer than ``after_seq`` arrives; None on timeout or close."""
        deadline = time.monotonic() + timeout
        while True:
            seq, state, _ = self.latest()
            if state is not None and seq > after_seq:
                return seq, state
            left = deadline - time.monotonic()
            bell = self._bell
            if left <= 0 or bell is None:
                return None
            # Capped, so a waiter whose doorbell another thread drained is late, not stuck.
            ready, _, _ = select.select([bell], [], [], min(left, 0.01))
            if ready:
                with contextlib.suppress(BlockingIOError, OSError):
                    os.read(bell.fileno(), 65536)
            elif self._exited() is not None:
                return None  # no state will ever come

    def _status(self) -> NDArray[np.float64]:
        block, cached = self._block, self._status_record
        if block is not None and block.status.newest != cached[0]:
            got = block.status.read()
            if got is not None:
                self._status_record = cached = got
        return cached[1]

    # ------------------------------------------------------------------ commands
    def speedj(self, qd: Sequence[float], a: float = 1.4, t_min: float = 0.008) -> bool:
        """Set the newest velocity action; False (and nothing sent) while halted."""
        try:
            check_speedj(qd, a, t_min)  # the link process formats the line it sends
        except URScriptError as exc:
            log.error("speedj refused: %s", exc)
            return self._refuse()
        if self._motion_refused():
            return self._refuse()
        self._write_motion(SPEEDJ, qd, a, t_min)
        return True

    def stopj(self, a: float = 2.0) -> None:
        """Decelerate to rest; always accepted, sent on every tick until another command."""
        format_stopj(a)  # refuses a non-finite a here, in the caller's process
        self._write_motion(STOPJ, (0.0,) * 6, a, 0.0)

    def movej(
        self, q: Sequence[float], a: float = 1.4, v: float = 1.05, t: float = 0.0, r: float = 0.0
    ) -> bool:
        """Queue one movej (a reset move); False while halted."""
        try:
            format_movej(q, a, v, t, r)
        except URScriptError as exc:
            log.error("movej refused: %s", exc)
            return self._refuse()
        if self._motion_refused():
            return self._refuse()
        with self._motion_lock:
            self._order += 1
            order = self._order
        try:
            q_list = [float(x) for x in q]
            return bool(self._call("movej", order, q_list, a, v, t, r, timeout=CALL_S))
        except LinkError as exc:
            log.error("movej not sent: %s", exc)
            return False

    def _motion_refused(self) -> bool:
        status, at = self._status(), STATUS.at
        return bool(status[at["halted"]] or status[at["fatal"]]) or self._exited() is not None

    def _refuse(self) -> bool:
        self._refused += 1
        return False

    def _write_motion(self, kind: float, qd: Sequence[float], a: float, t_min: float) -> None:
        block = self._block
        if block is None:
            return
        with self._motion_lock:
            self._order += 1
            v, at = self._motion_values, MOTION.at
            v[at["order"]], v[at["kind"]] = self._order, kind
            v[at["qd"]] = qd
            v[at["a"]], v[at["t_min"]] = a, t_min
            v[at["stamp"]] = time.monotonic()
            block.motion.write(v)

    # ------------------------------------------------------------------ latches and faults
    @property
    def halted(self) -> str | None:
        """Why motion is refused (None when it is allowed)."""
        gone = self._exited()
        if gone is not None:
            return f"{gone.kind.value}: {gone.message}"
        if not self._status()[STATUS.at["halted"]]:
            return None
        self._sync()
        return self._halt_text or "halted"

    @property
    def fatal(self) -> FaultEvent | None:
        """The fatal fault, if one happened; a link process that exited counts as one."""
        gone = self._exited()
        if gone is not None:
            return gone
        if not self._status()[STATUS.at["fatal"]]:
            return None
        self._sync()
        return self._fatal_event

    @property
    def connected(self) -> bool:
        return bool(self._status()[STATUS.at["connected"]]) and self._exited() is None

    def healthy(self) -> bool:
        """Connected, streaming, in a normal or reduced safety mode, and no fatal fault."""
        status, at = self._status(), STATUS.at
        _, state, state_at = self.latest()
        return (
            self._exited() is None
            and not status[at["fatal"]]
            and bool(status[at["connected"]])
            and not status[at["stale"]]
            and not status[at["in_pstop"]]
            and state is not None
            and state.safety_mode in (1, 2)
            and time.monotonic() - state_at < self.stale_after()
        )

    @property
    def stream_period(self) -> float:
        """Seconds between the controller's state packets, as the link process measured."""
        return float(self._status()[STATUS.at["stream_period"]]) or CB3_PERIOD

    def stale_after(self) -> float:
        """No packet for this long is a stale stream: ``stale_limit`` at 125 Hz, scaled."""
        return self.config.stale_limit * self.stream_period / CB3_PERIOD

    def recover(self, timeout: float = 5.0) -> bool:
        """Wait until the link is healthy, then lift the halt; False on a fatal fault/timeout."""
        if self._exited() is not None:
            return False
        try:
            ok = bool(self._call("recover", timeout, timeout=timeout + CALL_S))
        except LinkError:
            return False
        self._synced = None
        return ok

    def faults(self) -> list[FaultEvent]:
        """Every fault since start, oldest first."""
        self._sync_faults()
        return list(self._faults)

    def pop_faults(self) -> list[FaultEvent]:
        """Faults not returned by an earlier pop_faults call."""
        self._sync_faults()
        new = self._faults[self._fault_cursor :]
        self._fault_cursor = len(self._faults)
        return new

    def host_waits(self) -> list[tuple[float, float]]:
        """The link thread's hold-ups by the host (UR5Communicator.host_waits), from its process."""
        return list(self._call("host_waits", timeout=2.0))

    def unlock_protective_stop(self) -> str:
        """Ask the dashboard to unlock a protective stop now (manual path)."""
        return str(self._call("unlock", timeout=CALL_S + 2 * 2.0))

    @property
    def stats(self) -> LinkStats:
        """The link process's counters (a snapshot), plus refusals made on this side."""
        status, at = self._status(), STATUS.at
        counts = {name: int(status[at[name]]) for name in (*_COUNTERS, "unlocks")}
        counts["refused"] += self._refused
        size = int(status[at["packet_size"]])
        period = float(status[at["stream_period"]]) or None
        return LinkStats(**counts, packet_size=size or None, stream_period=period)

    def _sync_faults(self) -> None:
        self._exited()
        if int(self._status()[STATUS.at["faults"]]) > self._child_faults:
            self._sync()

    def _sync(self) -> None:
        """Fetch new faults and the latches' details, once per change of the status."""
        status, at = self._status(), STATUS.at
        key = (status[at["faults"]], status[at["halted"]], status[at["fatal"]])
        if key == self._synced:
            return
        try:
            new, halt, fatal = self._call("sync", self._child_faults, timeout=CALL_S)
        except LinkError as exc:
            log.error("ur5 link: %s", exc)
            return
        self._faults.extend(new)
        self._child_faults += len(new)
        self._halt_text, self._fatal_event, self._synced = halt, fatal, key

    def _exited(self) -> FaultEvent | None:
        """The fault of a link process that exited while this side still needed it."""
        if self._gone is not None or self._closed or self._proc is None:
            return self._gone
        code = self._proc.exitcode  # a non-blocking waitpid
        if code is None:
            return None
        self._gone = FaultEvent(
            FaultKind.DISCONNECTED,
            f"the ur5 link process exited (code {code}); nothing commands the arm any more",
            time.monotonic(),
            None,
        )
        self._faults.append(self._gone)
        log.error("ur5 fault %s: %s", self._gone.kind.value, self._gone.message)
        return self._gone

    def _call(self, op: str, *args: Any, timeout: float) -> Any:
        """One request and its answer; LinkError if the link process is gone or silent."""
        with self._rpc_lock:
            conn = self._conn
            if conn is None:
                raise LinkError("the ur5 link process is closed")
            self._rid += 1
            rid = self._rid
            deadline = time.monotonic() + timeout
            try:
                conn.send((rid, op, args))
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0 or not conn.poll(left):
                        raise LinkError(f"no answer to {op!r} from the ur5 link within {timeout} s")
                    got, ok, value = conn.recv()
                    if got == rid:  # older answers belong to requests that timed out
                        break
            except (EOFError, OSError) as exc:
                raise LinkError(f"the ur5 link process is gone ({op!r} unanswered)") from exc
        if not ok:
            raise value if isinstance(value, BaseException) else LinkError(str(value))
        return value
