"""Every message of the service: versioned schemas, validated on encode and on receipt.

A message is a dataclass whose fields carry a `Spec` (type, dtype, symbolic shape, range).
`encode` checks a message before it leaves, so a sender's bug fails at the sender; `decode`
applies exactly the same checks to what arrives, so a corrupt, hostile or out-of-date peer
is refused with a stable reason (`MessageError.reason`) and never reaches the algorithm.
`Receiver` and `Inbox` wrap `decode` for process loops: they count and log refusals and
never raise.

Wire layout (one msgpack map)::

    {schema, v, run, sender, seq, t_ns, body: {field: value, ...}}

with ndarrays as `{dtype, shape, data}` (raw little-endian bytes, see `codec`).
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import logging
import math
import re
import threading
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, TypeVar

import numpy as np

from .codec import (
    DEFAULT_LIMITS,
    INT64_MAX,
    INT64_MIN,
    Limits,
    MessageError,
    array_from_wire,
    array_to_wire,
    pack,
    unpack,
)
from .keys import ID_RE, ROLES, SENDER_RE

log = logging.getLogger("ppor.protocol")

Scalar = bool | int | float | str
ROW_DIMS = frozenset({"T", "B", "N"})
PARAM_NAME_RE = re.compile(r"[A-Za-z0-9_.\-/]{1,128}")
FLAT_KEY_RE = re.compile(r"[A-Za-z0-9_.\-/:]{1,128}")


# --------------------------------------------------------------------------------------
# field specs


@dataclass
class _Ctx:
    limits: Limits
    dims: dict[str, int] = field(default_factory=dict)


class Spec:
    """How one field is checked and put on the wire. `check` is shared by encode and decode."""

    def check(self, v: Any, name: str, ctx: _Ctx) -> Any:
        raise NotImplementedError

    def to_wire(self, v: Any) -> Any:
        return v

    def from_wire(self, w: Any, name: str, ctx: _Ctx) -> Any:
        return w


@dataclass(frozen=True)
class Int(Spec):
    lo: int = INT64_MIN
    hi: int = INT64_MAX
    dim: bool = False  # binds a symbolic dimension of the same name (e.g. obs_dim)

    def check(self, v: Any, name: str, ctx: _Ctx) -> int:
        if isinstance(v, np.integer):
            v = int(v)
        if type(v) is not int:
            raise MessageError("bad_type", f"{name}: expected int, got {type(v).__name__}")
        if not self.lo <= v <= self.hi:
            raise MessageError("bad_value", f"{name}={v} outside [{self.lo}, {self.hi}]")
        if self.dim:
            ctx.dims[name] = v
        return v


@dataclass(frozen=True)
class Float(Spec):
    lo: float = -math.inf
    hi: float = math.inf

    def check(self, v: Any, name: str, ctx: _Ctx) -> float:
        if isinstance(v, (np.floating, np.integer)):
            v = v.item()
        if type(v) not in (int, float):
            raise MessageError("bad_type", f"{name}: expected float, got {type(v).__name__}")
        v = float(v)
        if not math.isfinite(v):
            raise MessageError("non_finite", f"{name}={v}")
        if not self.lo <= v <= self.hi:
            raise MessageError("bad_value", f"{name}={v} outside [{self.lo}, {self.hi}]")
        return v


@dataclass(frozen=True)
class Str(Spec):
    text: bool = False  # long free text (error reasons) rather than an id or a name
    pattern: re.Pattern[str] | None = None
    choices: tuple[str, ...] | None = None

    def check(self, v: Any, name: str, ctx: _Ctx) -> str:
        if type(v) is not str:
            raise MessageError("bad_type", f"{name}: expected str, got {type(v).__name__}")
        limit = ctx.limits.max_text_len if self.text else ctx.limits.max_str_len
        if len(v) > limit:
            raise MessageError("too_long", f"{name}: {len(v)} chars > {limit}")
        if self.choices is not None and v not in self.choices:
            raise MessageError("bad_value", f"{name}={v!r} not one of {self.choices}")
        if self.pattern is not None and not self.pattern.fullmatch(v):
            raise MessageError("bad_value", f"{name}={v!r} must match {self.pattern.pattern}")
        return v


@dataclass(frozen=True)
class StrList(Spec):
    item: Str
    min_len: int = 0

    def check(self, v: Any, name: str, ctx: _Ctx) -> list[str]:
        if not isinstance(v, (list, tuple)):
            raise MessageError("bad_type", f"{name}: expected a list of str")
        if not self.min_len <= len(v) <= ctx.limits.max_entries:
            raise MessageError("bad_value", f"{name}: {len(v)} entries")
        return [self.item.check(s, f"{name}[{i}]", ctx) for i, s in enumerate(v)]


@dataclass(frozen=True)
class Arr(Spec):
    """An ndarray of one exact dtype; `dims` are ints or symbols bound across the message."""

    dtype: str
    dims: tuple[str | int, ...]
    min_rows: int = 0
    lo: float | None = None  # every element >= lo (e.g. ids, variances)

    def check(self, v: Any, name: str, ctx: _Ctx) -> np.ndarray:
        if not isinstance(v, np.ndarray):
            raise MessageError("bad_type", f"{name}: expected ndarray, got {type(v).__name__}")
        want = np.dtype(self.dtype)
        if v.dtype != want:
            raise MessageError("bad_dtype", f"{name}: dtype {v.dtype}, expected {want}")
        if v.ndim != len(self.dims):
            raise MessageError("bad_shape", f"{name}: shape {v.shape}, expected {self.dims}")
        if v.size > ctx.limits.max_array_elements:
            raise MessageError("too_many_elements", f"{name}: {v.size} elements")
        for i, (d, n) in enumerate(zip(self.dims, v.shape, strict=True)):
            if isinstance(d, int):
                if n != d:
                    raise MessageError("bad_shape", f"{name}: dim {i} is {n}, expected {d}")
                continue
            bound = ctx.dims.setdefault(d, n)
            if bound != n:
                raise MessageError(
                    "shape_mismatch", f"{name}: {d}={n} but another field has {d}={bound}"
                )
            if d in ROW_DIMS and n > ctx.limits.max_rows:
                raise MessageError("too_many_rows", f"{name}: {d}={n} > {ctx.limits.max_rows}")
        if v.ndim and v.shape[0] < self.min_rows:
            raise MessageError("bad_shape", f"{name}: {v.shape[0]} rows < {self.min_rows}")
        if want.kind == "f" and v.size and not np.isfinite(v).all():
            raise MessageError("non_finite", f"{name}: NaN or inf in array")
        if self.lo is not None and v.size and v.min() < self.lo:
            raise MessageError("bad_value", f"{name}: element below {self.lo}")
        return v

    def to_wire(self, v: np.ndarray) -> Any:
        return array_to_wire(v)

    def from_wire(self, w: Any, name: str, ctx: _Ctx) -> np.ndarray:
        return array_from_wire(w, name, ctx.limits)


@dataclass(frozen=True)
class Opt(Spec):
    """`None` or a value of `inner`."""

    inner: Spec

    def check(self, v: Any, name: str, ctx: _Ctx) -> Any:
        return None if v is None else self.inner.check(v, name, ctx)

    def to_wire(self, v: Any) -> Any:
        return None if v is None else self.inner.to_wire(v)

    def from_wire(self, w: Any, name: str, ctx: _Ctx) -> Any:
        return None if w is None else self.inner.from_wire(w, name, ctx)


@dataclass(frozen=True)
class Flat(Spec):
    """A flat mapping str -> bool | int | float | str (stats, command arguments, metadata)."""

    def check(self, v: Any, name: str, ctx: _Ctx) -> dict[str, Scalar]:
        if not isinstance(v, Mapping):
            raise MessageError("bad_type", f"{name}: expected a mapping")
        if len(v) > ctx.limits.max_entries:
            raise MessageError("too_long", f"{name}: {len(v)} entries")
        key = Str(pattern=FLAT_KEY_RE)
        text = Str(text=True)
        out: dict[str, Scalar] = {}
        for k, x in v.items():
            key.check(k, f"{name} key", ctx)
            if isinstance(x, np.generic):
                x = x.item()
            if type(x) is bool:
                out[k] = x
            elif type(x) is int:
                out[k] = Int().check(x, f"{name}[{k}]", ctx)
            elif type(x) is float:
                out[k] = Float().check(x, f"{name}[{k}]", ctx)
            elif type(x) is str:
                out[k] = text.check(x, f"{name}[{k}]", ctx)
            else:
                raise MessageError("bad_type", f"{name}[{k}]: {type(x).__name__} is not scalar")
        return out


@dataclass(frozen=True)
class Params(Spec):
    """An ordered mapping name -> finite float32 ndarray; the wire keeps the order."""

    def check(self, v: Any, name: str, ctx: _Ctx) -> dict[str, np.ndarray]:
        if not isinstance(v, Mapping):
            raise MessageError("bad_type", f"{name}: expected a mapping name -> ndarray")
        if not 1 <= len(v) <= ctx.limits.max_entries:
            raise MessageError("bad_value", f"{name}: {len(v)} entries")
        key = Str(pattern=PARAM_NAME_RE)
        total = 0
        for k, a in v.items():
            key.check(k, f"{name} name", ctx)
            if not isinstance(a, np.ndarray):
                raise MessageError("bad_type", f"{name}[{k}]: expected ndarray")
            if a.dtype != np.float32:
                raise MessageError("bad_dtype", f"{name}[{k}]: dtype {a.dtype}, expected float32")
            if a.ndim > ctx.limits.max_ndim:
                raise MessageError("bad_shape", f"{name}[{k}]: {a.ndim} dims")
            total += a.size
            if total > ctx.limits.max_array_elements:
                raise MessageError("too_many_elements", f"{name}: {total} elements in all")
            if a.size and not np.isfinite(a).all():
                raise MessageError("non_finite", f"{name}[{k}]: NaN or inf")
        return dict(v)

    def to_wire(self, v: dict[str, np.ndarray]) -> Any:
        return [{"name": k, **array_to_wire(a)} for k, a in v.items()]

    def from_wire(self, w: Any, name: str, ctx: _Ctx) -> dict[str, np.ndarray]:
        if not isinstance(w, list):
            raise MessageError("bad_type", f"{name}: expected a list of named arrays")
        out: dict[str, np.ndarray] = {}
        for i, entry in enumerate(w):
            if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
                raise MessageError("bad_type", f"{name}[{i}]: expected a named array map")
            entry = dict(entry)
            k = entry.pop("name")
            if k in out:
                raise MessageError("bad_value", f"{name}: duplicate parameter {k!r}")
            out[k] = array_from_wire(entry, f"{name}[{k}]", ctx.limits)
        return out


def spec(s: Spec, **kw: Any) -> Any:
    """A dataclass field carrying its wire spec."""
    return field(metadata={"spec": s}, **kw)


ID = Str(pattern=ID_RE)


# --------------------------------------------------------------------------------------
# envelope and message base


@dataclass(frozen=True)
class Envelope:
    """Who sent a message, when (sender's `time.monotonic_ns`), and its place in their stream."""

    schema: str
    version: int
    run: str
    sender: str
    seq: int
    t_ns: int


_ENVELOPE_SPECS: dict[str, Spec] = {
    "schema": Str(),
    "v": Int(0, 2**31),
    "run": ID,
    "sender": Str(pattern=SENDER_RE),
    "seq": Int(0),
    "t_ns": Int(0),
}
WIRE_KEYS = frozenset(_ENVELOPE_SPECS) | {"body"}

SCHEMAS: dict[str, type[Message]] = {}


class Message:
    """Base of every message kind; subclasses set SCHEMA and VERSION and are registered."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int] = 1

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        if "SCHEMA" in cls.__dict__:
            if cls.SCHEMA in SCHEMAS:
                raise TypeError(f"schema {cls.SCHEMA!r} registered twice")
            SCHEMAS[cls.SCHEMA] = cls

    def check(self, ctx: _Ctx) -> None:
        """Cross-field consistency, after every field passed its own spec."""


M = TypeVar("M", bound=Message)


def _specs(cls: type[Message]) -> list[tuple[str, Spec]]:
    cached = cls.__dict__.get("_spec_cache")
    if cached is None:
        cached = [(f.name, f.metadata["spec"]) for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
        cls._spec_cache = cached  # type: ignore[attr-defined]
    return cached


# --------------------------------------------------------------------------------------
# message kinds

_F4, _F8, _I8, _I4, _B1 = "<f4", "<f8", "<i8", "<i4", "|b1"


@dataclass(kw_only=True, eq=False)
class RolloutChunk(Message):
    """T consecutive transitions of one actor; resent until acked, deduplicated by chunk_seq."""

    SCHEMA: ClassVar[str] = "rollout_chunk"
    VERSION: ClassVar[int] = 1

    actor_id: str = spec(ID)
    chunk_seq: int = spec(Int(0))
    obs: np.ndarray = spec(Arr(_F4, ("T", "obs_dim"), min_rows=1))
    next_obs: np.ndarray = spec(Arr(_F4, ("T", "obs_dim")))  # true s', for time-limit bootstrap
    action: np.ndarray = spec(Arr(_F4, ("T", "act_dim")))
    reward: np.ndarray = spec(Arr(_F4, ("T",)))
    terminated: np.ndarray = spec(Arr(_B1, ("T",)))
    truncated: np.ndarray = spec(Arr(_B1, ("T",)))
    logp_mu: np.ndarray = spec(Arr(_F4, ("T",)))  # log mu(a|s) of the acting policy
    policy_version: np.ndarray = spec(Arr(_I8, ("T",), lo=0))  # per row: weights may swap mid-chunk
    episode_id: np.ndarray = spec(Arr(_I8, ("T",), lo=0))

    def __len__(self) -> int:
        return int(self.obs.shape[0])


@dataclass(kw_only=True, eq=False)
class RolloutAck(Message):
    """The replay server has durably stored these chunks: the actor may stop resending them."""

    SCHEMA: ClassVar[str] = "rollout_ack"
    VERSION: ClassVar[int] = 1

    actor_id: str = spec(ID)
    seqs: np.ndarray = spec(Arr(_I8, ("N",), lo=0))
    through: int = spec(Int(-1), default=-1)  # every chunk_seq <= through is stored (-1: none)

    def check(self, ctx: _Ctx) -> None:
        if self.seqs.size == 0 and self.through < 0:
            raise MessageError("inconsistent", "an ack must name seqs or a 'through' prefix")

    def acked(self, chunk_seq: int) -> bool:
        """Whether this ack covers `chunk_seq`."""
        return chunk_seq <= self.through or bool(np.any(self.seqs == chunk_seq))


def weights_digest(params: Mapping[str, np.ndarray]) -> str:
    """blake2b-256 over the manifest (names, dtypes, shapes) and the raw bytes, in order."""
    h = hashlib.blake2b(digest_size=32)
    h.update(pack([[k, a.dtype.str, list(a.shape)] for k, a in params.items()]))
    for a in params.values():
        if a.size:
            h.update(memoryview(np.ascontiguousarray(a)).cast("B"))
    return h.hexdigest()


@dataclass(kw_only=True, eq=False)
class Weights(Message):
    """A policy version the actors can act with: parameters, normaliser state and their hash.

    `digest` is filled on construction; receivers recompute it, so a payload corrupted
    anywhere (or params mutated after construction) is refused as `bad_hash`.
    """

    SCHEMA: ClassVar[str] = "weights"
    VERSION: ClassVar[int] = 1

    version: int = spec(Int(0))
    obs_dim: int = spec(Int(1, 1 << 20, dim=True))
    act_dim: int = spec(Int(1, 1 << 20, dim=True))
    params: dict[str, np.ndarray] = spec(Params())
    norm_mean: np.ndarray = spec(Arr(_F8, ("obs_dim",)))
    norm_var: np.ndarray = spec(Arr(_F8, ("obs_dim",), lo=0.0))
    norm_count: float = spec(Float(0.0))
    meta: dict[str, Scalar] = spec(Flat(), default_factory=dict)  # e.g. architecture, variant
    digest: str = spec(Str(pattern=re.compile(r"[0-9a-f]{64}")), default="")

    def __post_init__(self) -> None:
        if not self.digest and isinstance(self.params, Mapping):
            self.digest = weights_digest(self.params)

    @property
    def manifest(self) -> list[tuple[str, str, tuple[int, ...]]]:
        """(name, dtype, shape) of every parameter, in order."""
        return [(k, a.dtype.str, tuple(a.shape)) for k, a in self.params.items()]

    def check(self, ctx: _Ctx) -> None:
        if weights_digest(self.params) != self.digest:
            raise MessageError("bad_hash", f"weights v{self.version}: digest does not match")


@dataclass(kw_only=True, eq=False)
class OnPolicyBatch(Message):
    """A full on-policy batch B_k, handed by the replay server to the learner.

    Rows are the actors' chunks concatenated in arrival order; `actor_index` points into
    `actors`, so (actor, episode_id) identifies a trajectory even with several actors.
    """

    SCHEMA: ClassVar[str] = "onpolicy_batch"
    VERSION: ClassVar[int] = 1

    batch_id: int = spec(Int(0))
    total_transitions: int = spec(Int(0))  # collected by all actors up to this batch
    actors: list[str] = spec(StrList(ID, min_len=1))
    actor_index: np.ndarray = spec(Arr(_I4, ("T",), min_rows=1, lo=0))
    obs: np.ndarray = spec(Arr(_F4, ("T", "obs_dim")))
    next_obs: np.ndarray = spec(Arr(_F4, ("T", "obs_dim")))
    action: np.ndarray = spec(Arr(_F4, ("T", "act_dim")))
    reward: np.ndarray = spec(Arr(_F4, ("T",)))
    terminated: np.ndarray = spec(Arr(_B1, ("T",)))
    truncated: np.ndarray = spec(Arr(_B1, ("T",)))
    logp_mu: np.ndarray = spec(Arr(_F4, ("T",)))
    policy_version: np.ndarray = spec(Arr(_I8, ("T",), lo=0))
    episode_id: np.ndarray = spec(Arr(_I8, ("T",), lo=0))

    def check(self, ctx: _Ctx) -> None:
        if int(self.actor_index.max()) >= len(self.actors):
            raise MessageError("inconsistent", "actor_index points past the actors list")

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def rows_digest(self) -> str:
        """blake2b-128 of the rows (actors, then every row array in order): what the learner
        logs per batch, so an audit can check its batches against the replay log's."""
        h = hashlib.blake2b(digest_size=16)
        h.update(pack([self.batch_id, [self.actors[i] for i in range(len(self.actors))]]))
        for name in ("actor_index", *_BATCH_ROWS):
            h.update(memoryview(np.ascontiguousarray(getattr(self, name))).cast("B"))
        return h.hexdigest()


_BATCH_ROWS = (
    "obs", "next_obs", "action", "reward", "terminated", "truncated", "logp_mu",
    "policy_version", "episode_id",
)  # fmt: skip


@dataclass(kw_only=True, eq=False)
class BatchRequest(Message):
    """The learner asks for the on-policy batch after ``after`` (pull, so restarts lose none)."""

    SCHEMA: ClassVar[str] = "batch_request"
    VERSION: ClassVar[int] = 1

    after: int = spec(Int(-1))  # the last batch id the learner consumed (-1: none yet)


SAMPLE_KINDS = ("value", "policy")


@dataclass(kw_only=True, eq=False)
class SampleRequest(Message):
    """The learner asks the replay server for one importance-resampled minibatch."""

    SCHEMA: ClassVar[str] = "sample_request"
    VERSION: ClassVar[int] = 1

    request_id: str = spec(ID)
    kind: str = spec(Str(choices=SAMPLE_KINDS))
    batch_size: int = spec(Int(1))
    weights_version: int = spec(Int(-1))  # the learner's; the server says which it recomputed with
    seed: int | None = spec(Opt(Int(0)), default=None)  # reproducible draws in lockstep runs

    def check(self, ctx: _Ctx) -> None:
        if self.batch_size > ctx.limits.max_rows:
            raise MessageError("bad_value", f"batch_size {self.batch_size} > max_rows")


def new_request_id() -> str:
    """A fresh id for a SampleRequest."""
    return uuid.uuid4().hex[:16]


_SAMPLE_ARRAYS = ("obs", "action", "logp_old", "adv", "value_target", "value_old")


@dataclass(kw_only=True, eq=False)
class SampleReply(Message):
    """A resampled minibatch and its weight statistics, or `error` (then no arrays)."""

    SCHEMA: ClassVar[str] = "sample_reply"
    VERSION: ClassVar[int] = 1

    request_id: str = spec(ID)
    buffer_version: int = spec(Int(-1))  # weights version the buffer was recomputed with
    obs: np.ndarray | None = spec(Opt(Arr(_F4, ("B", "obs_dim"), min_rows=1)), default=None)
    action: np.ndarray | None = spec(Opt(Arr(_F4, ("B", "act_dim"))), default=None)
    logp_old: np.ndarray | None = spec(Opt(Arr(_F4, ("B",))), default=None)
    adv: np.ndarray | None = spec(Opt(Arr(_F4, ("B",))), default=None)
    value_target: np.ndarray | None = spec(Opt(Arr(_F4, ("B",))), default=None)
    value_old: np.ndarray | None = spec(Opt(Arr(_F4, ("B",))), default=None)
    ess: float = spec(Float(0.0), default=0.0)
    ess_frac: float = spec(Float(0.0, 1.0 + 1e-6), default=0.0)
    mean_weight: float = spec(Float(0.0), default=0.0)
    error: str | None = spec(Opt(Str(text=True)), default=None)

    @classmethod
    def failure(cls, request_id: str, reason: str, buffer_version: int = -1) -> SampleReply:
        """A reply that carries only an error reason (e.g. 'buffer empty')."""
        return cls(request_id=request_id, buffer_version=buffer_version, error=reason)

    def check(self, ctx: _Ctx) -> None:
        present = [getattr(self, k) is not None for k in _SAMPLE_ARRAYS]
        if self.error is None and not all(present):
            raise MessageError("inconsistent", "a reply without error needs every array")
        if self.error is not None and any(present):
            raise MessageError("inconsistent", "an error reply carries no arrays")


_TRANSITION_ARRAYS = ("obs", "next_obs", "action", "reward", "terminated")


@dataclass(kw_only=True, eq=False)
class TransitionRequest(Message):
    """An off-policy learner (SAC) asks for transitions drawn uniformly from the FIFO.

    ``batch_size`` 0 asks only how many are stored (the learner paces its updates by it).
    """

    SCHEMA: ClassVar[str] = "transition_request"
    VERSION: ClassVar[int] = 1

    request_id: str = spec(ID)
    batch_size: int = spec(Int(0))
    seed: int | None = spec(Opt(Int(0)), default=None)

    def check(self, ctx: _Ctx) -> None:
        if self.batch_size > ctx.limits.max_rows:
            raise MessageError("bad_value", f"batch_size {self.batch_size} > max_rows")


@dataclass(kw_only=True, eq=False)
class TransitionReply(Message):
    """Uniformly drawn transitions (actions as the actors logged them, in the env's units),
    the FIFO's counts, and the actors' episode returns as the server saw them; or ``error``.
    """

    SCHEMA: ClassVar[str] = "transition_reply"
    VERSION: ClassVar[int] = 1

    request_id: str = spec(ID)
    stored: int = spec(Int(0))  # transitions in the FIFO now
    added: int = spec(Int(0))  # transitions ever stored (the learner's data count)
    episodes: int = spec(Int(0), default=0)
    return_mean_100: float | None = spec(Opt(Float()), default=None)  # None: no episode yet
    obs: np.ndarray | None = spec(Opt(Arr(_F4, ("B", "obs_dim"), min_rows=1)), default=None)
    next_obs: np.ndarray | None = spec(Opt(Arr(_F4, ("B", "obs_dim"))), default=None)
    action: np.ndarray | None = spec(Opt(Arr(_F4, ("B", "act_dim"))), default=None)
    reward: np.ndarray | None = spec(Opt(Arr(_F4, ("B",))), default=None)
    terminated: np.ndarray | None = spec(Opt(Arr(_B1, ("B",))), default=None)
    error: str | None = spec(Opt(Str(text=True)), default=None)

    def check(self, ctx: _Ctx) -> None:
        present = [getattr(self, k) is not None for k in _TRANSITION_ARRAYS]
        if any(present) and not all(present):
            raise MessageError("inconsistent", "a reply with rows needs every array")
        if self.error is not None and any(present):
            raise MessageError("inconsistent", "an error reply carries no rows")
        if self.stored > self.added:
            raise MessageError("inconsistent", f"stored {self.stored} > added {self.added}")

    def __len__(self) -> int:
        return 0 if self.reward is None else int(self.reward.shape[0])


@dataclass(kw_only=True, eq=False)
class Stats(Message):
    """Periodic numbers of one process (cycle times, losses, ESS...), for `ppor status`."""

    SCHEMA: ClassVar[str] = "stats"
    VERSION: ClassVar[int] = 1

    role: str = spec(Str(choices=ROLES))
    process_id: str = spec(ID)
    weights_version: int = spec(Int(-1))  # -1: none yet
    values: dict[str, Scalar] = spec(Flat(), default_factory=dict)


CONTROL_COMMANDS = ("stop", "checkpoint", "pause", "resume")
# A Control receiver refuses a replayed command (the same sender and seq, or older than
# its last this many): a captured "pause" sent again must not pause the arm again.
CONTROL_REPLAY_WINDOW = 256


@dataclass(kw_only=True, eq=False)
class Control(Message):
    """An operator command to the processes matching the key it is published on."""

    SCHEMA: ClassVar[str] = "control"
    VERSION: ClassVar[int] = 1

    command: str = spec(Str(choices=CONTROL_COMMANDS))
    args: dict[str, Scalar] = spec(Flat(), default_factory=dict)


# --------------------------------------------------------------------------------------
# encode / decode


@dataclass(frozen=True)
class Received(Generic[M]):
    """A decoded message with its envelope (and the key it came on, when known)."""

    env: Envelope
    msg: M
    key: str = ""

    def __iter__(self) -> Iterator[Any]:
        return iter((self.env, self.msg))


def encode(
    msg: Message,
    *,
    run: str,
    sender: str,
    seq: int,
    t_ns: int | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> bytes:
    """Validate `msg` and serialise it with its envelope; MessageError if it is invalid."""
    cls = type(msg)
    if SCHEMAS.get(getattr(cls, "SCHEMA", "")) is not cls:
        raise MessageError("unknown_schema", f"{cls.__name__} is not a registered message")
    ctx = _Ctx(limits)
    wire: dict[str, Any] = {
        "schema": cls.SCHEMA,
        "v": cls.VERSION,
        "run": run,
        "sender": sender,
        "seq": seq,
        "t_ns": time.monotonic_ns() if t_ns is None else t_ns,
    }
    for k, s in _ENVELOPE_SPECS.items():
        s.check(wire[k], k, ctx)
    body = {}
    for name, s in _specs(cls):
        body[name] = s.to_wire(s.check(getattr(msg, name), name, ctx))
    msg.check(ctx)
    wire["body"] = body
    payload = pack(wire)
    if len(payload) > limits.max_payload_bytes:
        raise MessageError("oversized", f"{len(payload)} B > {limits.max_payload_bytes} B")
    return payload


def decode(
    payload: bytes,
    expected: type[M] | tuple[type[Message], ...] | None,
    *,
    run: str | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> Received[M]:
    """Parse and fully validate a payload; MessageError(reason) on anything unexpected.

    `expected` is the kind (or kinds) the caller accepts, None for any registered kind;
    `run`, when given, refuses messages of another run.
    """
    wire = unpack(payload, limits)
    if not isinstance(wire, dict):
        raise MessageError("not_a_map", "top level is not a map")
    if set(wire) != WIRE_KEYS:
        missing, extra = sorted(WIRE_KEYS - set(wire)), sorted(set(wire) - WIRE_KEYS)
        raise MessageError("bad_envelope", f"missing {missing}, unknown {extra}")
    ctx = _Ctx(limits)
    schema = Str().check(wire["schema"], "schema", ctx)
    cls = SCHEMAS.get(schema)
    if cls is None:
        raise MessageError("unknown_schema", f"schema {schema!r}")
    accepted = expected if isinstance(expected, tuple) else (expected,)
    if expected is not None and cls not in accepted:
        names = [c.SCHEMA for c in accepted]
        raise MessageError("wrong_schema", f"got {schema!r}, expected {names}")
    version = Int().check(wire["v"], "v", ctx)
    if version != cls.VERSION:
        raise MessageError(
            "wrong_version", f"{schema} v{version}, this build speaks v{cls.VERSION}"
        )
    for k, s in _ENVELOPE_SPECS.items():
        s.check(wire[k], k, ctx)
    env = Envelope(schema, version, wire["run"], wire["sender"], wire["seq"], wire["t_ns"])
    if run is not None and env.run != run:
        raise MessageError("wrong_run", f"message of run {env.run!r}, this is {run!r}")
    body = wire["body"]
    if not isinstance(body, dict):
        raise MessageError("bad_type", "body is not a map")
    specs = _specs(cls)
    names = {n for n, _ in specs}
    if missing := names - set(body):
        raise MessageError("missing_field", f"{schema}: missing {sorted(missing)}")
    if extra := set(body) - names:
        raise MessageError("unknown_field", f"{schema}: unknown {sorted(map(str, extra))}")
    kwargs = {n: s.check(s.from_wire(body[n], n, ctx), n, ctx) for n, s in specs}
    msg = cls(**kwargs)
    msg.check(ctx)
    return Received(env, msg)  # type: ignore[arg-type]


class Encoder:
    """Stamps messages of one sender with its run, sender id and a growing sequence number."""

    def __init__(
        self,
        run: str,
        sender: str,
        *,
        start_seq: int | None = None,
        limits: Limits = DEFAULT_LIMITS,
    ) -> None:
        _ENVELOPE_SPECS["run"].check(run, "run", _Ctx(limits))
        _ENVELOPE_SPECS["sender"].check(sender, "sender", _Ctx(limits))
        self.run, self.sender, self.limits = run, sender, limits
        # Default: µs since the epoch, so a restarted sender numbers on above its last
        # session and a receiver's replay window (``Receiver(replay_window=...)``) holds.
        self._seq = time.time_ns() // 1000 if start_seq is None else start_seq
        self._lock = threading.Lock()

    @property
    def next_seq(self) -> int:
        """The sequence number the next message will carry."""
        return self._seq

    def encode(self, msg: Message) -> bytes:
        """Envelope + validate + serialise; MessageError if `msg` is invalid (a sender bug)."""
        with self._lock:
            seq = self._seq
            self._seq += 1
        return encode(msg, run=self.run, sender=self.sender, seq=seq, limits=self.limits)


# --------------------------------------------------------------------------------------
# receiving side for process loops


class Receiver(Generic[M]):
    """`decode` that never raises: refusals are counted per reason and logged (rate-limited).

    One bad peer must not take a process down, and an operator must still see why its
    messages are dropped; `counts()` goes into the process's Stats.
    """

    def __init__(
        self,
        expected: type[M] | tuple[type[Message], ...] | None,
        *,
        run: str | None = None,
        limits: Limits = DEFAULT_LIMITS,
        name: str = "",
        logger: logging.Logger | None = None,
        log_interval_s: float = 5.0,
        replay_window: int = 0,
    ) -> None:
        self.expected, self.run, self.limits = expected, run, limits
        # > 0: refuse, as "replayed", a (sender, seq) among the sender's newest replay_window
        # seqs or below them (commands, where a replay would act twice)
        self.replay_window = replay_window
        self._seen: collections.OrderedDict[str, set[int]] = collections.OrderedDict()
        self._floor: dict[str, int] = {}
        if name:
            self.name = name
        elif isinstance(expected, type):
            self.name = expected.SCHEMA
        else:
            self.name = "messages"
        self.log = logger or log
        self.log_interval_s = log_interval_s
        self.accepted = 0
        self.refused: collections.Counter[str] = collections.Counter()
        self.last_error: MessageError | None = None
        self._lock = threading.Lock()
        self._last_log: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def receive(self, payload: bytes, key: str = "") -> Received[M] | None:
        """The decoded message, or None (counted and logged) if it was refused."""
        try:
            got: Received[M] = decode(payload, self.expected, run=self.run, limits=self.limits)
        except MessageError as e:
            self._refuse(e, key)
            return None
        except Exception as e:  # a decoder bug must not crash the process loop either
            self._refuse(MessageError("internal_error", f"{type(e).__name__}: {e}"), key)
            return None
        if self.replay_window and not self._fresh(got.env.sender, got.env.seq):
            self._refuse(
                MessageError("replayed", f"{got.env.sender} seq {got.env.seq} seen before"), key
            )
            return None
        with self._lock:
            self.accepted += 1
        return Received(got.env, got.msg, key) if key else got

    MAX_SENDERS = 1024  # senders whose window is kept (the least recent is forgotten)

    def _fresh(self, sender: str, seq: int) -> bool:
        """Record (sender, seq); False when it was seen, or is at or below a seq already
        dropped from the window (the window keeps the sender's newest seqs)."""
        with self._lock:
            if seq < self._floor.get(sender, -1):
                return False
            seen = self._seen.get(sender)
            if seen is None:
                seen = self._seen[sender] = set()
                while len(self._seen) > self.MAX_SENDERS:
                    old, _ = self._seen.popitem(last=False)
                    self._floor.pop(old, None)
            self._seen.move_to_end(sender)
            if seq in seen:
                return False
            seen.add(seq)
            if len(seen) > self.replay_window:
                gone = min(seen)
                seen.discard(gone)
                self._floor[sender] = max(self._floor.get(sender, -1), gone + 1)
            return True

    def _refuse(self, e: MessageError, key: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.refused[e.reason] += 1
            self.last_error = e
            last = self._last_log.get(e.reason)
            if last is not None and now - last < self.log_interval_s:
                self._suppressed[e.reason] += 1
                return
            self._last_log[e.reason] = now
            more = self._suppressed.pop(e.reason, 0)
        extra = f" (+{more} more since last report)" if more else ""
        where = f" on {key}" if key else ""
        self.log.warning("refused %s message%s: %s%s", self.name, where, e, extra)

    def counts(self) -> dict[str, int]:
        """{'accepted': n, 'refused': n, 'refused.<reason>': n, ...} for Stats."""
        with self._lock:
            out = {"accepted": self.accepted, "refused": sum(self.refused.values())}
            out.update({f"refused.{r}": n for r, n in sorted(self.refused.items())})
        return out


class Inbox(Generic[M]):
    """A bounded queue of decoded messages fed by a transport callback.

    Pass `inbox.on_sample` to `Transport.subscribe`: it decodes on the transport's thread
    and never raises there; the process loop takes messages with `get`, `drain` or
    `latest` without blocking. When full, the oldest message is dropped (and counted):
    a stale message is worth less than a fresh one, and rollouts are resent until acked.
    """

    def __init__(self, receiver: Receiver[M], maxsize: int = 1024) -> None:
        self.receiver = receiver
        self.dropped = 0
        self._q: collections.deque[Received[M]] = collections.deque(maxlen=maxsize)
        self._cv = threading.Condition()

    def on_sample(self, key: str, payload: bytes) -> None:
        """Transport callback: decode, validate, enqueue; refusals are counted, not raised."""
        got = self.receiver.receive(payload, key)
        if got is None:
            return
        with self._cv:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append(got)
            self._cv.notify()

    def get(self, timeout: float | None = 0.0) -> Received[M] | None:
        """The oldest message, waiting up to `timeout` s (0: don't wait, None: forever)."""
        with self._cv:
            if not self._q and timeout != 0.0:
                self._cv.wait_for(lambda: bool(self._q), timeout)
            return self._q.popleft() if self._q else None

    def drain(self, max_items: int | None = None) -> list[Received[M]]:
        """Every queued message (up to `max_items`), oldest first, without waiting."""
        with self._cv:
            n = len(self._q) if max_items is None else min(max_items, len(self._q))
            return [self._q.popleft() for _ in range(n)]

    def latest(self) -> Received[M] | None:
        """The newest message, discarding older ones (e.g. weights: only the last counts)."""
        with self._cv:
            got = self._q[-1] if self._q else None
            self._q.clear()
            return got

    def __len__(self) -> int:
        return len(self._q)


def refusal_counts(receivers: dict[str, Receiver[Any]]) -> dict[str, int]:
    """`refused` in all, and `refused.<what>.<reason>` for each receiver's refusals."""
    out = {"refused": 0}
    for name, r in receivers.items():
        for reason, n in r.counts().items():
            if reason.startswith("refused."):
                out[f"refused.{name}.{reason[8:]}"] = n
            elif reason == "refused":
                out["refused"] += n
    return out
