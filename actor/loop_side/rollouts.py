"""Where the RT loop's rows go: into chunks in this process, or through the shared ring.

The loop hands every transition to a `Rollouts` with one non-blocking `write` per cycle,
saying whether the row ends its chunk (episode end, `chunk_max` rows, a lockstep batch
boundary); `finish` closes a chunk after its last row was written (a stop). Both
implementations number chunks from a base and keep what they cannot hand over yet in
`held`, in order, so the loop can hold at the next episode boundary (backpressure) and no
row is ever dropped:

- `ChunkWriter` fills a chunk's preallocated arrays and puts the finished `RolloutChunk` in
  an in-process outbox (tests, the safety bench);
- `RingRollouts` writes each row into the shared `RowRing` (``actor.shared_memory``),
  tagged with its chunk's seq and a flag: END (this row ends the chunk) or SEAL (no data:
  the chunk before it ended). The bus process's `bus_side.assembler.ChunkAssembler` turns
  those rows back into exactly the chunks `ChunkWriter` would have made.
"""

from __future__ import annotations

import collections
import struct
import time
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ppor.actor.loop_side.histogram import Histogram
from ppor.actor.shared_memory import END, ROW_SCALARS, SEAL
from ppor.ipc.ring import RowRing
from ppor.protocol.messages import RolloutChunk

SAMPLE_EVERY = 8  # rows between two timed writes (timing costs about what it measures)


class Outbox(Protocol):
    """Where finished chunks go; `put` must never block and says False when full."""

    def put(self, chunk: RolloutChunk) -> bool: ...


class Rollouts(Protocol):
    """What the loop writes its rows to; nothing here may block."""

    chunks: int  # chunks closed so far
    next_seq: int  # the seq of the chunk being filled
    pending: int  # rows in that chunk so far
    held_what: str  # what `held` keeps: "chunks" or "rows"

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

    def __init__(
        self, ring: RowRing, seq_base: int = 0, made: NDArray[np.int64] | None = None
    ) -> None:
        """``made``: a one-word view (the block's ``ROWS_MADE``) that every `write` sets to
        the rows made so far, before the row goes anywhere; a private word without one."""
        self.ring = ring
        self._made = np.zeros(1, np.int64) if made is None else made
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
        assert at["flags"] - at["chunk_seq"] == ROW_SCALARS.size - 1, "row_fields changed"
        self.write_hist = Histogram(bin_ns=1_000, bins=10_000)  # 1 µs bins up to 10 ms

    @property
    def held(self) -> collections.deque[NDArray[Any]]:
        return self._held

    def write(
        self, obs, next_obs, action, reward, terminated, truncated, logp, version, episode, end
    ) -> None:  # type: ignore[no-untyped-def]
        timed = self.rows % SAMPLE_EVERY == 0
        t0 = time.perf_counter_ns() if timed else 0
        self.rows += 1
        self._made[0] = self.rows  # first: a row a kill interrupts here was made
        self._obs[:] = obs
        self._next_obs[:] = next_obs
        self._action[:] = action
        flag = END if end else 0
        ROW_SCALARS.pack_into(self._row, self._scalars, self.next_seq, version, episode, reward,
                           logp, terminated, truncated, flag)  # fmt: skip
        self._push()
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
