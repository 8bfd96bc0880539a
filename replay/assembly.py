"""From the actors' chunks to on-policy batches (the replay server's side).

Contract: chunks of any number of actors are cut, in arrival order, into batches of exactly
``batch_size`` rows; no actor is waited for, so a slow or dead actor never stalls a batch.
Every row keeps its actor (``actors[actor_index]``, the actors of that batch only), its
episode id and the weights version that acted it. ``replaymath.wire`` derives ``seg_end``
from the rows, the same way here and in the learner: a segment ends wherever the next row is
another actor's, so no trajectory chains across two actors.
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
    next_batch_id: int = 0
    total_transitions: int = 0
    _pending: list[tuple[RolloutChunk, int]] = field(default_factory=list)  # (chunk, start)
    _pending_rows: int = 0

    def add(self, chunk: RolloutChunk) -> list[OnPolicyBatch]:
        """Queue a chunk; returns the batches it completed (usually none or one)."""
        self._pending.append((chunk, 0))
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
        # Only this batch's actors: a list of every actor ever seen would grow with each
        # restart of a default-id actor until the message limit refused every batch.
        actors: dict[str, int] = {}
        while need > 0:
            chunk, start = self._pending[0]
            take = min(need, len(chunk) - start)
            for f in _ROW_FIELDS:
                parts[f].append(getattr(chunk, f)[start : start + take])
            a = actors.setdefault(chunk.actor_id, len(actors))
            actor_idx.append(np.full(take, a, np.int32))
            need -= take
            if start + take == len(chunk):
                self._pending.pop(0)
            else:
                self._pending[0] = (chunk, start + take)
        self._pending_rows -= self.batch_size
        arrays = {f: np.concatenate(v) for f, v in parts.items()}
        msg = OnPolicyBatch(
            batch_id=self.next_batch_id,
            total_transitions=self.total_transitions - self._pending_rows,
            actors=list(actors),
            actor_index=np.concatenate(actor_idx),
            **arrays,
        )
        self.next_batch_id += 1
        return msg

    @property
    def pending_rows(self) -> int:
        return self._pending_rows
