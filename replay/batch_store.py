"""PPO's replay store: on-policy batches, the FIFO buffer R, and its recompute.

Contract: chunks are cut into on-policy batches (``replay.assembly``) the learner pulls, the
newest ``keep_batches`` kept encoded; each batch joins R. On every new weights version R's
ρ, λ'-returns and V-trace are recomputed on a thread of their own, with the learner's
settings and reward scale as its weights carry them, and published as a whole snapshot:
a sample request is answered from the newest finished one, or told it is stale, and never
waits for a recompute. Weights that are not PPO's, or that act non-finitely, are refused.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import OrderedDict, defaultdict
from functools import partial
from typing import Any

import numpy as np

from ppor.policy.architecture import PPO, architecture_of
from ppor.policy.evaluation import evaluate_buffer
from ppor.policy.weights import ActingPolicy, acts_finitely, load_weights, weights_to_agent
from ppor.protocol import keys
from ppor.protocol.messages import (
    BatchRequest,
    Encoder,
    Receiver,
    RolloutChunk,
    SampleReply,
    SampleRequest,
    TransitionReply,
    TransitionRequest,
    Weights,
)
from ppor.protocol.transport import Declaration, Transport
from ppor.replay.assembly import BatchAssembler
from ppor.replay.store import StoreStats
from ppor.replaymath.buffer import ReplayBuffer
from ppor.replaymath.recompute import (
    RecomputeConfig,
    ReplaySnapshot,
    build_snapshot,
    recompute_from_meta,
)
from ppor.replaymath.stores import BatchStoreConfig
from ppor.replaymath.wire import batch_from_message

log = logging.getLogger("ppor.replay")


class BatchStore:
    def __init__(self, cfg: BatchStoreConfig, run: str, counters: defaultdict[str, int]) -> None:
        self.cfg = cfg
        self.counters = counters
        self.buffer = ReplayBuffer(cfg.buffer_size)
        self.assembler = BatchAssembler(cfg.batch_size)
        self._lock = threading.Lock()  # buffer and ready batches
        self._ready: OrderedDict[int, bytes] = OrderedDict()
        self.snapshot: ReplaySnapshot | None = None
        self._agent: ActingPolicy | None = None
        self._weights: queue.Queue[Weights] = queue.Queue(maxsize=1)
        self.weights_rx = Receiver(Weights, run=run, name="weights")
        self.last_recompute_ms = float("nan")
        self._rng = np.random.default_rng()

    # -- chunks -------------------------------------------------------------------------------
    def fits(self, chunk: RolloutChunk) -> bool:
        return True  # the assembler takes rows of any sizes

    def add(self, chunk: RolloutChunk, encoder: Encoder) -> None:
        with self._lock:
            for msg in self.assembler.add(chunk):
                self.buffer.add(batch_from_message(msg))
                self._ready[msg.batch_id] = encoder.encode(msg)
                while len(self._ready) > self.cfg.keep_batches:
                    self._ready.popitem(last=False)

    def restored(self) -> str:
        return f"{self.assembler.next_batch_id} batches, buffer {len(self.buffer)} transitions"

    # -- recompute ----------------------------------------------------------------------------
    def open(
        self, transport: Transport, run: str, stop: threading.Event
    ) -> tuple[list[threading.Thread], list[Declaration]]:
        thread = threading.Thread(
            target=self._recompute_loop, args=(stop,), name="replay-recompute", daemon=True
        )
        return [thread], [transport.subscribe(keys.weights(run), self._on_weights)]

    def _on_weights(self, key: str, payload: bytes) -> None:
        got = self.weights_rx.receive(payload, key)
        if got is None:
            return
        try:
            self._weights.get_nowait()  # only the newest version matters
        except queue.Empty:
            pass
        self._weights.put_nowait(got.msg)

    def _recompute_loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                w = self._weights.get(timeout=0.1)
            except queue.Empty:
                continue
            if self.snapshot is not None and w.version <= self.snapshot.version:
                continue
            try:
                if architecture_of(w).family != PPO:
                    raise ValueError("not PPO weights: this server recomputes R for PPO")
                rc, scale = self._recompute_settings(w)
                if self._agent is None:
                    self._agent = weights_to_agent(w)
                else:
                    load_weights(self._agent, w)
                if not acts_finitely(self._agent):
                    raise ValueError("the policy's output is not finite")
            except ValueError as exc:
                log.error("weights v%d refused: %s", w.version, exc)
                self.counters["weights_refused"] += 1
                continue
            with self._lock:
                if len(self.buffer) == 0:
                    continue
                flat, ages = self.buffer.flat(), self.buffer.ages(rc.lambda_decay_every)
            try:
                snap = build_snapshot(
                    flat, ages, partial(evaluate_buffer, self._agent), rc, w.version, scale
                )
            except Exception:  # a bug here must not end the recompute thread
                log.exception("recompute with weights v%d failed", w.version)
                self.counters["recompute_errors"] += 1
                continue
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
    def sample(self, req: SampleRequest) -> SampleReply:
        snap = self.snapshot
        if snap is None:
            return SampleReply.failure(req.request_id, "empty: no recomputed buffer yet")
        if snap.version < req.weights_version:
            return SampleReply.failure(
                req.request_id,
                f"stale: recomputed with v{snap.version}, asked v{req.weights_version}",
                snap.version,
            )
        rng = np.random.default_rng(req.seed) if req.seed is not None else self._rng
        idx = snap.indices(req.kind, req.batch_size, rng)
        ws = snap.samplers[req.kind].stats
        self.counters["samples_served"] += 1
        return SampleReply(
            request_id=req.request_id,
            buffer_version=snap.version,
            ess=ws.ess,
            ess_frac=min(1.0, ws.ess_fraction),
            mean_weight=ws.mean_weight,
            **snap.rows(idx),
        )

    def transitions(self, req: TransitionRequest) -> TransitionReply:
        return TransitionReply(
            request_id=req.request_id,
            stored=0,
            added=0,
            error="this replay server keeps PPO batches (family ppo), not a SAC FIFO",
        )

    def batch(self, req: BatchRequest) -> bytes | None:
        want = req.after + 1
        with self._lock:
            if want in self._ready:
                return self._ready[want]
            if self._ready and want < next(iter(self._ready)):
                oldest = next(iter(self._ready))
                log.warning("learner asked for batch %d; oldest kept is %d", want, oldest)
                return self._ready[oldest]
        return None

    # -- stats --------------------------------------------------------------------------------
    def stats(self) -> StoreStats:
        snap = self.snapshot
        version = -1 if snap is None else snap.version
        values = {
            "size": len(self.buffer),
            "batches": self.assembler.next_batch_id,
            "pending_rows": self.assembler.pending_rows,
            "transitions": self.assembler.total_transitions,
            "recompute_ms": self.last_recompute_ms,
            "buffer_version": version,
        }
        samplers = {}
        if snap is not None:
            samplers["ess_frac_policy"] = snap.samplers["policy"].stats.ess_fraction
            samplers["ess_frac_value"] = snap.samplers["value"].stats.ess_fraction
        return StoreStats(version, values, samplers)

    def receivers(self) -> dict[str, Receiver[Any]]:
        return {"weights": self.weights_rx}
