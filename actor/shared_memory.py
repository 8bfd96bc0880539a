"""The shared-memory contract of the actor's two processes: what is where, who writes it, when.

The actor is two processes on one host (``actor.loop_side``: the real-time loop;
``actor.bus_side``: Zenoh, weights feeder, outbox). They share nothing but what this module
lays out, and every word, record and row in it has exactly one writer:

- the block (:class:`ActorBlock`), created by the loop's process for its env's dimensions
  before it starts the bus, attached by the bus; removed by its creator at exit:

  - header (the creator, once, at create; an attach checks magic, version and stats size):
    magic, layout version, obs/act dims, ring capacity, stats size;
  - bus words (the bus, any time; the loop reads them once per cycle): ``STOP`` and
    ``PAUSED`` (Control commands, SIGTERM of the bus), ``WEIGHTS_GEN`` (the newest weights
    generation, set after its first version is in), ``BUS_PID``, and the outbox's
    ``ACKED``/``UNACKED``/``OUTBOX_LEN``/``SENT`` counters (every pump, about 5 ms);
  - loop words (the loop): ``LOOP_GEN``, the generation it uses (when it attaches one; the
    bus then removes the older segments); ``ROWS_MADE``, the rows it has made this session
    (each cycle's row, stored as the first thing `RingRollouts.write` does, before the row
    goes into the ring or, when the ring is full, into the loop's own held list: a row a
    SIGKILL interrupts mid-write is counted, so the word is exact once the loop is dead).
    It is one store per cycle, no allocation, no I/O. The block does not outlive the
    actor's processes, so with ``--audit`` the bus copies the word into a file
    (``bus_side.loop_rows``) for ``bench chaos`` to read afterwards;
  - ``stats``: a :class:`~ppor.ipc.seqlock.SeqlockRecord` of the loop's numbers in the fixed
    order of :data:`LOOP_STATS` (NaN: absent), written about once a second by the loop
    process's stats thread (never by the loop itself), read by the bus for its Stats;
  - ``ring``: a :class:`~ppor.ipc.ring.RowRing` of :func:`row_fields` rows, one written per
    cycle by the loop (the head), read and released by the bus (the tail) once its chunk is
    in the outbox. A row's ``flags`` say ``END`` (this row ends its chunk) or ``SEAL`` (no
    data: the chunk before it ended, after a stop);

- the weights segments (:class:`WeightsSegment`), created by the bus, one per *generation*:
  a generation is one architecture (hidden widths, state-dependent std, log-std floor, the
  parameters' names and shapes). Its header names the architecture (JSON, written once,
  before the generation is announced in ``WEIGHTS_GEN``); its seqlocked record (8-byte
  words, bit-exact) holds one version: version, iteration, the envelope's send time, the
  bus's arrival time, the normaliser (count, mean, var) and every parameter as float32, in
  the manifest's order. The bus overwrites the record with each new version of the same
  architecture (the loop only ever wants the newest) from its feeder's thread; the loop
  copies it out at a cycle boundary, and a torn copy is retried at the next one. The bus
  removes a segment once ``LOOP_GEN`` has passed it, and every one at its exit.

Neither process ever waits on the other through this memory: the loop's per-cycle reads
are a few loads, and its write is one ring row. The pipe between them (``ready``,
``finish``, log records) is never used per cycle.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ppor.ipc.ring import Field, RowRing
from ppor.ipc.segment import Segment
from ppor.ipc.seqlock import SeqlockRecord
from ppor.policy.architecture import ARCH_KEYS

# ---------------------------------------------------------------------------------- ring rows
END, SEAL = 1, 2  # flags of a ring row


def row_fields(obs_dim: int, act_dim: int) -> list[Field]:
    """The ring row of one transition: the scalars first and adjacent (one `struct` call
    writes them all, :data:`ROW_SCALARS`), then the arrays."""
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


ROW_SCALARS = struct.Struct("<qqqff??B")  # chunk_seq ... flags, as laid out by row_fields


# ---------------------------------------------------------------------------------- stats
# the loop's numbers, in record order; (name, integer?)
LOOP_STATS: tuple[tuple[str, bool], ...] = (
    *((k, True) for k in ("cycles", "steps", "episodes", "halts", "chunks", "held", "overruns")),
    ("swaps", True),
    ("actions_non_finite", True),
    ("dt_ms", False),
    *((k, False) for k in ("cycle_mean_ms", "cycle_p99_ms", "cycle_max_ms", "act_p99_ms")),
    *((k, False) for k in ("jitter_p50_ms", "jitter_p99_ms", "jitter_max_ms")),
    *((k, False) for k in ("return_last", "return_mean_100", "success_mean_100")),
    ("policy_version", True),
    ("policy_iteration", True),
    *((f"weights_latency_{q}_ms", False) for q in ("p50", "p99", "max")),
    *((f"weights_arrival_latency_{q}_ms", False) for q in ("p50", "p99", "max")),
    *((f"{k}_wait_s", False) for k in ("weights", "lockstep", "backpressure", "pause")),
    ("wall_s", False),
    ("idle_fraction", False),
    # the shared-memory path's own
    ("rows_written", True),
    ("rows_held", True),
    *((f"row_write_{q}_us", False) for q in ("p50", "p99", "max")),
    ("weights_copies", True),
    *((f"weights_copy_{q}_ms", False) for q in ("mean", "max", "last")),
    ("weights_generation", True),
    ("weights_refused_arch", True),
    ("weights_refused_non_finite", True),
    ("weights_build_ms", False),
    ("stats_thread_ms_max", False),
    ("stats_thread_ms_mean", False),
    ("gc_collections", True),
    ("gc_pause_max_ms", False),
    ("gc_pauses_over_1ms", True),
)
_STATS_AT = {name: i for i, (name, _) in enumerate(LOOP_STATS)}


def encode_stats(values: Mapping[str, Any], out: NDArray[np.float64]) -> NDArray[np.float64]:
    """``values`` into ``out`` in :data:`LOOP_STATS` order (absent ones NaN; others dropped)."""
    out[:] = math.nan
    for k, v in values.items():
        i = _STATS_AT.get(k)
        if i is not None and isinstance(v, (int, float)):
            out[i] = float(v)
    return out


def decode_stats(v: NDArray[np.float64]) -> dict[str, float | int]:
    """The loop's numbers back from a stats record (NaN-free, integers as int)."""
    out: dict[str, float | int] = {}
    for (name, integer), x in zip(LOOP_STATS, v.tolist(), strict=True):
        if x == x:  # not NaN
            out[name] = int(x) if integer else x
    return out


# ---------------------------------------------------------------------------------- the block
# bus words, loop words (indices of 8-byte words in their cache lines)
STOP, PAUSED, WEIGHTS_GEN, BUS_PID, ACKED, UNACKED, OUTBOX_LEN, SENT = range(8)
LOOP_GEN, ROWS_MADE = range(2)


class ActorBlock:
    """The named block of one actor; see the module docstring."""

    MAGIC = 0x31_6B_6C_62_72_6F_70_70  # b"pporblk1", little-endian
    VERSION = 2  # 2: the loop word ROWS_MADE
    _HEAD, _BUS, _LOOP = 0, 64, 128
    _STATS = 192

    def __init__(self, shm: Segment, owner: bool) -> None:
        self.shm = shm
        self.owner = owner
        head = np.frombuffer(shm.buf, np.uint64, 8, 0)
        ours = (self.MAGIC, self.VERSION, len(LOOP_STATS))
        if not owner and (int(head[0]), int(head[1]), int(head[5])) != ours:
            raise ValueError(f"shared memory {shm.name!r} is not an actor block of this build")
        self.obs_dim, self.act_dim, self.ring_rows = (int(x) for x in head[2:5])
        self.bus: NDArray[np.int64] = np.frombuffer(shm.buf, np.int64, 8, self._BUS)
        self.loop: NDArray[np.int64] = np.frombuffer(shm.buf, np.int64, 8, self._LOOP)
        self.stats = SeqlockRecord(shm.buf, self._STATS, len(LOOP_STATS))
        self.ring = RowRing(
            shm.buf,
            self._ring_at(),
            self.ring_rows,
            row_fields(self.obs_dim, self.act_dim),
            create=owner,
        )
        if owner:
            head[5] = len(LOOP_STATS)
            head[0], head[1] = self.MAGIC, self.VERSION

    @classmethod
    def _ring_at(cls) -> int:
        end = cls._STATS + SeqlockRecord.nbytes(len(LOOP_STATS))
        return (end + 63) // 64 * 64

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, ring_rows: int) -> ActorBlock:
        size = cls._ring_at() + RowRing.nbytes(ring_rows, row_fields(obs_dim, act_dim))
        shm = Segment(create=True, size=size)
        head = np.frombuffer(shm.buf, np.uint64, 8, 0)
        head[2:5] = (obs_dim, act_dim, ring_rows)
        del head
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> ActorBlock:
        return cls(Segment(name=name), owner=False)

    @property
    def name(self) -> str:
        return self.shm.name

    def segment_name(self, generation: int) -> str:
        """The name of weights generation ``generation``'s segment."""
        return f"{self.name.lstrip('/')}_w{generation}"

    def read_stats(self) -> dict[str, float | int]:
        """The newest loop numbers (empty before the first)."""
        got = self.stats.read()
        return {} if got is None else decode_stats(got[1])

    def close(self) -> None:
        """Unmap; the owner also removes the name."""
        self.bus = self.loop = None  # type: ignore[assignment]
        self.stats = self.ring = None  # type: ignore[assignment]
        self.shm.close()
        if self.owner:
            self.shm.unlink()


# ---------------------------------------------------------------------------------- weights
Manifest = list[tuple[str, tuple[int, ...]]]

_HDR_WORDS = 8  # magic, generation, obs_dim, act_dim, n_params, json bytes, -, -
_NONE = -1  # an untimed version's send time
_FIXED = 5  # version, iteration, sent_ns, arrived_ns, norm_count


def architecture_meta(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The architecture keys of a Weights message's meta, as they came (parsed by the loop,
    with `ppor.policy.weights.architecture_of`, so there is one parser)."""
    return {k: meta.get(k) for k in ARCH_KEYS}


class WeightsSegment:
    """One generation's segment: its architecture and a seqlocked record of one version."""

    MAGIC = 0x31_77_67_65_73_72_6F_70  # b"porsegw1"

    def __init__(self, shm: Segment, owner: bool) -> None:
        self.shm = shm
        self.owner = owner
        head = np.frombuffer(shm.buf, np.uint64, _HDR_WORDS, 0)
        if int(head[0]) != self.MAGIC:
            raise ValueError(f"shared memory {shm.name!r} is not a weights segment")
        self.generation, self.obs_dim, self.act_dim, self.n_params, text = (
            int(x) for x in head[1:6]
        )
        doc = json.loads(bytes(shm.buf[8 * _HDR_WORDS : 8 * _HDR_WORDS + text]))
        self.arch: dict[str, Any] = doc["arch"]
        self.manifest: Manifest = [(n, tuple(s)) for n, s in doc["manifest"]]
        self.words = _FIXED + 2 * self.obs_dim + (self.n_params + 1) // 2
        self.record = SeqlockRecord(shm.buf, self._record_at(text), self.words, dtype=np.uint64)

    @staticmethod
    def _record_at(text: int) -> int:
        return (8 * _HDR_WORDS + text + 63) // 64 * 64

    @classmethod
    def create(
        cls,
        name: str,
        generation: int,
        obs_dim: int,
        act_dim: int,
        arch: Mapping[str, Any],
        manifest: Manifest,
    ) -> WeightsSegment:
        blob = json.dumps({"arch": dict(arch), "manifest": manifest}).encode()
        n_params = sum(math.prod(s) for _, s in manifest)
        words = _FIXED + 2 * obs_dim + (n_params + 1) // 2
        size = cls._record_at(len(blob)) + SeqlockRecord.nbytes(words)
        shm = Segment(name=name, create=True, size=size)
        head = np.frombuffer(shm.buf, np.uint64, _HDR_WORDS, 0)
        head[1:6] = (generation, obs_dim, act_dim, n_params, len(blob))
        shm.buf[8 * _HDR_WORDS : 8 * _HDR_WORDS + len(blob)] = blob
        head[0] = cls.MAGIC  # last: the header is complete
        del head
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> WeightsSegment:
        return cls(Segment(name=name), owner=False)

    # payload views -------------------------------------------------------------------------
    def unpack(self, words: NDArray[np.uint64]) -> dict[str, Any]:
        """The fields of one record's payload (views into ``words``)."""
        i64, f64 = words.view(np.int64), words.view(np.float64)
        d = self.obs_dim
        sent = int(i64[2])
        return {
            "version": int(i64[0]),
            "iteration": int(i64[1]),
            "sent_ns": None if sent == _NONE else sent,
            "arrived_ns": int(i64[3]),
            "norm_count": float(f64[4]),
            "norm_mean": f64[_FIXED : _FIXED + d],
            "norm_var": f64[_FIXED + d : _FIXED + 2 * d],
            "params": words[_FIXED + 2 * d :].view(np.float32)[: self.n_params],
        }

    def pack(
        self,
        out: NDArray[np.uint64],
        version: int,
        iteration: int,
        sent_ns: int | None,
        arrived_ns: int,
        params: Mapping[str, NDArray[Any]],
        mean: NDArray[Any],
        var: NDArray[Any],
        count: float,
    ) -> NDArray[np.uint64]:
        """One version into ``out`` (``words`` long), parameters in manifest order."""
        i64, f64 = out.view(np.int64), out.view(np.float64)
        d = self.obs_dim
        i64[:4] = (version, iteration, _NONE if sent_ns is None else sent_ns, arrived_ns)
        f64[4] = count
        f64[_FIXED : _FIXED + d] = mean
        f64[_FIXED + d : _FIXED + 2 * d] = var
        flat = out[_FIXED + 2 * d :].view(np.float32)
        at = 0
        for name, shape in self.manifest:
            n = math.prod(shape)
            flat[at : at + n] = params[name].reshape(-1)
            at += n
        return out

    def close(self) -> None:
        """Unmap; the owner also removes the name."""
        self.record = None  # type: ignore[assignment]
        self.shm.close()
        if self.owner:
            self.shm.unlink()
