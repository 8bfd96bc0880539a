"""``ppor replay``: the replay-server process.

It stores the actors' chunks durably (``protocol.chunk_log``) and acknowledges them. For PPO and
PPO with Replay (``family="ppo"``) it cuts them into on-policy batches the learner pulls,
keeps the FIFO buffer R, recomputes ρ, λ'-returns and V-trace over R on every new weights
version, and answers importance-resampled sample requests. Ingest, recompute and the query
handlers run on separate threads, so a recompute never delays an acknowledgement and a
sample request never waits for a recompute: it is answered from the newest finished
snapshot, or told that snapshot is stale.

For SAC (``family="sac"``) it keeps instead a uniform FIFO of single transitions
(``replaymath.uniform``, ``fifo_capacity`` rows, rebuilt from the same durable log on a
restart) and answers TransitionRequests with uniform draws and its counts; there are no
batches and no recompute. The FIFO has its own lock, held only to copy rows in or out, never
across the log's write and fsync, so a sampling request never waits for ingest.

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
from collections import OrderedDict, defaultdict
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from ppor.policy.architecture import architecture_of
from ppor.policy.evaluation import evaluate_buffer
from ppor.policy.weights import acts_finitely, load_weights, weights_to_agent
from ppor.protocol import keys
from ppor.protocol.messages import (
    CONTROL_REPLAY_WINDOW,
    BatchRequest,
    Control,
    Receiver,
    RolloutAck,
    RolloutChunk,
    SampleReply,
    SampleRequest,
    TransitionReply,
    TransitionRequest,
    Weights,
    refusal_counts,
)
from ppor.protocol.node import Node
from ppor.protocol.transport import Transport
from ppor.replay.assembly import BatchAssembler
from ppor.replaymath.buffer import ReplayBuffer
from ppor.replaymath.episodes import EpisodeReturns
from ppor.replaymath.recompute import (
    RecomputeConfig,
    ReplaySnapshot,
    build_snapshot,
    recompute_from_meta,
)
from ppor.replaymath.uniform import UniformReplay
from ppor.replaymath.wire import batch_from_message

log = logging.getLogger("ppor.replay")


@dataclass(frozen=True)
class ReplayServerConfig:
    batch_size: int = 2000
    buffer_size: int = 8000
    recompute: RecomputeConfig = RecomputeConfig()
    keep_batches: int = 64  # assembled batches kept for the learner to pull
    fsync: bool = True
    family: str = "ppo"  # the learner's: ppo (batches, R, recompute) or sac (uniform FIFO)
    fifo_capacity: int = 1_000_000  # sac: transitions the FIFO keeps

    def __post_init__(self) -> None:
        if self.family not in ("ppo", "sac"):
            raise ValueError(f"replay server family {self.family!r} (choose ppo or sac)")
        if self.fifo_capacity < 1:
            raise ValueError("the FIFO must hold at least one transition")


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
        self.requests_rx = Receiver(
            (SampleRequest, BatchRequest, TransitionRequest), run=run, name="request"
        )
        self.sac = cfg.family == "sac"
        self.fifo: UniformReplay | None = None  # sac: made at the first chunk (its sizes)
        self._fifo_lock = threading.Lock()  # the FIFO's rows and counts, nothing else
        self.episodes = EpisodeReturns()  # sac: the learner sees no trajectories
        self.total_transitions = 0
        self.control_rx = Receiver(
            Control, run=run, name="control", replay_window=CONTROL_REPLAY_WINDOW
        )
        self.counters = defaultdict(int)
        self.disk_error = ""  # why the log cannot be written now ("" when it can)
        self.last_recompute_ms = float("nan")
        self._rng = np.random.default_rng()
        self.log = ChunkLog(Path(run_dir) / "replay" / "chunks.log", fsync=cfg.fsync)
        self.node = Node(transport, run, "replay", process_id, self._stats)
        self._restore()
        self._threads = [
            threading.Thread(target=self._ingest_loop, name="replay-ingest", daemon=True),
        ]
        self._decls = [
            transport.subscribe(keys.rollouts(run), self._on_chunk),
            transport.subscribe(keys.control(run, "replay"), self._on_control),
            transport.queryable(keys.sample(run), self._on_sample),
            transport.queryable(keys.batch_query(run), self._on_batch_query),
            transport.queryable(keys.transitions(run), self._on_transitions),
        ]
        if not self.sac:  # SAC's weights need no recompute here
            self._threads.append(
                threading.Thread(target=self._recompute_loop, name="replay-recompute", daemon=True)
            )
            self._decls.append(transport.subscribe(keys.weights(run), self._on_weights))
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
        if n and self.sac:
            log.info("restored %d chunks: FIFO %d transitions", n, len(self.fifo or ()))
        elif n:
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
        """Log (when live), dedup, assemble or add to the FIFO; False for a duplicate, None
        for a chunk the FIFO cannot hold (other sizes than the run's)."""
        with self._lock:
            if self.sac and not self._fits(chunk):
                return None
            dedup = self._dedup[chunk.actor_id]
            if chunk.chunk_seq in dedup:
                return False
            if payload is not None and not self._log(payload):
                return None  # not stored: not acknowledged, and the actor resends it
            dedup.add(chunk.chunk_seq)
            if self.sac:
                self._add_to_fifo(chunk)
                return True
            for msg in self.assembler.add(chunk):
                self.buffer.add(batch_from_message(msg))
                self._ready[msg.batch_id] = self.node.encoder.encode(msg)
                while len(self._ready) > self.cfg.keep_batches:
                    self._ready.popitem(last=False)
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

    def _fits(self, chunk: RolloutChunk) -> bool:
        """Whether the FIFO (made now for the first chunk) holds rows of this chunk's sizes."""
        obs_dim, act_dim = chunk.obs.shape[1], chunk.action.shape[1]
        if self.fifo is None:
            self.fifo = UniformReplay(self.cfg.fifo_capacity, obs_dim, act_dim)
            return True
        if (obs_dim, act_dim) == (self.fifo.obs.shape[1], self.fifo.actions.shape[1]):
            return True
        if not self.counters["chunks_unfit"]:
            log.error(
                "actor %s sends obs %d / act %d; this run's FIFO holds %d / %d: refused",
                chunk.actor_id,
                obs_dim,
                act_dim,
                self.fifo.obs.shape[1],
                self.fifo.actions.shape[1],
            )
        self.counters["chunks_unfit"] += 1
        return False

    def _add_to_fifo(self, chunk: RolloutChunk) -> None:
        assert self.fifo is not None
        done = np.asarray(chunk.terminated) | np.asarray(chunk.truncated)
        self.episodes.add(
            [chunk.actor_id], np.zeros(len(chunk), np.int32), chunk.episode_id, chunk.reward, done
        )
        self.total_transitions += len(chunk)
        with self._fifo_lock:
            self.fifo.add(
                chunk.obs,
                chunk.next_obs,
                chunk.action,
                chunk.reward,
                np.asarray(chunk.terminated, np.float32),
            )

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
                if architecture_of(w).family != "ppo":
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
    def _on_sample(self, payload: bytes) -> bytes | None:
        got = self.requests_rx.receive(payload)
        if got is None or not isinstance(got.msg, SampleRequest):
            return None
        req = got.msg
        snap = self.snapshot
        if self.sac:
            reply = SampleReply.failure(
                req.request_id, "this replay server serves SAC (uniform transitions), not R"
            )
        elif snap is None:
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

    def _on_transitions(self, payload: bytes) -> bytes | None:
        got = self.requests_rx.receive(payload)
        if got is None or not isinstance(got.msg, TransitionRequest):
            return None
        req = got.msg
        if not self.sac:
            reply = TransitionReply(
                request_id=req.request_id,
                stored=0,
                added=0,
                error="this replay server keeps PPO batches (family ppo), not a SAC FIFO",
            )
            return self.node.encoder.encode(reply)
        rng = np.random.default_rng(req.seed) if req.seed is not None else self._rng
        rows = None
        with self._fifo_lock:
            fifo = self.fifo
            stored, added = (0, 0) if fifo is None else (fifo.size, fifo.added)
            if req.batch_size and stored:
                rows = fifo.sample(req.batch_size, rng)  # type: ignore[union-attr]
        arrays = {}
        if rows is not None:
            arrays = dict(
                obs=rows.obs,
                next_obs=rows.next_obs,
                action=rows.actions,
                reward=rows.rewards,
                terminated=rows.terminated > 0.5,
            )
            self.counters["transition_draws"] += 1
        mean = self.episodes.mean()
        reply = TransitionReply(
            request_id=req.request_id,
            stored=stored,
            added=added,
            episodes=self.episodes.total,
            return_mean_100=mean if mean == mean else None,
            error="empty: no transition stored yet" if req.batch_size and not stored else None,
            **arrays,
        )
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
        if self.sac:
            size = 0 if self.fifo is None else len(self.fifo)
            sac = {"return_mean_100": self.episodes.mean(), "episodes": self.episodes.total}
        else:
            size, sac = len(self.buffer), {}
        values = {
            "size": size,
            "batches": self.assembler.next_batch_id,
            "pending_rows": self.assembler.pending_rows,
            "transitions": self.total_transitions if self.sac else self.assembler.total_transitions,
            **sac,
            "recompute_ms": self.last_recompute_ms,
            "buffer_version": -1 if snap is None else snap.version,
            "log_records": self.log.records,
            "disk_error": self.disk_error or "none",
            **refusal_counts(
                {
                    "chunk": self.chunks,
                    "request": self.requests_rx,
                    "weights": self.weights_rx,
                    "control": self.control_rx,
                }
            ),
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
