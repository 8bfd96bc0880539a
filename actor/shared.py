"""The actor process's side of its bus: the loop's slot, stop flag and stats, in shared memory.

Per cycle the loop touches only the block (`actor.block`), with a few loads and numpy
assignments, and never waits: `SharedPolicySlot.take` checks one word and one record number
and, when a new version is there, copies it into the spare of two pooled Agents (the swap
itself is the loop's usual reference swap); `SharedStop.is_set` reads the stop word;
`rows.RingRollouts` writes the row. What is not per cycle happens beside the loop:

- `StatsPump`, a thread at the helpers' priority, summarises the loop's numbers about
  once a second (the percentile work) into the block's stats record; each summary's CPU
  time, which is the time it holds the GIL, is reported as ``stats_thread_ms_*``;
- `BusProcess` starts the bus (``spawn``, with ``__main__`` hidden so the child does not
  import the CLI and torch), waits for its ``ready``, forwards its log records on a thread
  that sleeps in ``recv``, and at the end asks it to ``finish``. When the bus dies, that
  thread says so in the log; the loop goes on with the weights it has (no rollouts leave:
  the ring fills, and then the loop holds at an episode end as for a full outbox).

A new weights *generation* (another architecture) makes `take` build two Agents of it
(about 1-3 ms each, once per architecture; the first happens while the loop waits for
weights). Weights whose parameters do not fit the Agent their architecture names are
refused for the whole generation, counted as ``weights_refused_arch``.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import threading
import time
import types
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import torch

from ppor.actor.block import (
    LOOP_GEN,
    LOOP_STATS,
    STOP,
    WEIGHTS_GEN,
    ActorBlock,
    WeightsSegment,
    encode_stats,
)
from ppor.actor.loop import PolicyHandle
from ppor.actor.options import ActorOptions
from ppor.clock import set_realtime_priority
from ppor.errors import PporError
from ppor.ipc.segment import Segment
from ppor.ipc.spawn import bare_main
from ppor.policy.architecture import architecture_of
from ppor.policy.weights import ActingPolicy, acts_finitely, build_policy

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


class SharedPolicySlot:
    """The loop's policy slot over the bus's weights segments (see the module docstring)."""

    def __init__(self, block: ActorBlock) -> None:
        self.block = block
        self._gen = 0
        self._seg: WeightsSegment | None = None
        self._refused = False
        self._seen = 0  # record number last taken
        self._version = -1
        self._agents: list[ActingPolicy] = []
        self._flat: list[torch.Tensor] = []  # each agent's parameters, views of one tensor
        self._next = 0
        self._failed_gen = 0  # a generation that could not be attached (logged once)
        self.copies = 0
        self.copy_ns_total = 0
        self.copy_ns_max = 0
        self.copy_ns_last = 0
        self.refused_arch = 0
        self.refused_non_finite = 0
        self.build_ms = float("nan")

    def take(self) -> PolicyHandle | None:
        """The newest version as a policy, if one arrived since the last take."""
        gen = int(self.block.bus[WEIGHTS_GEN])
        if gen != self._gen:
            self._switch(gen)
        seg = self._seg
        if seg is None or self._refused or seg.record.newest == self._seen:
            return None
        t0 = time.perf_counter_ns()
        got = seg.record.read()
        if got is None:  # overtaken twice while copying: look again next cycle
            return None
        number, words = got
        self._seen = number
        f = seg.unpack(words)
        if f["version"] <= self._version:
            return None
        agent = self._agents[self._next]
        with torch.no_grad():  # one copy: the parameters are views of the flat tensor
            self._flat[self._next].copy_(torch.from_numpy(f["params"]))
        agent.normalizer.load_arrays(f["norm_mean"], f["norm_var"], f["norm_count"])
        self._version = f["version"]
        if not acts_finitely(agent):  # the spare is overwritten by the next version
            self.refused_non_finite += 1
            log.error("weights v%d refused: the policy's output is not finite", f["version"])
            return None
        self._next ^= 1
        ns = time.perf_counter_ns() - t0
        self.copies += 1
        self.copy_ns_total += ns
        self.copy_ns_max = max(self.copy_ns_max, ns)
        self.copy_ns_last = ns
        return PolicyHandle(agent, f["version"], f["iteration"], f["sent_ns"], f["arrived_ns"])

    def _switch(self, gen: int) -> None:
        """Attach generation `gen` and build its two Agents."""
        t0 = time.perf_counter()
        try:
            seg = WeightsSegment.attach(self.block.segment_name(gen))
        except (FileNotFoundError, ValueError) as exc:  # not visible yet: again next cycle
            if self._failed_gen != gen:
                self._failed_gen = gen
                log.warning("weights generation %d cannot be read yet: %s", gen, exc)
            return
        self._gen = gen
        self.block.loop[LOOP_GEN] = gen  # the bus may now remove the older ones
        old, self._seg, self._refused, self._seen = self._seg, seg, False, 0
        if old is not None:
            old.close()
        try:
            arch = architecture_of(
                types.SimpleNamespace(meta=seg.arch, version=gen)  # type: ignore[arg-type]
            )
            agents = [build_policy(arch, seg.obs_dim, seg.act_dim) for _ in "ab"]
            own = {name: tuple(p.shape) for name, p in agents[0].named_parameters()}
            if own != dict(seg.manifest):
                raise ValueError(
                    f"parameters {sorted(set(own) ^ dict(seg.manifest).keys())[:4]}"
                    " or their shapes do not fit"
                )
        except ValueError as exc:
            self._refused = True
            self.refused_arch += 1
            log.error("weights generation %d refused (architecture %s): %s", gen, seg.arch, exc)
            return
        offsets, at = {}, 0
        for name, shape in seg.manifest:
            n = int(np.prod(shape))
            offsets[name] = (at, n)
            at += n
        self._flat = []
        with torch.no_grad():
            for a in agents:
                flat = torch.empty(at, dtype=torch.float32)
                for name, p in a.named_parameters():
                    i, n = offsets[name]
                    p.data = flat[i : i + n].view(p.shape)  # in the manifest's order
                self._flat.append(flat)
                a.eval()
        self._agents = agents
        self._next = 0
        self.build_ms = (time.perf_counter() - t0) * 1e3

    def ready(self) -> bool:
        """Whether `take` may have something new."""
        seg = self._seg
        return int(self.block.bus[WEIGHTS_GEN]) != self._gen or (
            seg is not None and not self._refused and seg.record.newest != self._seen
        )

    def wait(self, timeout: float) -> bool:
        """Sleep `timeout` s (holds only: the bus cannot wake us); whether something came."""
        time.sleep(timeout)
        return self.ready()

    def stats(self) -> dict[str, float | int]:
        out: dict[str, float | int] = {
            "weights_copies": self.copies,
            "weights_generation": self._gen,
            "weights_refused_arch": self.refused_arch,
            "weights_refused_non_finite": self.refused_non_finite,
            "weights_build_ms": self.build_ms,
        }
        if self.copies:
            out["weights_copy_mean_ms"] = self.copy_ns_total / self.copies / 1e6
            out["weights_copy_max_ms"] = self.copy_ns_max / 1e6
            out["weights_copy_last_ms"] = self.copy_ns_last / 1e6
        return out

    def close(self) -> None:
        if self._seg is not None:
            self._seg.close()
            self._seg = None


class StatsPump:
    """A thread that summarises the loop's numbers into the block's stats record."""

    def __init__(
        self,
        block: ActorBlock,
        source: Callable[[], dict[str, Any]],
        period_s: float,
        priority: int = 0,
    ) -> None:
        self.block = block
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
        keep_off_loop_core()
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


# ---------------------------------------------------------------------------------- process
def bus_cores() -> set[int] | None:
    """The cores the actor's loop may not use, when it is confined to some (``taskset``, a
    benchmark): the bus keeps to those, so that its system calls never run on the loop's
    core. On a kernel that does not preempt kernel code (``PREEMPT_NONE``) the loop would
    otherwise wait for them to finish whenever its wake-up came during one."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    rest = set(range(os.cpu_count() or 1)) - os.sched_getaffinity(0)
    return rest or None


def keep_off_loop_core() -> set[int] | None:
    """Move the calling helper thread of the loop's process (stats pump, bus log forwarder)
    onto the cores the loop may not use, when it is confined to some: as for the bus, their
    system calls then never delay the loop's wake-up on its core, so a stall that the loop
    core's probe shares is the host's, not ours. The cores it moved to, or None."""
    rest = bus_cores()
    if rest:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, rest)  # 0: this thread only
    return rest


class BusProcess:
    """The actor's handle on its bus process (see `actor.bus`)."""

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
        from ppor.actor.bus_start import bus_main  # imports neither zenoh nor the bus here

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
                bus_cores(),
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
        keep_off_loop_core()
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
