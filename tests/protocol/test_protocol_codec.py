"""Round trips of every message kind: arrays come back bit-exact, dtype-exact, zero-copy."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from ppor.protocol import codec
from ppor.protocol.messages import (
    SCHEMAS,
    BatchRequest,
    Control,
    Encoder,
    Message,
    OnPolicyBatch,
    Received,
    RolloutAck,
    RolloutChunk,
    SampleReply,
    SampleRequest,
    Stats,
    TransitionReply,
    TransitionRequest,
    Weights,
    decode,
    encode,
    new_request_id,
)

RUN = "test-run"


def make_chunk(t: int = 7, obs_dim: int = 13, act_dim: int = 4, seed: int = 0) -> RolloutChunk:
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((t, obs_dim), dtype=np.float32)
    obs[0, 0] = -0.0  # bit-exactness: the sign of zero and a denormal must survive
    obs[-1, -1] = np.float32(1e-45)
    return RolloutChunk(
        actor_id="sim-0",
        chunk_seq=41,
        obs=obs,
        next_obs=rng.standard_normal((t, obs_dim), dtype=np.float32),
        action=rng.uniform(-1, 1, (t, act_dim)).astype(np.float32),
        reward=rng.standard_normal(t, dtype=np.float32),
        terminated=rng.random(t) < 0.1,
        truncated=rng.random(t) < 0.2,
        logp_mu=-rng.random(t, dtype=np.float32),
        policy_version=np.full(t, 3, np.int64),
        episode_id=np.arange(t, dtype=np.int64) // 3,
    )


def make_weights(obs_dim: int = 13, act_dim: int = 4, version: int = 5) -> Weights:
    rng = np.random.default_rng(1)
    params = {
        "pi.0.weight": rng.standard_normal((64, obs_dim), dtype=np.float32),
        "pi.0.bias": np.zeros(64, np.float32),
        "pi.2.weight": rng.standard_normal((act_dim, 64), dtype=np.float32),
        "log_std": np.full(act_dim, -0.5, np.float32),
    }
    return Weights(
        version=version,
        obs_dim=obs_dim,
        act_dim=act_dim,
        params=params,
        norm_mean=rng.standard_normal(obs_dim),
        norm_var=rng.random(obs_dim) + 0.1,
        norm_count=1234.0,
        meta={"hidden": "64,64", "activation": "tanh", "iteration": 5, "dense": True},
    )


def make_batch(t: int = 10) -> OnPolicyBatch:
    c = make_chunk(t)
    return OnPolicyBatch(
        batch_id=2,
        total_transitions=4000,
        actors=["sim-0", "sim-1"],
        actor_index=(np.arange(t) % 2).astype(np.int32),
        **{
            f: getattr(c, f)
            for f in (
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
        },
    )


def make_reply(b: int = 6) -> SampleReply:
    rng = np.random.default_rng(2)
    return SampleReply(
        request_id="abc123",
        buffer_version=4,
        obs=rng.standard_normal((b, 13), dtype=np.float32),
        action=rng.standard_normal((b, 4), dtype=np.float32),
        logp_old=rng.standard_normal(b, dtype=np.float32),
        adv=rng.standard_normal(b, dtype=np.float32),
        value_target=rng.standard_normal(b, dtype=np.float32),
        value_old=rng.standard_normal(b, dtype=np.float32),
        ess=3.5,
        ess_frac=0.58,
        mean_weight=1.02,
    )


def make_transitions(b: int = 5) -> TransitionReply:
    rng = np.random.default_rng(3)
    return TransitionReply(
        request_id="t1",
        stored=900,
        added=1200,
        episodes=12,
        return_mean_100=-3.25,
        obs=rng.standard_normal((b, 8), dtype=np.float32),
        next_obs=rng.standard_normal((b, 8), dtype=np.float32),
        action=rng.uniform(-1, 1, (b, 2)).astype(np.float32),
        reward=rng.standard_normal(b, dtype=np.float32),
        terminated=rng.random(b) < 0.3,
    )


def all_messages() -> list[Message]:
    return [
        make_chunk(),
        make_chunk(t=1, obs_dim=1, act_dim=1),
        RolloutAck(actor_id="sim-0", seqs=np.array([3, 4, 7], np.int64)),
        RolloutAck(actor_id="sim-0", seqs=np.zeros(0, np.int64), through=12),
        make_weights(),
        make_batch(),
        SampleRequest(request_id=new_request_id(), kind="policy", batch_size=64, weights_version=4),
        SampleRequest(request_id="r1", kind="value", batch_size=1, weights_version=-1, seed=7),
        make_reply(),
        SampleReply.failure("abc123", "buffer empty", buffer_version=-1),
        Stats(
            role="actor",
            process_id="sim-0",
            weights_version=4,
            values={"cycle_p99_ms": 0.41, "overruns": 0, "env": "ur5-sim", "paused": False},
        ),
        Control(command="stop"),
        Control(command="checkpoint", args={"path": "runs/x/ckpt", "tag": 3}),
        BatchRequest(after=-1),
        BatchRequest(after=41),
        TransitionRequest(request_id="t1", batch_size=256, seed=3),
        TransitionRequest(request_id="t2", batch_size=0),
        make_transitions(),
        TransitionReply(request_id="t2", stored=0, added=0),  # counts only
        TransitionReply(request_id="t3", stored=0, added=0, error="empty"),
    ]


def assert_same(a: Message, b: Message) -> None:
    """Field-by-field equality; arrays must be bit-identical with the same dtype and shape."""
    assert type(a) is type(b)
    for f in dataclasses.fields(a):  # type: ignore[arg-type]
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray), f.name
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert x.tobytes() == y.tobytes(), f.name
        elif isinstance(x, dict) and x and isinstance(next(iter(x.values())), np.ndarray):
            assert list(x) == list(y), f.name  # order is part of the manifest
            for k in x:
                assert x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes(), k
                assert x[k].shape == y[k].shape, k
        else:
            assert x == y, f.name


@pytest.mark.parametrize("msg", all_messages(), ids=lambda m: type(m).__name__)
def test_round_trip_every_kind(msg: Message) -> None:
    payload = encode(msg, run=RUN, sender="learner/l0", seq=9, t_ns=123)
    got = decode(payload, type(msg), run=RUN)
    assert isinstance(got, Received)
    env, back = got
    assert (env.schema, env.version) == (type(msg).SCHEMA, type(msg).VERSION)
    assert (env.run, env.sender, env.seq, env.t_ns) == (RUN, "learner/l0", 9, 123)
    assert_same(msg, back)


def test_every_registered_kind_is_covered() -> None:
    assert {type(m) for m in all_messages()} == set(SCHEMAS.values())


def test_decode_is_zero_copy_and_read_only() -> None:
    c = make_chunk(t=2000)
    back = decode(encode(c, run=RUN, sender="actor/a", seq=0), RolloutChunk).msg
    for name in ("obs", "action", "terminated", "policy_version"):
        a = getattr(back, name)
        assert not a.flags.writeable  # a view of the received bytes, not a copy
        assert not a.flags.owndata
        base = a
        while isinstance(base, np.ndarray):
            base = base.base
        assert isinstance(base, bytes)
    with pytest.raises(ValueError):
        back.obs[0, 0] = 1.0


def test_weights_hash_and_manifest() -> None:
    w = make_weights()
    assert len(w.digest) == 64
    assert w.manifest[0] == ("pi.0.weight", "<f4", (64, 13))
    back = decode(encode(w, run=RUN, sender="learner/l0", seq=1), Weights).msg
    assert back.digest == w.digest and back.manifest == w.manifest


def test_encoder_stamps_sequence_and_monotonic_time() -> None:
    enc = Encoder(RUN, "actor/sim-0", start_seq=5)
    t0 = time.monotonic_ns()
    envs = [decode(enc.encode(Control(command="pause")), Control).env for _ in range(3)]
    assert [e.seq for e in envs] == [5, 6, 7] and enc.next_seq == 8
    assert all(t0 <= e.t_ns <= time.monotonic_ns() for e in envs)
    assert {e.sender for e in envs} == {"actor/sim-0"}


def test_decode_any_kind() -> None:
    payload = encode(Control(command="resume"), run=RUN, sender="status", seq=0)
    assert isinstance(decode(payload, None).msg, Control)
    assert isinstance(decode(payload, (Stats, Control)).msg, Control)


def test_never_pickle() -> None:
    """An object ndarray cannot be put on the wire at all."""
    with pytest.raises(codec.MessageError) as e:
        codec.array_to_wire(np.array([object()], dtype=object))
    assert e.value.reason == "bad_dtype"
    with pytest.raises(TypeError):
        codec.pack({"x": object()})


@pytest.mark.parametrize("dtype", ["<f4", "<f8", "<i4", "<i8", "|u1", "|b1"])
def test_codec_arrays_all_dtypes(dtype: str) -> None:
    a = (np.arange(24) % 2).astype(dtype).reshape(2, 3, 4)
    back = codec.array_from_wire(codec.unpack(codec.pack(codec.array_to_wire(a))), "a")
    assert back.dtype == a.dtype and back.shape == a.shape and back.tobytes() == a.tobytes()


def test_codec_non_contiguous_big_endian_and_empty() -> None:
    a = np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2]  # strided view
    back = codec.array_from_wire(codec.unpack(codec.pack(a)), "a")
    assert np.array_equal(back, a)
    be = np.arange(5, dtype=">f8")
    back = codec.array_from_wire(codec.unpack(codec.pack(be)), "be")
    assert back.dtype == np.dtype("<f8") and np.array_equal(back, be)
    empty = np.zeros((0, 3), np.float32)
    back = codec.array_from_wire(codec.unpack(codec.pack(empty)), "e")
    assert back.shape == (0, 3)


def test_encode_speed_smoke() -> None:
    """A 2000x13 chunk and a weights message encode+decode in well under a control cycle."""
    c, w = make_chunk(t=2000), make_weights()
    t0 = time.perf_counter()
    for _ in range(20):
        decode(encode(c, run=RUN, sender="actor/a", seq=0), RolloutChunk)
        decode(encode(w, run=RUN, sender="learner/l", seq=0), Weights)
    per_pair_ms = (time.perf_counter() - t0) / 20 * 1e3
    assert per_pair_ms < 40.0  # generous: shared 2-core CI; measured ~1 ms
