"""The actor's bus process: everything networked, so that none of it runs on the loop's time.

A child of the actor's loop process (started with ``spawn`` by
:class:`~ppor.actor.loop_side.bus_handle.BusProcess`, through ``bus_side.entry``; it imports
no torch), it owns the Zenoh session and all that rides on it:

- the `Node`: liveliness token and Stats about once a second, made of the loop's numbers
  (the ``stats`` record the actor process writes) and this process's own;
- the weights subscription and the ``weights_latest`` query (`WeightsFeeder`'s decoding and
  validation; refused and stale weights are counted as before); a valid version is written
  into the shared weights segment (:class:`~ppor.actor.bus_side.weights_out.WeightsOut`) with
  its send and arrival times; the loop copies it into an Agent at its next cycle;
- Control: stop, pause and resume become words of the block the loop reads;
- the rollouts: `ChunkAssembler` cuts the loop's ring rows into chunks, `ReliableOutbox`
  encodes, publishes, resends and takes acks; while the outbox is full the ring is not
  released, so the loop holds at its next episode end (backpressure, nothing dropped);
- with ``--audit``: the chunk audit (`ChunkAudit`) and the loop's own row count in a file
  (`loop_rows.LoopRowsLog`: the block's ``ROWS_MADE`` word, running and at the end), so
  that ``bench chaos`` can count the rows a SIGKILL of the actor takes before any outbox
  saw them.

Lifecycle, over one pipe to the actor (pickled messages, never per cycle): the bus says
``ready`` once its session and subscriptions are up, or ``failed`` with a one-line reason
(a config zenoh refuses, a port in use, a stop before the hub was reachable). The actor
ends it with ``finish``: the bus cuts and sends every row left, waits for acks until the
actor's ``--flush`` deadline, publishes a last Stats, withdraws its token and answers
``done`` with its numbers. SIGINT is the actor's to handle (ignored here); SIGTERM asks
the loop to stop (the actor then finishes us as usual). If the actor dies (the pipe closes
or our parent changes), the bus sends the chunks already complete, waits for their acks up
to ``--flush`` and exits.
"""

from __future__ import annotations

import contextlib
import logging
import logging.handlers
import os
import queue
import signal
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from ppor.actor.bus_side.assembler import ChunkAssembler
from ppor.actor.bus_side.feeder import WeightsFeeder
from ppor.actor.bus_side.loop_rows import FINISH, GAVE_UP, ORPHANED, LoopRowsLog
from ppor.actor.bus_side.outbox import ChunkAudit, ReliableOutbox
from ppor.actor.bus_side.weights_out import WeightsOut
from ppor.actor.options import ActorOptions
from ppor.actor.shared_memory import (
    ACKED,
    BUS_PID,
    OUTBOX_LEN,
    PAUSED,
    ROWS_MADE,
    SENT,
    STOP,
    UNACKED,
    ActorBlock,
)
from ppor.clock import clear_realtime_priority
from ppor.errors import PporError
from ppor.protocol import keys
from ppor.protocol.messages import CONTROL_REPLAY_WINDOW, Control, Receiver, refusal_counts
from ppor.protocol.node import Node
from ppor.protocol.transport import Transport

log = logging.getLogger("ppor.actor")

POLL_S = 0.005  # how often the ring is looked at: a chunk leaves at most this late
TERM_GRACE_S = 10.0  # after SIGTERM, on top of --flush, before the bus gives up on the actor


class _Requests:
    """The actor's requests on the pipe, read on a thread of their own."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.stop = threading.Event()  # stop connecting (a stop before the hub was reachable)
        self.finish: float | None = None  # the monotonic deadline of a finish request
        self.gone = False  # the actor's end of the pipe closed
        self.wake = threading.Event()
        threading.Thread(target=self._read, name="ppor-bus-requests", daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                msg = self.conn.recv()
            except (EOFError, OSError):
                self.gone = True
                self.stop.set()
                self.wake.set()
                return
            if msg[0] == "stop":
                self.stop.set()
            elif msg[0] == "finish":
                self.finish = float(msg[1])
                self.stop.set()
            self.wake.set()


class Bus:
    """The running bus of one actor (see the module docstring)."""

    def __init__(
        self,
        opts: ActorOptions,
        actor_id: str,
        block: ActorBlock,
        transport: Transport,
        requests: _Requests,
        parent_pid: int,
        started: float,
    ) -> None:
        self.opts, self.actor_id, self.block, self.t = opts, actor_id, block, transport
        self.requests = requests
        self.parent_pid = parent_pid
        self.started = started
        self.term = False  # SIGTERM came
        self._term_deadline: float | None = None
        self.control: Receiver[Control] = Receiver(
            Control, run=opts.run, logger=log, replay_window=CONTROL_REPLAY_WINDOW
        )
        self.audit = (
            ChunkAudit(opts.run_dir / "audit", actor_id)
            if opts.audit and opts.run_dir is not None
            else None
        )
        self.rows_log = (
            LoopRowsLog(opts.run_dir / "audit", actor_id)
            if opts.audit and opts.run_dir is not None
            else None
        )
        self.outbox = ReliableOutbox(
            transport, opts.run, actor_id, capacity=opts.outbox_capacity,
            resend_s=opts.resend_s, audit=self.audit,
        )  # fmt: skip
        self.weights = WeightsOut(block)
        self.feeder = WeightsFeeder(
            transport, opts.run, self.weights, block.obs_dim, block.act_dim, requests.stop
        )
        self.assembler = ChunkAssembler(block.ring, actor_id, self.outbox)
        block.bus[BUS_PID] = os.getpid()
        self.node = Node(transport, opts.run, "actor", actor_id, self._stats, period_s=opts.stats_s)
        transport.subscribe(keys.control(opts.run, "actor", actor_id), self._on_control)

    # ---- control (zenoh's thread) ----------------------------------------------------------
    def _on_control(self, key: str, payload: bytes) -> None:
        got = self.control.receive(payload, key)
        if got is None:
            return
        cmd = got.msg.command
        log.info("actor %s: control %r from %s", self.actor_id, cmd, got.env.sender)
        if cmd == "stop":
            self.block.bus[STOP] = 1
        elif cmd == "pause":
            self.block.bus[PAUSED] = 1
        elif cmd == "resume":
            self.block.bus[PAUSED] = 0

    # ---- stats ------------------------------------------------------------------------------
    def values(self) -> dict[str, Any]:
        """The actor's numbers: the loop's newest, and the outbox's, weights' and refusals."""
        opts = self.opts
        out: dict[str, Any] = {
            "robot": opts.robot,
            "env": "ur5" if opts.robot == "ur5" else opts.env,
        }
        out.update(self.block.read_stats())
        out.update(self.outbox.stats())
        out.update(self.feeder.stats())
        out.update(self.assembler.stats())
        out.update(
            refusal_counts(
                {
                    "control": self.control,
                    "weights": self.feeder.receiver,
                    "ack": self.outbox.acks.receiver,
                }
            )
        )
        out["bus_pid"] = os.getpid()
        out["uptime_s"] = time.monotonic() - self.started
        return out

    def _stats(self) -> tuple[int, dict]:
        values = self.values()
        return int(values.get("policy_version", -1)), values

    def _counters(self) -> None:
        o, w = self.outbox, self.block.bus
        w[ACKED], w[UNACKED], w[OUTBOX_LEN], w[SENT] = o.acked, o.unacked, len(o), o.sent

    def _loop_rows(self) -> tuple[int, int, int]:
        """The loop's rows made, those handed to the outbox, those left in the ring."""
        a = self.assembler
        return int(self.block.loop[ROWS_MADE]), a.rows, a.rows_in_ring()

    # ---- main -------------------------------------------------------------------------------
    def run(self) -> None:
        """Pump rows and counters until the actor finishes us or is gone."""
        req = self.requests
        while True:
            if req.finish is not None:
                self._finish(req.finish, answer=True)
                return
            if req.gone or os.getppid() != self.parent_pid:
                log.error(
                    "actor %s: the actor process is gone; sending the chunks it completed "
                    "(acks awaited up to %.0f s), then exiting",
                    self.actor_id,
                    self.opts.flush_s,
                )
                self._finish(time.monotonic() + self.opts.flush_s, answer=False, why=ORPHANED)
                return
            if self.term and self._term_deadline is None:
                log.info("actor %s: SIGTERM to the bus process: stopping the loop", self.actor_id)
                self.block.bus[STOP] = 1
                self._term_deadline = time.monotonic() + self.opts.flush_s + TERM_GRACE_S
            if self._term_deadline is not None and time.monotonic() > self._term_deadline:
                log.error(
                    "actor %s: the actor did not finish after SIGTERM; exiting", self.actor_id
                )
                self._finish(time.monotonic(), answer=False, why=GAVE_UP)
                return
            self.assembler.pump()
            self._counters()
            if self.rows_log is not None:
                self.rows_log.note(*self._loop_rows())
            self.weights.collect()
            req.wake.wait(POLL_S)
            req.wake.clear()

    def _finish(self, deadline: float, answer: bool, why: int = FINISH) -> None:
        """Send every row left, wait for acks until `deadline`, a last Stats, then close;
        `why` (`loop_rows`): the actor asked, or it is gone."""
        while True:
            self.assembler.pump()
            if self.assembler.drained() or time.monotonic() >= deadline:
                break
            time.sleep(POLL_S)
        rows_left = self.assembler.waiting
        if self.rows_log is not None:  # before the ack wait, which a kill may cut short
            self.rows_log.final(*self._loop_rows(), reason=why)
        ok = self.outbox.flush(max(0.0, deadline - time.monotonic())) and rows_left == 0
        self._counters()
        self.node.publish_stats()
        values = self.values()
        self.node.close()
        if answer:
            try:
                self.requests.conn.send(("done", ok, len(self.outbox), rows_left, values))
            except OSError:
                pass
        self.feeder.close()
        self.outbox.close()
        if self.audit is not None:
            self.audit.close()
        if self.rows_log is not None:
            self.rows_log.close()
        self.t.close()
        self.weights.close()


# ---------------------------------------------------------------------------------- process
def _ship_logs(conn: Connection) -> queue.SimpleQueue[logging.LogRecord | None]:
    """Log records of this process go to the actor, which logs them (stderr, run folder)."""
    records: queue.SimpleQueue[logging.LogRecord | None] = queue.SimpleQueue()
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(records)]
    root.setLevel(logging.INFO)

    def send() -> None:
        while (record := records.get()) is not None:
            try:
                conn.send(record)
            except OSError:  # the actor is gone
                return

    threading.Thread(target=send, name="ppor-bus-log", daemon=True).start()
    return records


def open_transport(opts: ActorOptions, stop: threading.Event, what: str = "actor") -> Transport:
    """A zenoh session: a client of the hub by default, retried until the hub is up (or a
    stop); with `--listen` this process is the hub."""
    from ppor.protocol.node import open_transport as open_bus

    return open_bus(
        opts.listen,
        opts.connect,
        opts.zenoh_config,
        retry_s=None,
        every_s=opts.connect_retry_s,
        stop=stop,
        what=what,
    )


def bus_main(
    opts: ActorOptions,
    actor_id: str,
    block_name: str,
    conn: Connection,
    logs: Connection,
    parent_pid: int,
    started: float,
    cpus: set[int] | None = None,
) -> None:
    """The bus process (see the module docstring); ``cpus``: the cores to keep to."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the actor's to handle
    clear_realtime_priority()  # never compete with the loop, whatever the actor was started as
    if cpus:  # before zenoh starts its threads, which inherit it
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, cpus)
    records = _ship_logs(logs)
    requests = _Requests(conn)
    block = ActorBlock.attach(block_name)
    bus: Bus | None = None
    try:
        try:
            transport = open_transport(opts, requests.stop)
            bus = Bus(opts, actor_id, block, transport, requests, parent_pid, started)
        except PporError as exc:
            conn.send(("failed", str(exc)))
            return
        except Exception as exc:  # noqa: BLE001 - the actor reports it in one line
            log.exception("the actor's bus process failed to start")
            conn.send(("failed", f"the actor's bus process failed to start: {exc}"))
            return

        def on_term(*_: object) -> None:
            bus.term = True  # type: ignore[union-attr]  # a flag only: no locks in a handler

        signal.signal(signal.SIGTERM, on_term)
        conn.send(("ready", os.getpid()))
        bus.run()
    finally:
        block.close()
        records.put(None)
