"""The bus's side of the rollout ring: the loop's rows back into chunks, into the outbox.

The loop writes one ring row per cycle (``actor.shared_memory``: END and SEAL flags, each
row tagged with its chunk's seq); `ChunkAssembler` turns them back into exactly the chunks
the in-process `loop_side.rollouts.ChunkWriter` would have made (same boundaries, seqs,
episode ids and rows) and releases ring rows only once the outbox took their chunk: a full
outbox fills the ring, which holds the loop.
"""

from __future__ import annotations

import logging

import numpy as np

from ppor.actor.bus_side.outbox import ReliableOutbox
from ppor.actor.shared_memory import END, SEAL
from ppor.ipc.ring import RowRing
from ppor.protocol.messages import RolloutChunk

log = logging.getLogger("ppor.actor.assembler")


class ChunkAssembler:
    """The bus's side of the ring: complete chunks out of the rows, into `outbox`.

    `pump` reads new rows, cuts them at END/SEAL flags and puts each chunk; a chunk the
    outbox refuses is kept and offered first next time, and its rows stay unreleased, so a
    full outbox fills the ring and never drops a row.
    """

    def __init__(
        self, ring: RowRing, actor_id: str, outbox: ReliableOutbox, read_max: int = 4096
    ) -> None:
        self.ring = ring
        self.actor_id = actor_id
        self.outbox = outbox
        self.read_max = read_max
        self._rows = np.zeros(0, ring.dtype)  # read, not yet cut into a chunk
        self._ready: tuple[RolloutChunk, int] | None = None  # refused once: (chunk, rows)
        self.chunks = 0
        self.rows = 0
        self.refused = 0
        self.seq_errors = 0

    @property
    def waiting(self) -> int:
        """Rows read or in the ring that are not yet in an accepted chunk."""
        return self.ring.head - self.ring.tail

    def pump(self) -> int:
        """Hand every complete chunk to the outbox while it takes them; chunks handed."""
        new = self.ring.read_new(self.read_max)
        if len(new):
            self._rows = np.concatenate([self._rows, new]) if len(self._rows) else new
        handed = 0
        while True:
            if self._ready is None:
                self._ready = self._cut()
                if self._ready is None:
                    return handed
            chunk, used = self._ready
            if chunk is not None and not self.outbox.put(chunk):
                self.refused += 1
                return handed
            self._ready = None
            self._rows = self._rows[used:]
            self.ring.release(used)
            if chunk is not None:
                handed += 1
                self.chunks += 1
                self.rows += len(chunk)

    def _cut(self) -> tuple[RolloutChunk | None, int] | None:
        rows = self._rows
        ends = np.flatnonzero(rows["flags"] & (END | SEAL))
        if len(ends) == 0:
            return None
        j = int(ends[0])
        n = j + 1 if rows["flags"][j] & END else j
        if n == 0:  # a seal with no rows before it: nothing to send
            return None, j + 1
        part = rows[:n]
        seq = int(part["chunk_seq"][0])
        if np.any(part["chunk_seq"] != seq) or (
            rows["flags"][j] & SEAL and rows["chunk_seq"][j] != seq
        ):
            self.seq_errors += 1
            log.error("ring rows of chunk %d carry other chunk seqs (a bug): sent as one", seq)
        chunk = RolloutChunk(
            actor_id=self.actor_id,
            chunk_seq=seq,
            obs=np.ascontiguousarray(part["obs"]),
            next_obs=np.ascontiguousarray(part["next_obs"]),
            action=np.ascontiguousarray(part["action"]),
            reward=np.ascontiguousarray(part["reward"]),
            terminated=np.ascontiguousarray(part["terminated"]),
            truncated=np.ascontiguousarray(part["truncated"]),
            logp_mu=np.ascontiguousarray(part["logp_mu"]),
            policy_version=np.ascontiguousarray(part["policy_version"]),
            episode_id=np.ascontiguousarray(part["episode_id"]),
        )
        return chunk, j + 1

    def rows_in_ring(self) -> int:
        """Data rows the loop put in the ring that are in no chunk the outbox took (the read
        ones without their SEAL rows; unread ones counted whole: a SEAL among them, rarely,
        counts one too many)."""
        read = int(np.count_nonzero((self._rows["flags"] & SEAL) == 0)) if len(self._rows) else 0
        return read + self.ring.head - self.ring.tail - self.ring.unreleased

    def drained(self) -> bool:
        """Every row the loop wrote is in a chunk the outbox took."""
        return self._ready is None and self.ring.head == self.ring.tail

    def stats(self) -> dict[str, int]:
        return {
            "ring_rows_waiting": self.waiting,
            "ring_chunks": self.chunks,
            "ring_refused": self.refused,
        }
