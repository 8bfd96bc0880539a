"""Both transports behave the same: real Zenoh sessions on loopback, and the in-memory hub."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ppor.protocol import keys
from ppor.protocol.messages import (
    Encoder,
    Inbox,
    Receiver,
    RolloutChunk,
    SampleReply,
    SampleRequest,
    decode,
)
from ppor.protocol.transport import (
    DEFAULT_ENDPOINT,
    InMemoryHub,
    Transport,
    TransportError,
    ZenohTransport,
    free_port,
    loopback_endpoint,
    make_config,
)

RUN = "tr-run"


def wait_for(cond: Callable[[], object], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


def publish_until(t: Transport, key: str, payload: bytes, seen: Callable[[], object]) -> None:
    """Zenoh propagates a new subscription asynchronously: resend until it is seen."""
    deadline = time.monotonic() + 5.0
    while not seen() and time.monotonic() < deadline:
        t.publish(key, payload)
        wait_for(seen, 0.05)
    assert seen(), f"nothing arrived on {key}"


def zenoh_pair() -> tuple[Transport, Transport]:
    ep = loopback_endpoint(free_port())
    a = ZenohTransport.open(listen=[ep])
    b = ZenohTransport.open(connect=[ep])
    probe = a.queryable("probe/ready", lambda _: b"ok")
    assert wait_for(lambda: b.get("probe/ready", timeout=0.5) == b"ok"), "sessions never met"
    probe.close()
    return a, b


@pytest.fixture(params=["memory", "zenoh"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[Transport, Transport]]:
    hub = None
    if request.param == "memory":
        hub = InMemoryHub()
        a, b = hub.transport(), hub.transport()
    else:
        a, b = zenoh_pair()
    yield a, b
    b.close()
    a.close()
    if hub is not None:
        hub.close()


def make_chunk(seq: int, t: int = 2000) -> RolloutChunk:
    rng = np.random.default_rng(seq)
    return RolloutChunk(
        actor_id="sim-0",
        chunk_seq=seq,
        obs=rng.standard_normal((t, 13), dtype=np.float32),
        next_obs=rng.standard_normal((t, 13), dtype=np.float32),
        action=rng.standard_normal((t, 4), dtype=np.float32),
        reward=rng.standard_normal(t, dtype=np.float32),
        terminated=np.zeros(t, bool),
        truncated=(np.arange(t) % 50) == 49,
        logp_mu=rng.standard_normal(t, dtype=np.float32),
        policy_version=np.ones(t, np.int64),
        episode_id=np.arange(t, dtype=np.int64) // 50,
    )


def test_pubsub_on_the_transport_thread(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    got: list[tuple[str, bytes, str]] = []
    a.subscribe(
        keys.rollouts(RUN),
        lambda k, p: got.append((k, p, threading.current_thread().name)),
    )
    publish_until(b, keys.rollouts(RUN, "sim-0"), b"hello", lambda: got)
    key, data, thread = got[0]
    assert key == keys.rollouts(RUN, "sim-0") and data == b"hello"
    assert thread != threading.current_thread().name
    b.publish(keys.rollouts(RUN, "sim-1"), b"x", block=True)
    b.publish(keys.weights(RUN), b"not for this subscriber")
    assert wait_for(lambda: any(k.endswith("sim-1") for k, _, _ in got))
    time.sleep(0.1)
    assert all("/rollouts/" in k for k, _, _ in got)


def test_validated_messages_over_the_wire(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    inbox = Inbox(Receiver(RolloutChunk, run=RUN))
    a.subscribe(keys.rollouts(RUN), inbox.on_sample)
    enc = Encoder(RUN, "actor/sim-0")
    publish_until(b, keys.rollouts(RUN, "sim-0"), b"\x00garbage", lambda: inbox.receiver.refused)
    sent = make_chunk(7)
    b.publish(keys.rollouts(RUN, "sim-0"), enc.encode(sent))
    got = inbox.get(timeout=5.0)
    assert got is not None and got.msg.chunk_seq == 7 and got.env.sender == "actor/sim-0"
    assert got.key == keys.rollouts(RUN, "sim-0")
    assert got.msg.obs.tobytes() == sent.obs.tobytes()
    assert got.msg.truncated.tobytes() == sent.truncated.tobytes()
    assert inbox.receiver.counts()["accepted"] == 1
    assert inbox.receiver.refused["malformed"] >= 1


def test_wildcard_publish_reaches_every_matching_process(
    pair: tuple[Transport, Transport],
) -> None:
    a, b = pair
    got: list[str] = []
    a.subscribe(keys.control(RUN, "actor", "sim-0"), lambda k, p: got.append(("actor", k)))
    a.subscribe(keys.control(RUN, "learner", "l0"), lambda k, p: got.append(("learner", k)))
    publish_until(
        b, keys.control(RUN), b"stop", lambda: {who for who, _ in got} >= {"actor", "learner"}
    )
    assert {k for _, k in got} == {keys.control(RUN)}  # each got the wildcard's own key


def test_queryable_get_round_trip(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    enc = Encoder(RUN, "replay/r0")

    def serve(request: bytes) -> bytes:
        req = decode(request, SampleRequest, run=RUN).msg
        return enc.encode(SampleReply.failure(req.request_id, f"empty for {req.kind}"))

    a.queryable(keys.sample(RUN), serve)
    req = Encoder(RUN, "learner/l0").encode(
        SampleRequest(request_id="q1", kind="value", batch_size=8, weights_version=0)
    )
    assert wait_for(lambda: b.get(keys.sample(RUN), req, timeout=1.0) is not None)
    reply = b.get(keys.sample(RUN), req, timeout=1.0)
    assert reply is not None
    msg = decode(reply, SampleReply, run=RUN).msg
    assert msg.request_id == "q1" and msg.error == "empty for value"
    # 400 KB both ways, as a minibatch reply would be
    big = bytes(range(256)) * 1600
    a.queryable("echo/big", lambda p: p[::-1])
    assert wait_for(lambda: b.get("echo/big", big, timeout=1.0) == big[::-1])


def test_get_without_answer_returns_none(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    t0 = time.monotonic()
    assert b.get("nobody/here", b"x", timeout=0.5) is None
    assert time.monotonic() - t0 < 2.0

    def boom(_: bytes) -> bytes:
        raise RuntimeError("handler failed")

    a.queryable("q/boom", boom)
    a.queryable("q/silent", lambda _: None)
    a.queryable("q/ok", lambda p: b"ok:" + p)
    assert wait_for(lambda: b.get("q/ok", b"1", timeout=0.5) == b"ok:1")
    assert b.get("q/boom", b"", timeout=0.5) is None
    assert b.get("q/silent", b"", timeout=0.5) is None
    assert b.get("q/ok", b"2", timeout=0.5) == b"ok:2"  # still serving after the failure


def test_callback_exception_does_not_stop_delivery(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    got: list[bytes] = []

    def flaky(_: str, p: bytes) -> None:
        got.append(p)
        if p == b"bad":
            raise ValueError("callback bug")

    a.subscribe("x/y", flaky)
    publish_until(b, "x/y", b"bad", lambda: got)
    b.publish("x/y", b"good")
    assert wait_for(lambda: b"good" in got)


def test_unsubscribe_and_close(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    got: list[bytes] = []
    sub = a.subscribe("u/v", lambda k, p: got.append(p))
    publish_until(b, "u/v", b"1", lambda: got)
    sub.close()
    sub.close()  # idempotent
    time.sleep(0.2)
    n = len(got)
    b.publish("u/v", b"2")
    time.sleep(0.2)
    assert len(got) == n
    b.close()
    with pytest.raises(TransportError):
        b.publish("u/v", b"3")
    b.close()  # idempotent


def test_invalid_key_is_refused(pair: tuple[Transport, Transport]) -> None:
    a, _ = pair
    for bad in ("a//b", "/lead", "trail/"):
        with pytest.raises(TransportError):
            a.publish(bad, b"x")
        with pytest.raises(TransportError):
            a.subscribe(bad, lambda k, p: None)


def test_liveliness_appears_and_vanishes_on_close(pair: tuple[Transport, Transport]) -> None:
    a, b = pair
    events: list[tuple[str, bool]] = []
    a.watch_tokens(keys.alive(RUN), lambda k, alive: events.append((k, alive)))
    key_actor = keys.alive(RUN, "actor", "sim-0")
    key_learner = keys.alive(RUN, "learner", "l0")
    b.declare_token(key_actor)
    learner_token = b.declare_token(key_learner)
    assert wait_for(lambda: a.live_tokens(keys.alive(RUN)) == [key_actor, key_learner])
    assert wait_for(lambda: {(key_actor, True), (key_learner, True)} <= set(events))
    learner_token.close()
    assert wait_for(lambda: (key_learner, False) in events)
    assert wait_for(lambda: a.live_tokens(keys.alive(RUN)) == [key_actor])
    b.close()  # the process "dies": its remaining token goes with it
    assert wait_for(lambda: (key_actor, False) in events)
    assert wait_for(lambda: a.live_tokens(keys.alive(RUN)) == [])
    # a watcher that starts late is told about tokens already alive (history)
    a.declare_token(keys.alive(RUN, "replay", "r0"))
    late: list[tuple[str, bool]] = []
    a.watch_tokens(keys.alive(RUN), lambda k, alive: late.append((k, alive)), history=True)
    assert wait_for(lambda: (keys.alive(RUN, "replay", "r0"), True) in late)


# --------------------------------------------------------------------------------------
# zenoh specifics


def test_default_config_is_loopback_and_not_scouting() -> None:
    cfg = make_config()
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("listen/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(cfg.get_json("connect/endpoints")) == []
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    spoke = make_config(connect=["tcp/127.0.0.1:7000"], mode="client")
    assert json.loads(spoke.get_json("listen/endpoints")) == []
    assert json.loads(spoke.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    with pytest.raises(TransportError):
        make_config(mode="broker")


def test_user_config_file_is_not_overridden(tmp_path: Path) -> None:
    f = tmp_path / "zenoh.json5"
    f.write_text(
        '{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] }, // a router\n'
        "  scouting: { multicast: { enabled: false } } }\n"
    )
    cfg = make_config(config_file=str(f))
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    # what the file says is kept; what it leaves unset of scouting is off, not zenoh's "on"
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    cfg = make_config(connect=["tcp/127.0.0.1:9"], config_file=str(f))  # explicit flags win
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    with pytest.raises(TransportError):
        make_config(config_file=str(tmp_path / "missing.json5"))


def test_a_config_file_scouts_only_where_it_says_so(tmp_path: Path) -> None:
    """A file silent on scouting gets it off; a file that turns it on keeps it on."""
    silent = tmp_path / "silent.json5"
    silent.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7447"] } }\n')
    assert (
        json.loads(zenoh.Config.from_file(str(silent)).get_json("scouting/multicast/enabled"))
        is None
    )
    cfg = make_config(config_file=str(silent))
    for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        assert json.loads(cfg.get_json(key)) is False
    loud = tmp_path / "loud.json5"
    loud.write_text("{ scouting: { multicast: { enabled: true }, gossip: { enabled: true } } }\n")
    cfg = make_config(config_file=str(loud))
    for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        assert json.loads(cfg.get_json(key)) is True


def test_a_router_listens_on_explicit_addresses_only(tmp_path: Path) -> None:
    """`ppor hub`/`ppor run`: loopback by default; a file's mode becomes router, and a router
    left to zenoh's default listen (every interface) or given a wildcard is refused."""
    cfg = make_config(mode="router")
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    f = tmp_path / "peer.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7447"] } }\n')
    assert json.loads(make_config(config_file=str(f), mode="router").get_json("mode")) == "router"
    assert json.loads(make_config(config_file=str(f)).get_json("mode")) == "peer"
    bare = tmp_path / "bare.json5"
    bare.write_text("{ scouting: { multicast: { enabled: false } } }\n")
    with pytest.raises(TransportError, match="every interface"):
        make_config(config_file=str(bare), mode="router")
    for wild in ("tcp/0.0.0.0:7447", "tcp/[::]:7447"):
        with pytest.raises(TransportError, match="explicit addresses"):
            make_config(listen=[wild], mode="router")
    ok = make_config(listen=["tcp/127.0.0.1:7000"], config_file=str(bare), mode="router")
    assert json.loads(ok.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7000"]


def _our_listening_addresses() -> list[str]:
    """Local addresses of the TCP sockets this process listens on (from /proc)."""
    inodes = set()
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = fd.readlink().as_posix()
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                out.append(cols[1])
    return out


def test_sessions_listen_on_loopback_only() -> None:
    a, b = zenoh_pair()
    try:
        addrs = _our_listening_addresses()
        assert addrs, "the listening session should show up"
        assert all(x.startswith("0100007F:") for x in addrs), addrs  # 127.0.0.1 only
    finally:
        b.close()
        a.close()


def test_star_of_clients_through_one_hub() -> None:
    """The documented multi-process topology: one listening peer, spokes as clients."""
    ep = loopback_endpoint(free_port())
    hub = ZenohTransport.open(listen=[ep])
    actor = ZenohTransport.open(connect=[ep], mode="client")
    learner = ZenohTransport.open(connect=[ep], mode="client")
    try:
        got: list[bytes] = []
        actor.subscribe(keys.weights(RUN), lambda k, p: got.append(p))
        publish_until(learner, keys.weights(RUN), b"w1", lambda: got)
        learner.queryable(keys.weights_latest(RUN), lambda _: b"w1")
        assert wait_for(lambda: actor.get(keys.weights_latest(RUN), timeout=0.5) == b"w1")
    finally:
        for t in (learner, actor, hub):
            t.close()


def test_connect_to_nothing_still_opens_as_peer() -> None:
    """A peer may start before the process it connects to: it opens, and retries in the
    background until the listener is up, then the two talk."""
    ep = loopback_endpoint(free_port())
    early = ZenohTransport.open(connect=[ep])
    try:
        assert early.get("late/ready", timeout=0.2) is None  # nobody there yet
        late = ZenohTransport.open(listen=[ep])
        try:
            late.queryable("late/ready", lambda _: b"up")
            assert wait_for(lambda: early.get("late/ready", timeout=0.5) == b"up", 20.0)
        finally:
            late.close()
    finally:
        early.close()


def test_synchronous_hub_delivers_inline() -> None:
    """The serial mode's hub: callbacks and handlers run on the caller's thread, in order."""
    hub = InMemoryHub(synchronous=True)
    a, b = hub.transport(), hub.transport()
    seen: list[tuple[bytes, str]] = []
    a.subscribe("s/*", lambda k, p: seen.append((p, threading.current_thread().name)))
    a.queryable("s/q", lambda p: p + threading.current_thread().name.encode())
    for i in range(3):
        b.publish(f"s/{i}", bytes([i]))
    me = threading.current_thread().name
    assert seen == [(bytes([i]), me) for i in range(3)]  # delivered before publish returned
    assert b.get("s/q", b"on:") == b"on:" + me.encode()
    assert hub.flush(0.1)
    hub.close()


def test_a_malformed_endpoint_is_refused_with_zenohs_message_only() -> None:
    with pytest.raises(TransportError) as err:
        make_config(listen=["nonsense"])
    text = str(err.value)
    assert text.startswith("bad zenoh config: Endpoints must be of the form")
    assert text.endswith(": nonsense")
    assert "Json5Err" not in text and "location" not in text


def test_a_config_file_error_is_one_line_with_its_place(tmp_path: Path) -> None:
    """Zenoh draws a syntax error over several lines and wraps a schema error in Rust debug
    text; the user gets the message and where in the file, on one line."""
    cases = {
        '{ mode: "client", }  }': "expected EOI (line 1, column 22)",
        "{\n  transport: { auth: { usrpwd2: {} } } }": "unknown field `usrpwd2`, expected "
        "`usrpwd` or `pubkey` (line 2, column 24)",
    }
    for i, (text, reason) in enumerate(cases.items()):
        f = tmp_path / f"bad{i}.json5"
        f.write_text(text)
        with pytest.raises(TransportError) as err:
            make_config(config_file=str(f))
        assert str(err.value) == f"bad zenoh config in {f}: {reason}"
