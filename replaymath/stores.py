"""What the replay server keeps for a learner family, as plain settings.

Contract: a family names its store by one of these types (the learner's family object makes
it from its config, see ``learner.families``); the replay server builds the store of that
type (``replay.stores``), and holds nothing family-specific itself. They live here, below
both processes, because the learner's side makes them and the replay's side reads them.

- ``BatchStoreConfig``: PPO and PPO with Replay. Chunks are cut into on-policy batches of
  ``batch_size`` rows the learner pulls (the newest ``keep_batches`` kept), and each batch
  joins the FIFO buffer R of ``buffer_size`` transitions, recomputed with every new weights
  version (``recompute``, unless the weights carry the learner's own settings).
- ``FifoStoreConfig``: SAC. A uniform FIFO of ``capacity`` single transitions, answered with
  uniform draws; no batches, no recompute.
"""

from __future__ import annotations

from dataclasses import dataclass

from ppor.replaymath.recompute import RecomputeConfig


@dataclass(frozen=True)
class BatchStoreConfig:
    batch_size: int = 2000
    buffer_size: int = 8000
    recompute: RecomputeConfig = RecomputeConfig()
    keep_batches: int = 64  # assembled batches kept for the learner to pull


@dataclass(frozen=True)
class FifoStoreConfig:
    capacity: int = 1_000_000  # transitions the FIFO keeps

    def __post_init__(self) -> None:
        if self.capacity < 1:
            raise ValueError("the FIFO must hold at least one transition")


StoreConfig = BatchStoreConfig | FifoStoreConfig
