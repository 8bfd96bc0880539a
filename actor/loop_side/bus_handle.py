"""The loop process's handle on its bus process: start it, hear it, stop with it, finish it.

`BusProcess` starts the bus (``spawn``, through ``bus_side.entry``, with ``__main__`` hidden
so the child does not import the CLI and torch), waits for its ``ready``, forwards its log
records on a thread that sleeps in ``recv``, and at the end asks it to ``finish``: send
what is left and wait for acks. When the bus dies, that thread says so in the log; the
loop goes on with the weights it has (no rollouts leave: the ring fills, and then the loop
holds at an episode end as for a full outbox). `SharedStop` is the loop's stop flag: this
process's own, or the bus's ``STOP`` word (a Control stop, SIGTERM of the bus).

The bus and this process's helper threads keep to ``--bus-cores`` when given (``ppor run``
gives the cores it keeps off the loop's), else to the actor's own (`bus_cores`,
`keep_off_loop_core`): never to a core outside an outer ``taskset`` unless told.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from ppor.actor.options import ActorOptions
from ppor.actor.shared_memory import STOP, WEIGHTS_GEN, ActorBlock
from ppor.clock import set_realtime_priority
from ppor.cores import parse_cores
from ppor.errors import PporError
from ppor.ipc.segment import Segment
from ppor.ipc.spawn import bare_main

log = logging.getLogger("ppor.actor")

SPAWN_S = 30.0  # for the bus's interpreter to start, before it reports ready or failed
FINISH_GRACE_S = 5.0  # on top of the flush deadline, for the bus's last answer


class SharedStop:
    """The loop's stop flag: this process's event, or the bus's stop word (Control stop)."""

    def __init__(self, block: ActorBlock, local: threading.Event) -> None:
        self._bus = block.bus
        self.local = local

    def is_set(self) -> bool:
        return self.local.is_set() or bool(self._bus[STOP])

    def set(self) -> None:
        self.local.set()


def bus_cores(opts: ActorOptions) -> frozenset[int] | None:
    """The cores the bus process and the loop's helper threads keep to: ``--bus-cores``, or
    None (they keep the actor's own, `ppor.cores.usable_cores`, as inherited). ``ppor run``
    gives the cores it keeps off the loop's when it confines the loop to one: then the
    bus's system calls never run on the loop's core. On a kernel that does not preempt
    kernel code (``PREEMPT_NONE``) the loop would otherwise wait for them to finish whenever
    its wake-up came during one."""
    return None if opts.bus_cores is None else parse_cores(opts.bus_cores, "--bus-cores")


def keep_off_loop_core(cores: frozenset[int] | None) -> None:
    """Move the calling helper thread of the loop's process (stats pump, bus log forwarder)
    onto `cores` (`bus_cores`; None: it stays): as for the bus, their system calls then
    never delay the loop's wake-up on its core, so a stall that the loop core's probe shares
    is the host's, not ours."""
    if cores and hasattr(os, "sched_setaffinity"):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, cores)  # 0: this thread only


class BusProcess:
    """The actor's handle on its bus process (see `actor.bus_side.process`)."""

    def __init__(
        self,
        opts: ActorOptions,
        actor_id: str,
        block: ActorBlock,
        started: float,
        priority: int = 0,
    ) -> None:
        self.opts, self.actor_id, self.block = opts, actor_id, block
        self.started = started
        self.priority = priority  # of the log-forwarding thread
        self.pid: int | None = None
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: Any = None
        self._conn: Connection | None = None
        self._logs: Connection | None = None
        self._forward: threading.Thread | None = None
        self._finished = False  # a planned exit: not reported as a death
        self.died: str | None = None  # why the bus is gone, when it went unplanned

    def start(self) -> BusProcess:
        from ppor.actor.bus_side.entry import bus_main  # imports neither zenoh nor the bus

        conn, child = self._ctx.Pipe()
        self._logs, logs = self._ctx.Pipe(duplex=False)
        self._conn = conn
        self._proc = self._ctx.Process(
            target=bus_main,
            args=(
                self.opts,
                self.actor_id,
                self.block.name,
                child,
                logs,
                os.getpid(),
                self.started,
                bus_cores(self.opts),
            ),
            name="ppor-actor-bus",
            daemon=True,
        )
        try:
            with bare_main():
                self._proc.start()
        except OSError as exc:
            raise PporError(f"cannot start the actor's bus process: {exc}") from None
        child.close()
        logs.close()  # now end-of-file means the bus is gone
        self.pid = self._proc.pid
        self._forward = threading.Thread(
            target=self._forward_logs, name="ppor-actor-buslog", daemon=True
        )
        self._forward.start()
        return self

    def wait_ready(self, stop: threading.Event) -> None:
        """Until the bus is connected; PporError (one line) if it cannot be."""
        assert self._conn is not None
        asked_stop = False
        deadline = time.monotonic() + SPAWN_S
        while True:
            if stop.is_set() and not asked_stop:
                with contextlib.suppress(OSError):
                    self._conn.send(("stop",))
                asked_stop = True
                deadline = time.monotonic() + SPAWN_S
            try:
                if self._conn.poll(0.1):
                    msg = self._conn.recv()
                    if msg[0] == "ready":
                        return
                    self._finished = True
                    raise PporError(str(msg[1]))
            except (EOFError, OSError):
                self._finished = True
                code = self._join(2.0)
                raise PporError(f"the actor's bus process exited at start (code {code})") from None
            if asked_stop and time.monotonic() > deadline:
                self._finished = True
                raise PporError("actor: stopped before the zenoh hub was reachable")

    def finish(self, deadline: float) -> tuple[bool, int, int, dict[str, Any]] | None:
        """Let the bus send what is left and wait for acks until `deadline` (monotonic):
        (all acked, chunks unacked, rows unsent, its numbers); None if it is gone."""
        conn = self._conn
        if conn is None or self.died is not None:
            return None
        self._finished = True
        try:
            conn.send(("finish", deadline))
            if not conn.poll(max(0.0, deadline - time.monotonic()) + FINISH_GRACE_S):
                log.error("actor %s: the bus process did not answer its finish", self.actor_id)
                return None
            msg = conn.recv()
        except (EOFError, OSError):
            return None
        if msg[0] != "done":
            return None
        _, ok, unacked, rows, values = msg
        return bool(ok), int(unacked), int(rows), dict(values)

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.exitcode is None

    def _join(self, timeout: float) -> int | None:
        if self._proc is None:
            return None
        self._proc.join(timeout)
        return self._proc.exitcode

    def _forward_logs(self) -> None:
        """Log the bus's records here; at end-of-file the bus is gone: say so if unplanned."""
        keep_off_loop_core(bus_cores(self.opts))
        if self.priority:
            set_realtime_priority(self.priority)
        logs = self._logs
        assert logs is not None
        while True:
            try:
                record = logs.recv()
            except (EOFError, OSError):
                break
            except Exception:  # noqa: BLE001 - a record that does not unpickle
                continue
            logger = logging.getLogger(record.name)
            if logger.isEnabledFor(record.levelno):
                logger.handle(record)
        if self._finished:
            return
        code = self._join(1.0)
        self.died = f"exited with code {code}" if code is not None else "closed its pipes"
        log.error(
            "actor %s: the bus process (pid %s) %s: acting on with the weights it has, "
            "but no rollouts, weights, stats or control get through any more",
            self.actor_id,
            self.pid,
            self.died,
        )

    def close(self) -> None:
        """End the bus process if it is still there (after `finish`, it ends by itself)."""
        self._finished = True
        proc = self._proc
        if proc is not None:
            proc.join(3.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(3.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        # the last generation's segment, should the bus have died before removing it
        gen = int(self.block.bus[WEIGHTS_GEN]) if self.block.bus is not None else 0
        if gen:
            with contextlib.suppress(FileNotFoundError, OSError):
                Segment(name=self.block.segment_name(gen)).unlink()
