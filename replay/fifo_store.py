"""SAC's replay store: a uniform FIFO of single transitions (``replaymath.uniform``).

Contract: the FIFO is made at the first chunk, of its sizes, and holds ``capacity`` rows;
a chunk of other sizes is refused (said once, counted as ``chunks_unfit``). A
TransitionRequest gets uniform draws and the counts (0 rows asked: only the counts), with
the mean return of the last 100 episodes the chunks ended, since the learner sees no
trajectories. Its lock is held only to copy rows in or out, never across the server's log
write and fsync, so a sampling request never waits for ingest. There are no batches and no
recompute: a SampleRequest is told so.
"""

from __future__ import annotations

import logging
import threading
from collections import defaultdict
from typing import Any

import numpy as np

from ppor.protocol.messages import (
    BatchRequest,
    Encoder,
    Receiver,
    RolloutChunk,
    SampleReply,
    SampleRequest,
    TransitionReply,
    TransitionRequest,
)
from ppor.protocol.transport import Declaration, Transport
from ppor.replay.store import StoreStats
from ppor.replaymath.episodes import EpisodeReturns
from ppor.replaymath.stores import FifoStoreConfig
from ppor.replaymath.uniform import UniformReplay

log = logging.getLogger("ppor.replay")


class FifoStore:
    def __init__(self, cfg: FifoStoreConfig, run: str, counters: defaultdict[str, int]) -> None:
        self.cfg = cfg
        self.counters = counters
        self.fifo: UniformReplay | None = None  # made at the first chunk (its sizes)
        self._lock = threading.Lock()  # the FIFO's rows and counts, nothing else
        self.episodes = EpisodeReturns()
        self.total_transitions = 0
        self._rng = np.random.default_rng()

    # -- chunks -------------------------------------------------------------------------------
    def fits(self, chunk: RolloutChunk) -> bool:
        """Whether the FIFO (made now for the first chunk) holds rows of this chunk's sizes."""
        obs_dim, act_dim = chunk.obs.shape[1], chunk.action.shape[1]
        if self.fifo is None:
            self.fifo = UniformReplay(self.cfg.capacity, obs_dim, act_dim)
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

    def add(self, chunk: RolloutChunk, encoder: Encoder) -> None:
        assert self.fifo is not None  # fits() made it
        done = np.asarray(chunk.terminated) | np.asarray(chunk.truncated)
        self.episodes.add(
            [chunk.actor_id], np.zeros(len(chunk), np.int32), chunk.episode_id, chunk.reward, done
        )
        self.total_transitions += len(chunk)
        with self._lock:
            self.fifo.add(
                chunk.obs,
                chunk.next_obs,
                chunk.action,
                chunk.reward,
                np.asarray(chunk.terminated, np.float32),
            )

    def restored(self) -> str:
        return f"FIFO {len(self.fifo or ())} transitions"

    def open(
        self, transport: Transport, run: str, stop: threading.Event
    ) -> tuple[list[threading.Thread], list[Declaration]]:
        return [], []  # SAC's weights need no recompute here

    # -- queries ------------------------------------------------------------------------------
    def sample(self, req: SampleRequest) -> SampleReply:
        return SampleReply.failure(
            req.request_id, "this replay server serves SAC (uniform transitions), not R"
        )

    def transitions(self, req: TransitionRequest) -> TransitionReply:
        rng = np.random.default_rng(req.seed) if req.seed is not None else self._rng
        rows = None
        with self._lock:
            fifo = self.fifo
            stored, added = (0, 0) if fifo is None else (fifo.size, fifo.added)
            if fifo is not None and req.batch_size and stored:
                rows = fifo.sample(req.batch_size, rng)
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
        return TransitionReply(
            request_id=req.request_id,
            stored=stored,
            added=added,
            episodes=self.episodes.total,
            return_mean_100=mean if mean == mean else None,
            error="empty: no transition stored yet" if req.batch_size and not stored else None,
            **arrays,
        )

    def batch(self, req: BatchRequest) -> bytes | None:
        return None  # no on-policy batches

    # -- stats --------------------------------------------------------------------------------
    def stats(self) -> StoreStats:
        values = {
            "size": 0 if self.fifo is None else len(self.fifo),
            "batches": 0,
            "pending_rows": 0,
            "transitions": self.total_transitions,
            "return_mean_100": self.episodes.mean(),
            "episodes": self.episodes.total,
            "recompute_ms": float("nan"),
            "buffer_version": -1,
        }
        return StoreStats(-1, values, {})  # nothing is recomputed

    def receivers(self) -> dict[str, Receiver[Any]]:
        return {}
