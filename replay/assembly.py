"""From the actors' chunks to on-policy batches (the replay server's side).

Rows keep their arrival order; ``replaymath.wire`` derives ``seg_end`` from the rows, the
same way here and in the learner.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ppor.protocol.messages import OnPolicyBatch, RolloutChunk

_ROW_FIELDS = (
    "obs",
    "next_obs",
    "action",
    "reward",
    "terminated",
    "truncated",
    "logp_mu",
    "policy_version",
    "episode_id",
)


@dataclass
class BatchAssembler:
    """Cuts the stream of accepted chunks into batches of exactly ``batch_size`` rows."""

    batch_size: int
    actors: list[str] = field(default_factory=list)
    next_batch_id: int = 0
    total_transitions: int = 0
    _pending: list[tuple[int, RolloutChunk, int]] = field(
        default_factory=list
    )  # (actor, chunk, start)
    _pending_rows: int = 0

    def add(self, chunk: RolloutChunk) -> list[OnPolicyBatch]:
        """Queue a chunk; returns the batches it completed (usually none or one)."""
        if chunk.actor_id not in self.actors:
            self.actors.append(chunk.actor_id)
        self._pending.append((self.actors.index(chunk.actor_id), chunk, 0))
        self._pending_rows += len(chunk)
        self.total_transitions += len(chunk)
        out = []
        while self._pending_rows >= self.batch_size:
            out.append(self._cut())
        return out

    def _cut(self) -> OnPolicyBatch:
        need = self.batch_size
        parts: dict[str, list[np.ndarray]] = {f: [] for f in _ROW_FIELDS}
        actor_idx: list[np.ndarray] = []
        while need > 0:
            a, chunk, start = self._pending[0]
            take = min(need, len(chunk) - start)
            for f in _ROW_FIELDS:
                parts[f].append(getattr(chunk, f)[start : start + take])
            actor_idx.append(np.full(take, a, np.int32))
            need -= take
            if start + take == len(chunk):
                self._pending.pop(0)
            else:
                self._pending[0] = (a, chunk, start + take)
        self._pending_rows -= self.batch_size
        arrays = {f: np.concatenate(v) for f, v in parts.items()}
        msg = OnPolicyBatch(
            batch_id=self.next_batch_id,
            total_transitions=self.total_transitions - self._pending_rows,
            actors=list(self.actors),
            actor_index=np.concatenate(actor_idx),
            **arrays,
        )
        self.next_batch_id += 1
        return msg

    @property
    def pending_rows(self) -> int:
        return self._pending_rows
