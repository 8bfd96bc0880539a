"""Every kind of bad message is refused with its reason, counted and logged, never raised."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from ppor.protocol.codec import Limits, MessageError
from ppor.protocol.messages import (
    Control,
    Encoder,
    Inbox,
    Receiver,
    RolloutChunk,
    SampleReply,
    Stats,
    TransitionReply,
    Weights,
    decode,
    encode,
)

RUN = "val-run"


def chunk(t: int = 5, **over: Any) -> RolloutChunk:
    f: dict[str, Any] = dict(
        actor_id="a0",
        chunk_seq=1,
        obs=np.ones((t, 3), np.float32),
        next_obs=np.ones((t, 3), np.float32),
        action=np.zeros((t, 2), np.float32),
        reward=np.zeros(t, np.float32),
        terminated=np.zeros(t, bool),
        truncated=np.zeros(t, bool),
        logp_mu=np.zeros(t, np.float32),
        policy_version=np.zeros(t, np.int64),
        episode_id=np.zeros(t, np.int64),
    )
    f.update(over)
    return RolloutChunk(**f)


def weights() -> Weights:
    return Weights(
        version=1,
        obs_dim=3,
        act_dim=2,
        params={"w": np.ones((4, 3), np.float32), "b": np.zeros(4, np.float32)},
        norm_mean=np.zeros(3),
        norm_var=np.ones(3),
        norm_count=10.0,
    )


def payload(msg: Any = None) -> bytes:
    return encode(chunk() if msg is None else msg, run=RUN, sender="actor/a0", seq=3)


def tamper(p: bytes, edit: Callable[[dict[str, Any]], None]) -> bytes:
    """Re-pack a valid payload after editing its wire map (what a buggy peer might send)."""
    wire = msgpack.unpackb(p, raw=False)
    edit(wire)
    return msgpack.packb(wire, use_bin_type=True)


def set_array(field: str, arr: np.ndarray) -> Callable[[dict[str, Any]], None]:
    def edit(w: dict[str, Any]) -> None:
        w["body"][field] = {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}

    return edit


def _flip_param_byte(w: dict[str, Any]) -> None:
    e = w["body"]["params"][0]
    data = bytearray(e["data"])
    data[5] ^= 0x01
    e["data"] = bytes(data)


def _zero_rows(w: dict[str, Any]) -> None:
    """A zero-row chunk cannot even be encoded, so cut every array of a valid one to T=0."""
    for v in w["body"].values():
        if isinstance(v, dict) and "shape" in v:
            v["shape"][0] = 0
            v["data"] = b""


def _rename_param(w: dict[str, Any]) -> None:
    w["body"]["params"][1]["name"] = "bias"


CASES: list[tuple[str, bytes, str]] = [
    ("garbage", b"\xc1\x00\x17", "malformed"),
    ("empty", b"", "malformed"),
    ("truncated", payload()[:-7], "malformed"),
    ("trailing", payload() + b"\x00", "malformed"),
    ("ext type", msgpack.packb(msgpack.ExtType(1, b"x")), "malformed"),
    ("not a map", msgpack.packb([1, 2, 3]), "not_a_map"),
    ("envelope missing", tamper(payload(), lambda w: w.pop("seq")), "bad_envelope"),
    ("envelope extra", tamper(payload(), lambda w: w.update(pickle=b"x")), "bad_envelope"),
    ("unknown schema", tamper(payload(), lambda w: w.update(schema="nope")), "unknown_schema"),
    ("wrong schema", payload(Control(command="stop")), "wrong_schema"),
    ("wrong version", tamper(payload(), lambda w: w.update(v=2)), "wrong_version"),
    ("wrong run", tamper(payload(), lambda w: w.update(run="other")), "wrong_run"),
    ("bad sender", tamper(payload(), lambda w: w.update(sender="a b")), "bad_value"),
    ("negative seq", tamper(payload(), lambda w: w.update(seq=-1)), "bad_value"),
    ("missing field", tamper(payload(), lambda w: w["body"].pop("reward")), "missing_field"),
    ("extra field", tamper(payload(), lambda w: w["body"].update(x=1)), "unknown_field"),
    (
        "T mismatch",
        tamper(payload(), set_array("reward", np.zeros(4, np.float32))),
        "shape_mismatch",
    ),
    (
        "obs_dim mismatch",
        tamper(payload(), set_array("next_obs", np.zeros((5, 4), np.float32))),
        "shape_mismatch",
    ),
    (
        "wrong ndim",
        tamper(payload(), set_array("obs", np.zeros(5, np.float32))),
        "bad_shape",
    ),
    ("wrong dtype", tamper(payload(), set_array("obs", np.zeros((5, 3)))), "bad_dtype"),
    (
        "object dtype",
        tamper(payload(), lambda w: w["body"]["obs"].update(dtype="|O")),
        "bad_dtype",
    ),
    (
        "data length",
        tamper(payload(), lambda w: w["body"]["obs"].update(data=b"\x00" * 59)),
        "size_mismatch",
    ),
    (
        "negative dim",
        tamper(payload(), lambda w: w["body"]["obs"].update(shape=[-5, -3])),
        "bad_shape",
    ),
    (
        "array not a map",
        tamper(payload(), lambda w: w["body"].update(obs=[1.0, 2.0])),
        "bad_type",
    ),
    (
        "bool bytes",
        tamper(payload(), lambda w: w["body"]["terminated"].update(data=b"\x00\x02\x00\x00\x00")),
        "bad_value",
    ),
    (
        "NaN obs",
        tamper(payload(), set_array("obs", np.full((5, 3), np.nan, np.float32))),
        "non_finite",
    ),
    (
        "inf reward",
        tamper(payload(), set_array("reward", np.array([0, 0, np.inf, 0, 0], np.float32))),
        "non_finite",
    ),
    ("empty chunk", tamper(payload(), lambda w: _zero_rows(w)), "bad_shape"),
    ("bool as int", tamper(payload(), lambda w: w["body"].update(chunk_seq=True)), "bad_type"),
    (
        "uint64 overflow",
        tamper(payload(), lambda w: w["body"].update(chunk_seq=2**64 - 1)),
        "bad_value",
    ),
    ("bad actor id", tamper(payload(), lambda w: w["body"].update(actor_id="a/*")), "bad_value"),
    (
        "actor id too long",
        tamper(payload(), lambda w: w["body"].update(actor_id="a" * 300)),
        "too_long",
    ),
    (
        "negative version",
        tamper(payload(), set_array("policy_version", -np.ones(5, np.int64))),
        "bad_value",
    ),
    ("weights hash: data", tamper(payload(weights()), _flip_param_byte), "bad_hash"),
    ("weights hash: manifest", tamper(payload(weights()), _rename_param), "bad_hash"),
    (
        "weights NaN count",
        tamper(payload(weights()), lambda w: w["body"].update(norm_count=float("nan"))),
        "non_finite",
    ),
    (
        "weights negative var",
        tamper(payload(weights()), set_array("norm_var", -np.ones(3))),
        "bad_value",
    ),
    (
        "weights mean shape",
        tamper(payload(weights()), set_array("norm_mean", np.zeros(4))),
        "shape_mismatch",
    ),
    (
        "reply error + arrays",
        tamper(
            payload(SampleReply.failure("r1", "empty")),
            set_array("adv", np.zeros(3, np.float32)),
        ),
        "inconsistent",
    ),
    (
        "transitions with rows missing one array",
        tamper(
            payload(TransitionReply(request_id="t1", stored=1, added=1)),
            set_array("reward", np.zeros(3, np.float32)),
        ),
        "inconsistent",
    ),
    (
        "transitions stored beyond added",
        tamper(
            payload(TransitionReply(request_id="t1", stored=1, added=1)),
            lambda w: w["body"].update(stored=5),
        ),
        "inconsistent",
    ),
    (
        "transitions NaN reward",
        tamper(
            payload(
                TransitionReply(
                    request_id="t1",
                    stored=1,
                    added=1,
                    obs=np.zeros((1, 3), np.float32),
                    next_obs=np.zeros((1, 3), np.float32),
                    action=np.zeros((1, 2), np.float32),
                    reward=np.zeros(1, np.float32),
                    terminated=np.zeros(1, bool),
                )
            ),
            set_array("reward", np.array([np.nan], np.float32)),
        ),
        "non_finite",
    ),
    (
        "stats non-scalar",
        tamper(
            payload(Stats(role="replay", process_id="r0", weights_version=1)),
            lambda w: w["body"].update(values={"x": [1, 2]}),
        ),
        "bad_type",
    ),
    (
        "stats bad role",
        tamper(
            payload(Stats(role="replay", process_id="r0", weights_version=1)),
            lambda w: w["body"].update(role="root"),
        ),
        "bad_value",
    ),
]


def _expected_kind(name: str) -> Any:
    if name.startswith("weights"):
        return Weights
    if name.startswith("reply"):
        return SampleReply
    if name.startswith("stats"):
        return Stats
    if name.startswith("transitions"):
        return TransitionReply
    return RolloutChunk


@pytest.mark.parametrize(("name", "data", "reason"), CASES, ids=[c[0] for c in CASES])
def test_refused_with_reason(name: str, data: bytes, reason: str, caplog: Any) -> None:
    kind = _expected_kind(name)
    with pytest.raises(MessageError) as e:
        decode(data, kind, run=RUN)
    assert e.value.reason == reason, e.value
    rx = Receiver(kind, run=RUN)
    with caplog.at_level(logging.WARNING, logger="ppor.protocol"):
        assert rx.receive(data) is None  # never raises
    assert rx.counts() == {"accepted": 0, "refused": 1, f"refused.{reason}": 1}
    assert reason in caplog.text and "refused" in caplog.text


def test_all_cases_valid_before_tampering() -> None:
    for kind, msg in ((RolloutChunk, chunk()), (Weights, weights())):
        assert isinstance(decode(payload(msg), kind, run=RUN).msg, kind)


def test_size_limits() -> None:
    big = payload(chunk(t=200))
    small = Limits(max_payload_bytes=1000)
    with pytest.raises(MessageError, match="oversized"):
        decode(big, RolloutChunk, limits=small)
    with pytest.raises(MessageError) as e:
        decode(big, RolloutChunk, limits=Limits(max_array_elements=100))
    assert e.value.reason == "too_many_elements"
    with pytest.raises(MessageError) as e:
        decode(big, RolloutChunk, limits=Limits(max_rows=100))
    assert e.value.reason == "too_many_rows"
    with pytest.raises(MessageError) as e:
        decode(
            payload(
                Stats(role="actor", process_id="x", weights_version=0, values={"note": "x" * 50})
            ),
            Stats,
            limits=Limits(max_text_len=10),
        )
    assert e.value.reason == "too_long"


def test_sender_side_refuses_invalid_messages() -> None:
    enc = Encoder(RUN, "actor/a0")
    bad = [
        chunk(obs=np.ones((5, 3), np.float64)),  # wrong dtype
        chunk(reward=np.zeros(4, np.float32)),  # T mismatch
        chunk(logp_mu=np.array([0, 0, np.nan, 0, 0], np.float32)),
        chunk(t=0),
        chunk(actor_id="has space"),
    ]
    for msg in bad:
        with pytest.raises(MessageError):
            enc.encode(msg)
    w = weights()
    w.params["w"][0, 0] = 2.0  # mutated after construction: the digest no longer matches
    with pytest.raises(MessageError, match="bad_hash"):
        enc.encode(w)
    with pytest.raises(MessageError, match="oversized"):
        Encoder(RUN, "actor/a0", limits=Limits(max_payload_bytes=500)).encode(chunk(t=100))
    with pytest.raises(ValueError):
        Encoder("bad run/id", "actor/a0")


def test_receiver_counts_and_rate_limits_logs(caplog: Any) -> None:
    rx = Receiver(RolloutChunk, run=RUN, log_interval_s=60.0)
    good = payload()
    with caplog.at_level(logging.WARNING, logger="ppor.protocol"):
        for _ in range(5):
            assert rx.receive(b"\xc1") is None
        assert rx.receive(payload(Control(command="stop"))) is None
        got = rx.receive(good, key="ppor/val-run/v1/rollouts/a0")
    assert got is not None and got.key.endswith("/a0") and got.env.seq == 3
    assert rx.counts() == {
        "accepted": 1,
        "refused": 6,
        "refused.malformed": 5,
        "refused.wrong_schema": 1,
    }
    # one line per reason within the interval, not one per bad message
    assert caplog.text.count("malformed") == 1 and caplog.text.count("wrong_schema") == 1
    rx.log_interval_s = 0.0
    with caplog.at_level(logging.WARNING, logger="ppor.protocol"):
        rx.receive(b"\xc1")
    assert "+4 more" in caplog.text


def test_inbox_never_raises_and_bounds_its_queue() -> None:
    inbox = Inbox(Receiver(RolloutChunk, run=RUN), maxsize=3)
    enc = Encoder(RUN, "actor/a0")
    for i in range(5):
        inbox.on_sample("k", enc.encode(chunk(chunk_seq=i)))
        inbox.on_sample("k", b"junk")
    assert len(inbox) == 3 and inbox.dropped == 2
    assert inbox.receiver.counts()["refused.malformed"] == 5
    assert [r.msg.chunk_seq for r in inbox.drain()] == [2, 3, 4]
    assert inbox.get(timeout=0.01) is None
    for i in range(3):
        inbox.on_sample("k", enc.encode(chunk(chunk_seq=10 + i)))
    latest = inbox.latest()
    assert latest is not None and latest.msg.chunk_seq == 12 and len(inbox) == 0


def test_a_replay_window_refuses_a_command_sent_again_but_not_reordered_or_restarted() -> None:
    rx = Receiver(Control, run=RUN, replay_window=4)
    enc = Encoder(RUN, "run/supervisor", start_seq=100)
    pause, resume, stop = (enc.encode(Control(command=c)) for c in ("pause", "resume", "stop"))
    assert rx.receive(resume) is not None and rx.receive(pause) is not None  # reordered: fine
    assert rx.receive(pause) is None  # the same message again: refused
    assert rx.counts()["refused.replayed"] == 1
    for _ in range(2):  # seqs 103, 104: the window is full
        assert rx.receive(enc.encode(Control(command="checkpoint"))) is not None
    assert rx.receive(stop) is not None  # seq 102, late but never seen: fine
    assert rx.receive(resume) is None  # seq 101 again
    assert rx.receive(enc.encode(Control(command="checkpoint"))) is not None  # 105
    assert rx.receive(resume) is None and rx.counts()["refused.replayed"] == 3  # below
    # a restarted sender numbers on from the clock, above its last session
    again = Encoder(RUN, "run/supervisor")
    assert again.next_seq > 10**15 and rx.receive(again.encode(Control(command="stop")))
    assert Receiver(Control, run=RUN).receive(pause) is not None  # off by default
