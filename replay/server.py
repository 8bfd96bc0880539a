"""``ppor replay``: the replay-server process: transport, durable log, acks, and a store.

It stores the actors' chunks durably (``protocol.chunk_log``), deduplicates them per actor
and acknowledges them; what is kept of them and how the learner's queries are answered is
the store's, one per learner family (``replay.store``): PPO's batches, R and recompute
(``replay.batch_store``), or SAC's uniform FIFO (``replay.fifo_store``). Its config's
``store`` (a ``replaymath.stores`` type, which the learner's family makes) names it. A
restart rebuilds the store from the same durable log. Ingest and the query handlers run on
separate threads (and a store may run its own, as PPO's recompute), so an acknowledgement
never waits for a query and a query never waits for the log's write and fsync.

A chunk is acknowledged only once its record is durable. When the log cannot be written (a
full disk, an I/O error) the chunk is refused, not acknowledged: the server says why once,
reports ``disk_error`` and ``log_write_errors`` in its stats, and acknowledges again as soon
as a write succeeds; the actors resend what was not acknowledged.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ppor.protocol import keys
from ppor.protocol.messages import (
    CONTROL_REPLAY_WINDOW,
    BatchRequest,
    Control,
    Receiver,
    RolloutAck,
    RolloutChunk,
    SampleRequest,
    TransitionRequest,
    refusal_counts,
)
from ppor.protocol.node import Node
from ppor.protocol.transport import Transport
from ppor.replay.store import make_store
from ppor.replaymath.stores import BatchStoreConfig, StoreConfig

log = logging.getLogger("ppor.replay")


@dataclass(frozen=True)
class ReplayServerConfig:
    store: StoreConfig = field(default_factory=BatchStoreConfig)  # the learner family's
    fsync: bool = True


class _Dedup:
    """Which chunk sequence numbers of one actor are stored; ``through`` is the gap-free prefix."""

    def __init__(self) -> None:
        self.seen: set[int] = set()
        self.through = -1

    def __contains__(self, seq: int) -> bool:
        return seq <= self.through or seq in self.seen

    def add(self, seq: int) -> bool:
        if seq in self:
            return False
        self.seen.add(seq)
        while self.through + 1 in self.seen:
            self.through += 1
            self.seen.discard(self.through)
        return True


class ReplayServer:
    def __init__(
        self,
        transport: Transport,
        run: str,
        run_dir: Path,
        cfg: ReplayServerConfig,
        process_id: str = "replay",
    ) -> None:
        from ppor.protocol.chunk_log import ChunkLog

        self.t = transport
        self.run = run
        self.cfg = cfg
        self._lock = threading.Lock()  # dedup, and the order chunks reach the store
        self._dedup: dict[str, _Dedup] = defaultdict(_Dedup)
        self._stop = threading.Event()
        self._raw: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=10_000)
        self.chunks = Receiver(RolloutChunk, run=run, name="rollout chunk")
        self.requests_rx = Receiver(
            (SampleRequest, BatchRequest, TransitionRequest), run=run, name="request"
        )
        self.control_rx = Receiver(
            Control, run=run, name="control", replay_window=CONTROL_REPLAY_WINDOW
        )
        self.counters: defaultdict[str, int] = defaultdict(int)
        self.store = make_store(cfg.store, run, self.counters)
        self.disk_error = ""  # why the log cannot be written now ("" when it can)
        self.log = ChunkLog(Path(run_dir) / "replay" / "chunks.log", fsync=cfg.fsync)
        self.node = Node(transport, run, "replay", process_id, self._stats)
        self._restore()
        threads, decls = self.store.open(transport, run, self._stop)
        self._threads = [
            threading.Thread(target=self._ingest_loop, name="replay-ingest", daemon=True),
            *threads,
        ]
        self._decls = [
            transport.subscribe(keys.rollouts(run), self._on_chunk),
            transport.subscribe(keys.control(run, "replay"), self._on_control),
            transport.queryable(keys.sample(run), self._on_sample),
            transport.queryable(keys.batch_query(run), self._on_batch_query),
            transport.queryable(keys.transitions(run), self._on_transitions),
            *decls,
        ]
        for th in self._threads:
            th.start()

    # -- restore ------------------------------------------------------------------------------
    def _restore(self) -> None:
        """Rebuild dedup state and the store from the durable log, exactly."""
        n = 0
        for payload in self.log.replay():
            got = self.chunks.receive(payload)
            if got is None:
                continue
            self._store(got.msg, payload=None)
            n += 1
        if n:
            log.info("restored %d chunks: %s", n, self.store.restored())
        self.counters["restored_chunks"] = n

    # -- ingest -------------------------------------------------------------------------------
    def _on_chunk(self, key: str, payload: bytes) -> None:
        try:
            self._raw.put_nowait((key, payload))
        except queue.Full:
            self.counters["ingest_overflow"] += 1  # not acked: the actor resends it

    def _ingest_loop(self) -> None:
        while not self._stop.is_set():
            try:
                key, payload = self._raw.get(timeout=0.1)
            except queue.Empty:
                continue
            got = self.chunks.receive(payload, key)
            if got is None:
                continue
            chunk = got.msg
            stored = self._store(chunk, payload)
            if stored is None:
                continue  # refused: not acknowledged
            if stored:
                self.counters["chunks_accepted"] += 1
            else:
                self.counters["chunks_duplicate"] += 1
            d = self._dedup[chunk.actor_id]
            ack = RolloutAck(
                actor_id=chunk.actor_id,
                seqs=np.array([chunk.chunk_seq], np.int64),
                through=d.through,
            )
            self.node.publish(keys.acks(self.run, chunk.actor_id), ack)

    def _store(self, chunk: RolloutChunk, payload: bytes | None) -> bool | None:
        """Log (when live), dedup and hand to the store; False for a duplicate, None for a
        chunk the store cannot hold or the log cannot take (not acknowledged)."""
        with self._lock:
            if not self.store.fits(chunk):
                return None
            dedup = self._dedup[chunk.actor_id]
            if chunk.chunk_seq in dedup:
                return False
            if payload is not None and not self._log(payload):
                return None  # not stored: not acknowledged, and the actor resends it
            dedup.add(chunk.chunk_seq)
            self.store.add(chunk, self.node.encoder)
        return True

    def _log(self, payload: bytes) -> bool:
        """Append durably; on a write error (disk full, read-only, I/O) say why once, count
        it, and refuse the chunk until the log takes records again."""
        try:
            self.log.append(payload)  # durable before it is acknowledged
        except OSError as exc:
            self.counters["log_write_errors"] += 1
            if not self.disk_error:
                log.error(
                    "replay log %s cannot be written (%s): not acknowledging chunks until it "
                    "can; the actors keep theirs and resend",
                    self.log.path,
                    exc.strerror or exc,
                )
            self.disk_error = str(exc.strerror or exc)
            return False
        if self.disk_error:
            log.warning("replay log %s is written again: acknowledging", self.log.path)
            self.disk_error = ""
        return True

    # -- queries ------------------------------------------------------------------------------
    def _on_sample(self, payload: bytes) -> bytes | None:
        got = self.requests_rx.receive(payload)
        if got is None or not isinstance(got.msg, SampleRequest):
            return None
        return self.node.encoder.encode(self.store.sample(got.msg))

    def _on_transitions(self, payload: bytes) -> bytes | None:
        got = self.requests_rx.receive(payload)
        if got is None or not isinstance(got.msg, TransitionRequest):
            return None
        return self.node.encoder.encode(self.store.transitions(got.msg))

    def _on_batch_query(self, payload: bytes) -> bytes | None:
        got = self.requests_rx.receive(payload)
        if got is None or not isinstance(got.msg, BatchRequest):
            return None
        return self.store.batch(got.msg)

    def _on_control(self, key: str, payload: bytes) -> None:
        got = self.control_rx.receive(payload, key)
        if got is not None and got.msg.command == "stop":
            self._stop.set()

    # -- stats and shutdown -------------------------------------------------------------------
    def _stats(self) -> tuple[int, dict]:
        st = self.store.stats()
        values = {
            **st.values,
            "log_records": self.log.records,
            "disk_error": self.disk_error or "none",
            **refusal_counts(
                {
                    "chunk": self.chunks,
                    "request": self.requests_rx,
                    **self.store.receivers(),
                    "control": self.control_rx,
                }
            ),
            **{k: v for k, v in self.counters.items()},
            **st.samplers,
        }
        return st.version, values

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._stop.wait(timeout)

    def close(self) -> None:
        """Stop taking chunks, finish the queued ones (each logged and acked), close the log."""
        for d in self._decls[:1]:
            d.close()
        deadline = time.monotonic() + 5.0
        while not self._raw.empty() and time.monotonic() < deadline:
            time.sleep(0.01)
        self._stop.set()
        for th in self._threads:
            th.join(timeout=5.0)
        for d in self._decls[1:]:
            d.close()
        self.node.publish_stats()
        self.node.close()
        self.log.close()
