"""What the replay server asks of the store it holds for its learner's family.

Contract: the server owns the transport, the durable log, deduplication and acks; a store
owns what is kept of the chunks and how the learner's queries are answered. The server calls
``fits`` and then ``add`` under its own lock, in log order (live and on a restart alike), so
a store sees each stored chunk exactly once; ``fits`` refuses a chunk before it is logged.
A store answers every query kind (a kind it does not serve gets a reply that says so, in
the reply's own error field), keeps its own lock for what its query threads read, and
counts its events in the server's ``counters``. ``open`` starts what it runs beside ingest
(PPO's recompute) until ``stop`` is set. ``make_store`` builds the store a
``replaymath.stores`` config names.
"""

from __future__ import annotations

import threading
from collections import defaultdict
from typing import Any, NamedTuple, Protocol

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
from ppor.replaymath.stores import BatchStoreConfig, FifoStoreConfig, StoreConfig


class StoreStats(NamedTuple):
    version: int  # the weights version of the newest recomputed buffer; -1 when none
    values: dict[str, Any]  # first in the server's Stats
    samplers: dict[str, Any]  # last in the server's Stats (empty: no samplers)


class ReplayStore(Protocol):
    def fits(self, chunk: RolloutChunk) -> bool:
        """Whether this chunk can be stored (its sizes); says why once when not."""
        ...

    def add(self, chunk: RolloutChunk, encoder: Encoder) -> None:
        """Keep a new, logged chunk (``encoder``: the server's, for what it pre-encodes)."""
        ...

    def restored(self) -> str:
        """What a restart rebuilt, for the log line."""
        ...

    def open(
        self, transport: Transport, run: str, stop: threading.Event
    ) -> tuple[list[threading.Thread], list[Declaration]]:
        """Threads to start and subscriptions made beside the server's own."""
        ...

    def sample(self, req: SampleRequest) -> SampleReply: ...

    def transitions(self, req: TransitionRequest) -> TransitionReply: ...

    def batch(self, req: BatchRequest) -> bytes | None:
        """The encoded batch after ``req.after``, or None when there is none yet."""
        ...

    def stats(self) -> StoreStats:
        """Its Stats, of one snapshot."""
        ...

    def receivers(self) -> dict[str, Receiver[Any]]:
        """Its own receivers, for the server's refusal counts."""
        ...


def make_store(cfg: StoreConfig, run: str, counters: defaultdict[str, int]) -> ReplayStore:
    """The store ``cfg``'s type names."""
    from ppor.replay.batch_store import BatchStore
    from ppor.replay.fifo_store import FifoStore

    if isinstance(cfg, BatchStoreConfig):
        return BatchStore(cfg, run, counters)
    if isinstance(cfg, FifoStoreConfig):
        return FifoStore(cfg, run, counters)
    raise TypeError(f"no replay store for {type(cfg).__name__}")
