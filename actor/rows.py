"""Where the RT loop's rows go: into chunks in this process, or through a shared ring.

The loop hands every transition to a `Rollouts` with one non-blocking `write` per cycle,
saying whether the row ends its chunk (episode end, `chunk_max` rows, a lockstep batch
boundary); `finish` closes a chunk after its last row was written (a stop). Both
implementations number chunks from a base and keep what they cannot hand over yet in
`held`, in order, so the loop can hold at the next episode boundary (backpressure) and no
row is ever dropped:

- `ChunkWriter` fills a chunk's preallocated arrays and puts the finished `RolloutChunk` in
  an in-process outbox (tests, the serial path);
- `RingRollouts` writes each row into a `RowRing` in shared memory, tagged with its chunk's
  seq and a flag: END (this row ends the chunk) or SEAL (no data: the chunk before it
  ended). `ChunkAssembler`, in the bus process, turns those rows back into exactly the
  chunks `ChunkWriter` would have made (same boundaries, seqs, episode ids and rows) and
  releases ring rows only once the outbox took their chunk: a full outbox fills the ring,
  which holds the loop.
"""

from __future__ import annotations

import collections
import logging
import struct
import time
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ppor.actor.histogram import Histogram
from ppor.ipc.ring import Field, RowRing
from ppor.protocol.messages import RolloutChunk

log = logging.getLogger("ppor.actor.rows")

END, SEAL = 1, 2  # flags of a ring row


def row_fields(obs_dim: int, act_dim: int) -> list[Field]:
    """The ring row of one transition: the scalars first and adjacent (one `struct` call
    writes them all), then the arrays."""
    return [
        ("chunk_seq", "<i8", ()),
        ("policy_version", "<i8", ()),
        ("episode_id", "<i8", ()),
        ("reward", "<f4", ()),
        ("logp_mu", "<f4", ()),
        ("terminated", "|b1", ()),
        ("truncated", "|b1", ()),
        ("flags", "u1", ()),
        ("obs", "<f4", (obs_dim,)),
        ("next_obs", "<f4", (obs_dim,)),
        ("action", "<f4", (act_dim,)),
    ]


_SCALARS = struct.Struct("<qqqff??B")  # chunk_seq ... flags, as laid out by row_fields
SAMPLE_EVERY = 8  # rows between two timed writes (timing costs about what it measures)


class Outbox(Protocol):
    """Where finished chunks go; `put` must never block and says False when full."""

    def put(self, chunk: RolloutChunk) -> bool: ...


class Rollouts(Protocol):
    """What the loop writes its rows to; nothing here may block."""

    chunks: int  # chunks closed so far
    next_seq: int  # the seq of the chunk being filled
    pending: int  # rows in that chunk so far

    @property
    def held(self) -> collections.deque[Any]: ...

    def write(
        self,
        obs: NDArray[Any],
        next_obs: NDArray[Any],
        action: NDArray[Any],
        reward: float,
        terminated: bool,
        truncated: bool,
        logp: float,
        version: int,
        episode: int,
        end: bool,
    ) -> None: ...

    def finish(self) -> None: ...

    def flush(self) -> None: ...


class _Chunk:
    """Preallocated arrays of one chunk being filled."""

    def __init__(self, n: int, obs_dim: int, act_dim: int) -> None:
        self.obs = np.empty((n, obs_dim), np.float32)
        self.next_obs = np.empty((n, obs_dim), np.float32)
        self.action = np.empty((n, act_dim), np.float32)
        self.reward = np.empty(n, np.float32)
        self.terminated = np.zeros(n, np.bool_)
        self.truncated = np.zeros(n, np.bool_)
        self.logp_mu = np.empty(n, np.float32)
        self.policy_version = np.empty(n, np.int64)
        self.episode_id = np.empty(n, np.int64)
        self.n = 0


class ChunkWriter:
    """Rows into chunks in this process; finished chunks to `outbox` (held while it is full)."""

    held_what = "chunks"

    def __init__(
        self,
        outbox: Outbox,
        actor_id: str,
        chunk_max: int,
        obs_dim: int,
        act_dim: int,
        seq_base: int = 0,
    ) -> None:
        self.outbox = outbox
        self.actor_id = actor_id
        self.chunk_max = chunk_max
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.next_seq = seq_base
        self.chunks = 0
        self._chunk = _Chunk(chunk_max, obs_dim, act_dim)
        self._held: collections.deque[RolloutChunk] = collections.deque()

    @property
    def held(self) -> collections.deque[RolloutChunk]:
        return self._held

    @property
    def pending(self) -> int:
        return self._chunk.n

    def write(
        self, obs, next_obs, action, reward, terminated, truncated, logp, version, episode, end
    ) -> None:  # type: ignore[no-untyped-def]
        c = self._chunk
        i = c.n
        c.obs[i] = obs
        c.next_obs[i] = next_obs
        c.action[i] = action
        c.reward[i] = reward
        c.terminated[i] = terminated
        c.truncated[i] = truncated
        c.logp_mu[i] = logp
        c.policy_version[i] = version
        c.episode_id[i] = episode
        c.n = i + 1
        if end or c.n >= self.chunk_max:
            self.finish()

    def finish(self) -> None:
        """Hand the rows collected so far to the outbox (or hold them if it is full)."""
        c = self._chunk
        if c.n == 0:
            return
        n = c.n
        chunk = RolloutChunk(
            actor_id=self.actor_id,
            chunk_seq=self.next_seq,
            obs=c.obs[:n],
            next_obs=c.next_obs[:n],
            action=c.action[:n],
            reward=c.reward[:n],
            terminated=c.terminated[:n],
            truncated=c.truncated[:n],
            logp_mu=c.logp_mu[:n],
            policy_version=c.policy_version[:n],
            episode_id=c.episode_id[:n],
        )
        self.next_seq += 1
        self.chunks += 1
        self._chunk = _Chunk(self.chunk_max, self.obs_dim, self.act_dim)
        if self._held or not self.outbox.put(chunk):
            self._held.append(chunk)

    def flush(self) -> None:
        """Move held chunks to the outbox, oldest first, while it takes them."""
        while self._held and self.outbox.put(self._held[0]):
            self._held.popleft()


class RingRollouts:
    """Rows into a shared `RowRing`, one per cycle (the loop's side; see the module
    docstring). A row the ring has no room for is kept, and so is every row after it,
    until `flush` gets them in; every `SAMPLE_EVERY`th write is timed (`row_write_*_us`)."""

    held_what = "rows"

    def __init__(self, ring: RowRing, seq_base: int = 0) -> None:
        self.ring = ring
        self.next_seq = seq_base
        self.chunks = 0
        self.pending = 0
        self.rows = 0
        self._held: collections.deque[NDArray[Any]] = collections.deque()
        s = ring.scratch
        self._obs, self._next_obs, self._action = s["obs"][0], s["next_obs"][0], s["action"][0]
        # the scalars go in with one struct call (see row_fields)
        self._row = memoryview(s.view(np.uint8))
        at = {name: off for name, (_, off, *_) in ring.dtype.fields.items()}
        self._scalars, self._flags_at = at["chunk_seq"], at["flags"]
        assert at["flags"] - at["chunk_seq"] == _SCALARS.size - 1, "row_fields changed"
        self.write_hist = Histogram(bin_ns=1_000, bins=10_000)  # 1 µs bins up to 10 ms

    @property
    def held(self) -> collections.deque[NDArray[Any]]:
        return self._held

    def write(
        self, obs, next_obs, action, reward, terminated, truncated, logp, version, episode, end
    ) -> None:  # type: ignore[no-untyped-def]
        timed = self.rows % SAMPLE_EVERY == 0
        t0 = time.perf_counter_ns() if timed else 0
        self._obs[:] = obs
        self._next_obs[:] = next_obs
        self._action[:] = action
        flag = END if end else 0
        _SCALARS.pack_into(self._row, self._scalars, self.next_seq, version, episode, reward,
                           logp, terminated, truncated, flag)  # fmt: skip
        self._push()
        self.rows += 1
        if end:
            self.next_seq += 1
            self.chunks += 1
            self.pending = 0
        else:
            self.pending += 1
        if timed:
            self.write_hist.add(time.perf_counter_ns() - t0)

    def finish(self) -> None:
        """Close the chunk whose last row is already written: a SEAL row after it."""
        if self.pending == 0:
            return
        struct.pack_into("<q", self._row, self._scalars, self.next_seq)
        struct.pack_into("<B", self._row, self._flags_at, SEAL)
        self._push()
        self.next_seq += 1
        self.chunks += 1
        self.pending = 0

    def _push(self) -> None:
        if self._held or not self.ring.push():
            self._held.append(self.ring.saved())

    def flush(self) -> None:
        """Push held rows into the ring, oldest first, while it has room."""
        while self._held and self.ring.push(self._held[0]):
            self._held.popleft()

    def stats(self) -> dict[str, float | int]:
        h = self.write_hist
        out: dict[str, float | int] = {"rows_written": self.rows, "rows_held": len(self._held)}
        if h.n:
            p50, p99 = h.quantiles_ms(0.5, 0.99)
            out["row_write_p50_us"], out["row_write_p99_us"] = p50 * 1e3, p99 * 1e3
            out["row_write_max_us"] = h.max_ns / 1e3
        return out


class ChunkAssembler:
    """The bus's side of the ring: complete chunks out of the rows, into `outbox`.

    `pump` reads new rows, cuts them at END/SEAL flags and puts each chunk; a chunk the
    outbox refuses is kept and offered first next time, and its rows stay unreleased, so a
    full outbox fills the ring and never drops a row.
    """

    def __init__(self, ring: RowRing, actor_id: str, outbox: Outbox, read_max: int = 4096) -> None:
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

    def drained(self) -> bool:
        """Every row the loop wrote is in a chunk the outbox took."""
        return self._ready is None and self.ring.head == self.ring.tail

    def stats(self) -> dict[str, int]:
        return {
            "ring_rows_waiting": self.waiting,
            "ring_chunks": self.chunks,
            "ring_refused": self.refused,
        }
