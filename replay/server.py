"""``ppor replay``: the replay-server process.

It stores the actors' chunks durably (``replay.store``), acknowledges them, cuts them into
on-policy batches the learner pulls, keeps the FIFO buffer R, recomputes ρ, λ'-returns and
V-trace over R on every new weights version, and answers importance-resampled sample
requests. Ingest, recompute and the query handlers run on separate threads, so a recompute
never delays an acknowledgement and a sample request never waits for a recompute: it is
answered from the newest finished snapshot, or told that snapshot is stale.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict, defaultdict
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from ppor.policy.evaluation import evaluate_buffer
from ppor.policy.weights import load_weights, weights_to_agent
from ppor.protocol import keys
from ppor.protocol.messages import (
    BatchRequest,
    Control,
    Receiver,
    RolloutAck,
    RolloutChunk,
    SampleReply,
    SampleRequest,
    Weights,
)
from ppor.protocol.node import Node
from ppor.protocol.transport import Transport
from ppor.replay.assembly import BatchAssembler
from ppor.replaymath.buffer import ReplayBuffer
from ppor.replaymath.recompute import (
    RecomputeConfig,
    ReplaySnapshot,
    build_snapshot,
    recompute_from_meta,
)
from ppor.replaymath.wire import batch_from_message

log = logging.getLogger("ppor.replay")


@dataclass(frozen=True)
class ReplayServerConfig:
    batch_size: int = 2000
    buffer_size: int = 8000
    recompute: RecomputeConfig = RecomputeConfig()
    keep_batches: int = 64  # assembled batches kept for the learner to pull
    fsync: bool = True


class _Dedup:
    """Which chunk sequence numbers of one actor are stored; ``through`` is the gap-free prefix."""

    def __init__(self) -> None:
        self.seen: set[int] = set()
        self.through = -1

    def add(self, seq: int) -> bool:
        if seq <= self.through or seq in self.seen:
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
        from ppor.replay.store import ChunkLog

        self.t = transport
        self.run = run
        self.cfg = cfg
        self.buffer = ReplayBuffer(cfg.buffer_size)
        self.assembler = BatchAssembler(cfg.batch_size)
        self._lock = threading.Lock()  # buffer, ready batches, dedup
        self._ready: OrderedDict[int, bytes] = OrderedDict()
        self._dedup: dict[str, _Dedup] = defaultdict(_Dedup)
        self.snapshot: ReplaySnapshot | None = None
        self._agent = None
        self._stop = threading.Event()
        self._raw: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=10_000)
        self._weights: queue.Queue[Weights] = queue.Queue(maxsize=1)
        self.chunks = Receiver(RolloutChunk, run=run, name="rollout chunk")
        self.weights_rx = Receiver(Weights, run=run, name="weights")
        self.requests_rx = Receiver((SampleRequest, BatchRequest), run=run, name="request")
        self.control_rx = Receiver(Control, run=run, name="control")
        self.counters = defaultdict(int)
        self.last_recompute_ms = float("nan")
        self._rng = np.random.default_rng()
        self.log = ChunkLog(Path(run_dir) / "replay" / "chunks.log", fsync=cfg.fsync)
        self.node = Node(transport, run, "replay", process_id, self._stats)
        self._restore()
        self._threads = [
            threading.Thread(target=self._ingest_loop, name="replay-ingest", daemon=True),
            threading.Thread(target=self._recompute_loop, name="replay-recompute", daemon=True),
        ]
        self._decls = [
            transport.subscribe(keys.rollouts(run), self._on_chunk),
            transport.subscribe(keys.weights(run), self._on_weights),
            transport.subscribe(keys.control(run, "replay"), self._on_control),
            transport.queryable(keys.sample(run), self._on_sample),
            transport.queryable(keys.batch_query(run), self._on_batch_query),
        ]
        for th in self._threads:
            th.start()

    # -- restore ------------------------------------------------------------------------------
    def _restore(self) -> None:
        """Rebuild dedup state, batches and buffer from the durable log, exactly."""
        n = 0
        for payload in self.log.replay():
            got = self.chunks.receive(payload)
            if got is None:
                continue
            self._store(got.msg, payload=None)
            n += 1
        if n:
            log.info(
                "restored %d chunks: %d batches, buffer %d transitions",
                n,
                self.assembler.next_batch_id,
                len(self.buffer),
            )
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
            if self._store(chunk, payload):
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

    def _store(self, chunk: RolloutChunk, payload: bytes | None) -> bool:
        """Log (when live), dedup, assemble; False for a duplicate."""
        with self._lock:
            if not self._dedup[chunk.actor_id].add(chunk.chunk_seq):
                return False
            if payload is not None:
                self.log.append(payload)  # durable before it is acknowledged
            for msg in self.assembler.add(chunk):
                self.buffer.add(batch_from_message(msg))
                self._ready[msg.batch_id] = self.node.encoder.encode(msg)
                while len(self._ready) > self.cfg.keep_batches:
                    self._ready.popitem(last=False)
        return True

    # -- recompute ----------------------------------------------------------------------------
    def _on_weights(self, key: str, payload: bytes) -> None:
        got = self.weights_rx.receive(payload, key)
        if got is None:
            return
        try:
            self._weights.get_nowait()  # only the newest version matters
        except queue.Empty:
            pass
        self._weights.put_nowait(got.msg)

    def _recompute_loop(self) -> None:
        while not self._stop.is_set():
            try:
                w = self._weights.get(timeout=0.1)
            except queue.Empty:
                continue
            if self.snapshot is not None and w.version <= self.snapshot.version:
                continue
            try:
                rc, scale = self._recompute_settings(w)
                if self._agent is None:
                    self._agent = weights_to_agent(w)
                else:
                    load_weights(self._agent, w)
            except ValueError as exc:
                log.error("weights v%d refused: %s", w.version, exc)
                self.counters["weights_refused"] += 1
                continue
            with self._lock:
                if len(self.buffer) == 0:
                    continue
                flat, ages = self.buffer.flat(), self.buffer.ages()
            snap = build_snapshot(
                flat, ages, partial(evaluate_buffer, self._agent), rc, w.version, scale
            )
            self.snapshot = snap  # atomic swap: handlers see the old or the new one, whole
            self.last_recompute_ms = 1e3 * snap.seconds
            self.counters["recomputes"] += 1

    def _recompute_settings(self, w: Weights) -> tuple[RecomputeConfig, float]:
        """The learner's recompute settings and reward scale, carried by its weights; a
        learner that sends none gets this server's own settings and raw rewards."""
        rc = self.cfg.recompute
        if "recompute" in w.meta:
            rc = recompute_from_meta(w.meta["recompute"])
        scale = w.meta.get("reward_scale", 1.0)
        if type(scale) not in (int, float) or not (0.0 < scale < float("inf")):
            raise ValueError(f"bad reward_scale {scale!r}")
        return rc, float(scale)

    # -- queries ------------------------------------------------------------------------------
    def _on_sample(self, payload: bytes) -> bytes | None:
        got = self.requests_rx.receive(payload)
        if got is None or not isinstance(got.msg, SampleRequest):
            return None
        req = got.msg
        snap = self.snapshot
        if snap is None:
            reply = SampleReply.failure(req.request_id, "empty: no recomputed buffer yet")
        elif snap.version < req.weights_version:
            reply = SampleReply.failure(
                req.request_id,
                f"stale: recomputed with v{snap.version}, asked v{req.weights_version}",
                snap.version,
            )
        else:
            rng = np.random.default_rng(req.seed) if req.seed is not None else self._rng
            idx = snap.indices(req.kind, req.batch_size, rng)
            ws = snap.samplers[req.kind].stats
            reply = SampleReply(
                request_id=req.request_id,
                buffer_version=snap.version,
                ess=ws.ess,
                ess_frac=min(1.0, ws.ess_fraction),
                mean_weight=ws.mean_weight,
                **snap.rows(idx),
            )
            self.counters["samples_served"] += 1
        return self.node.encoder.encode(reply)

    def _on_batch_query(self, payload: bytes) -> bytes | None:
        got = self.requests_rx.receive(payload)
        if got is None or not isinstance(got.msg, BatchRequest):
            return None
        want = got.msg.after + 1
        with self._lock:
            if want in self._ready:
                return self._ready[want]
            if self._ready and want < next(iter(self._ready)):
                oldest = next(iter(self._ready))
                log.warning("learner asked for batch %d; oldest kept is %d", want, oldest)
                return self._ready[oldest]
        return None

    def _on_control(self, key: str, payload: bytes) -> None:
        got = self.control_rx.receive(payload, key)
        if got is not None and got.msg.command == "stop":
            self._stop.set()

    # -- stats and shutdown -------------------------------------------------------------------
    def _stats(self) -> tuple[int, dict]:
        snap = self.snapshot
        values = {
            "size": len(self.buffer),
            "batches": self.assembler.next_batch_id,
            "pending_rows": self.assembler.pending_rows,
            "transitions": self.assembler.total_transitions,
            "recompute_ms": self.last_recompute_ms,
            "buffer_version": -1 if snap is None else snap.version,
            "log_records": self.log.records,
            "refused": self.chunks.counts()["refused"] + self.requests_rx.counts()["refused"],
            **{k: v for k, v in self.counters.items()},
        }
        if snap is not None:
            values["ess_frac_policy"] = snap.samplers["policy"].stats.ess_fraction
            values["ess_frac_value"] = snap.samplers["value"].stats.ess_fraction
        return (-1 if snap is None else snap.version), values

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
