"""Security promises, checked on real sockets, real zenoh sessions and real ppor processes:

- nothing listens beyond loopback and nothing scouts unless a config file says so;
- the TLS + user/password example configs (``config/zenoh-tls-*.json5``) work, and a client
  without the credentials can neither publish to a run nor read from it;
- a bad credentials file is one clear line, at once;
- every key is namespaced by run id: two runs on one hub never see each other.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from security_support import (
    TLS_CLIENT,
    TLS_ROUTER,
    Procs,
    RunWatch,
    filled_in,
    make_certs,
    write_config,
)

from ppor.protocol import keys
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.messages import (
    BatchRequest,
    Encoder,
    Receiver,
    RolloutChunk,
    SampleRequest,
    TransitionRequest,
    Weights,
)
from ppor.protocol.node import open_transport
from ppor.protocol.transport import (
    TransportError,
    ZenohTransport,
    free_port,
    loopback_endpoint,
    make_config,
)

PROBE = Path(__file__).with_name("exposure_probe.py")


def _netns_ok() -> bool:
    try:
        return subprocess.run(["unshare", "-rn", "true"], timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.promise
@pytest.mark.skipif(not _netns_ok(), reason="needs a private network namespace (unshare -rn)")
def test_every_process_kind_listens_on_loopback_only_and_never_scouts(tmp_path: Path) -> None:
    """In a network namespace of its own (so the default port 7447 is free), each way the CLI
    opens a session without a config file, measured from the kernel's socket tables and from
    zenoh's gossip behaviour (see exposure_probe.py)."""
    done = subprocess.run(
        ["unshare", "-rn", sys.executable, str(PROBE), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=PROBE.parent,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])

    # the probe sees exposure where there is some: zenoh's own default listens on every
    # interface and scouts by multicast, and a gossiping hub links the peers that join it
    default = report.pop("control: zenoh default")
    assert any(a.startswith(("[::]", "0.0.0.0")) for a in default["tcp_listen"]), default
    assert "224.0.0.224:7446" in default["udp"], default
    assert report.pop("control: router with gossip")["gossip_links"] is True

    hubs = ["ppor hub", "ppor run router", "peer hub (--listen)"]
    clients = ["ppor status", "client (replay, learner, actor)"]
    assert sorted(report) == sorted(hubs + clients), report
    for kind in hubs:
        assert report[kind]["tcp_listen"] == ["127.0.0.1:7447"], (kind, report[kind])
        assert report[kind]["udp"] == [], (kind, report[kind])  # no scouting socket
        assert report[kind]["gossip_links"] is False, (kind, report[kind])
    for kind in clients:
        assert report[kind] == {"tcp_listen": [], "tcp_peers": ["127.0.0.1:7447"], "udp": []}, (
            kind,
            report[kind],
        )


# --------------------------------------------------------------------------------------
# the TLS + user/password example configs


def _settings(path: Path) -> Callable[[str], Any]:
    """Read one setting of a config file as zenoh parsed it."""
    cfg = zenoh.Config.from_file(str(path))
    return lambda key: json.loads(cfg.get_json(key))


def test_tls_examples_name_their_placeholders_and_keep_the_house_rules() -> None:
    for path, mode in ((TLS_ROUTER, "router"), (TLS_CLIENT, "client")):
        get = _settings(path)
        assert get("mode") == mode
        assert get("scouting/multicast/enabled") is False
        assert get("scouting/gossip/enabled") is False
        endpoints = get("listen/endpoints") + get("connect/endpoints")
        assert endpoints and all(ep.startswith("tls/") for ep in endpoints), endpoints
        assert not any("0.0.0.0" in ep or "[::]" in ep for ep in endpoints)
        assert get("transport/link/tls/enable_mtls") is True
        assert get("transport/link/tls/root_ca_certificate") == "/etc/ppor/zenoh/ca.pem"
    assert "tls/127.0.0.1:7447" in _settings(TLS_ROUTER)("listen/endpoints")
    assert _settings(TLS_ROUTER)("transport/auth/usrpwd/dictionary_file")
    assert _settings(TLS_CLIENT)("transport/auth/usrpwd/user") == "ppor"
    assert _settings(TLS_CLIENT)("listen/endpoints") == []


def test_a_missing_certificate_is_one_clear_line_at_once(tmp_path: Path) -> None:
    """Zenoh names no file, and a client only retries; ppor names the key and the path."""
    certs = tmp_path / "certs"
    password = make_certs(certs)
    client = filled_in(TLS_CLIENT, tmp_path / "client.json5", certs, password)
    make_config(config_file=str(client))  # complete: accepted
    (certs / "client-key.pem").unlink()
    with pytest.raises(TransportError) as err:
        make_config(config_file=str(client))
    text = str(err.value)
    assert f"transport.link.tls.connect_private_key {certs}/client-key.pem" in text, text
    assert "no such file or directory" in text and "\n" not in text
    # the CLI: exit status 2, one line, no wait for a hub
    cmd = [sys.executable, "-m", "ppor.cli", "status", "--zenoh-config", str(client)]
    done = subprocess.run([*cmd, "--once", "30"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    errors = [ln for ln in done.stderr.splitlines() if ln.startswith("ppor: error:")]
    assert len(errors) == 1 and "connect_private_key" in errors[0], done.stderr
    assert "Traceback" not in done.stderr
    router = filled_in(TLS_ROUTER, tmp_path / "router.json5", tmp_path / "nowhere", password)
    done = subprocess.run(
        [sys.executable, "-m", "ppor.cli", "hub", "--zenoh-config", str(router)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "listen_certificate" in done.stderr, done.stderr


# --------------------------------------------------------------------------------------
# a run over TLS with passwords, and intruders

TINY = ["--batch-size", "200", "--minibatch-size", "50", "--epochs", "1", "--off-epochs", "1"]
FORGED_VERSION = 10**6


def _intruder_configs(tmp: Path, certs: Path, password: str, port: int) -> dict[str, Path]:
    """Clients that lack one credential each (everything else right, the run id known)."""
    other = tmp / "other-ca"
    make_certs(other)  # a CA of the intruder's own, with its client certificate
    tls = f"tls/127.0.0.1:{port}"
    ca = str(certs / "ca.pem")

    def mtls(folder: Path) -> dict:
        return {
            "root_ca_certificate": ca,
            "connect_certificate": str(folder / "client.pem"),
            "connect_private_key": str(folder / "client-key.pem"),
            "enable_mtls": True,
        }

    login = {"usrpwd": {"user": "ppor", "password": password}}
    ca_only = {"tls": {"root_ca_certificate": ca}}
    wrong = {"usrpwd": {"user": "ppor", "password": password[::-1]}}
    cases = {
        "plain tcp": (f"tcp/127.0.0.1:{port}", {"auth": login}),
        "no client certificate": (tls, {"link": ca_only, "auth": login}),
        "certificate of another CA": (tls, {"link": {"tls": mtls(other)}, "auth": login}),
        "wrong password": (tls, {"link": {"tls": mtls(certs)}, "auth": wrong}),
        "no password": (tls, {"link": {"tls": mtls(certs)}}),
    }  # fmt: skip
    return {
        name: write_config(
            tmp / f"intruder-{i}.json5",
            mode="client",
            connect={"endpoints": [ep]},
            listen={"endpoints": []},
            transport=transport,
        )
        for i, (name, (ep, transport)) in enumerate(cases.items())
    }


def _forgeries(run: str, weights_payload: bytes) -> dict[str, tuple[str, bytes]]:
    """Messages a credentialed client could get applied: weights far ahead of the learner's
    (the learner's own, renumbered) and a rollout chunk of a new actor id."""
    w = Receiver(Weights, run=run).receive(weights_payload).msg
    forged = dataclasses.replace(w, version=FORGED_VERSION, digest="")
    t = 4
    rng = np.random.default_rng(0)
    chunk = RolloutChunk(
        actor_id="intruder",
        chunk_seq=0,
        obs=rng.standard_normal((t, w.obs_dim)).astype(np.float32),
        next_obs=rng.standard_normal((t, w.obs_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, (t, w.act_dim)).astype(np.float32),
        reward=np.zeros(t, np.float32),
        terminated=np.zeros(t, bool),
        truncated=np.zeros(t, bool),
        logp_mu=np.full(t, -1.0, np.float32),
        policy_version=np.zeros(t, np.int64),
        episode_id=np.zeros(t, np.int64),
    )
    as_learner = Encoder(run, "learner/learner", start_seq=10**9)  # past the learner's seqs
    return {
        "weights": (keys.weights(run), as_learner.encode(forged)),
        "rollouts": (keys.rollouts(run, "intruder"), Encoder(run, "actor/intruder").encode(chunk)),
    }


def _requests(run: str) -> dict[str, bytes]:
    """A valid query on every key that serves the run's data, as its learner would ask."""
    enc = Encoder(run, "learner/learner", start_seq=10**9)
    return {
        keys.sample(run): enc.encode(
            SampleRequest(request_id="probe", kind="policy", batch_size=8, weights_version=0)
        ),
        keys.transitions(run): enc.encode(TransitionRequest(request_id="probe", batch_size=8)),
        keys.batch_query(run): enc.encode(BatchRequest(after=-1)),
    }


@pytest.mark.slow  # 31-52 s on 2 loaded cores: four processes start
def test_tls_and_passwords_keep_clients_without_credentials_out(tmp_path: Path) -> None:
    """The example configs (certificates made by config/make-tls-certs.sh) carry a real run:
    `ppor hub`, replay server, learner and actor over mutual TLS with a password. A client
    lacking any one credential cannot open a session; as a peer (which opens anyway) its
    weights and rollouts never arrive and its queries get nothing. The very same bytes from
    a client with the credentials are applied, so the test would see them arrive."""
    certs = tmp_path / "certs"
    password = make_certs(certs)
    router = filled_in(TLS_ROUTER, tmp_path / "router.json5", certs, password)
    client = filled_in(TLS_CLIENT, tmp_path / "client.json5", certs, password)
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    run = f"tls-{uuid.uuid4().hex[:8]}"
    run_dir = tmp_path / "run"
    bus = ["--zenoh-config", str(client), "--connect", ep, "--run", run, "--run-dir", str(run_dir)]
    procs = Procs(tmp_path / "logs")
    me = watch = None
    intruders: list[ZenohTransport] = []
    try:
        procs.start("hub", ["hub", "--zenoh-config", str(router), "--listen", ep])
        procs.wait_line("hub", "ppor hub up", 60)
        procs.start("replay", ["replay", *bus, "--batch-size", "200", "--no-fsync"])
        procs.wait_line("replay", "replay server up", 90)
        procs.start("learner", ["learner", *bus, *TINY, "--steps", "200"])
        procs.start("actor", ["actor", "--env", "ur5-sim", "--clock", "fast", *bus,
                              "--actor-id", "a0", "--flush", "2"])  # fmt: skip
        me = open_transport(None, [ep], str(client), retry_s=30.0, what="test")
        watch = RunWatch(me, run)

        # the run works: the learner's weights reach the actor, the server stores chunks
        assert procs.wait_exit("learner", 240) == 0, procs.tails()
        assert watch.weights, "the learner's weights never reached a credentialed client"
        last = Receiver(Weights, run=run).receive(watch.weights[-1]).msg.version
        watch.wait(lambda: watch.value("actor", "a0", "policy_version") == last, 60, "weights")
        assert watch.value("replay", "replay", "chunks_accepted") > 0

        # every client that lacks a credential is refused at once ...
        configs = _intruder_configs(tmp_path, certs, password, port)
        for name, path in configs.items():
            with pytest.raises(TransportError, match="Unable to connect") as err:
                ZenohTransport.open(config_file=str(path))
            assert "refused this config" in str(err.value), (name, err.value)
        # ... and as a peer, which opens and keeps trying, it can neither write nor read
        forged = _forgeries(run, watch.weights[-1])
        requests = _requests(run)
        heard: list[str] = []
        for path in configs.values():
            t = ZenohTransport.open(config_file=str(path), mode="peer")
            intruders.append(t)
            for key in (keys.stats(run), keys.acks(run), keys.batches(run)):  # the run's own
                t.subscribe(key, lambda k, _p: heard.append(k))
        answers = []
        until = time.monotonic() + 3.0
        while time.monotonic() < until:
            for t in intruders:
                for key, payload in forged.values():
                    t.publish(key, payload, block=True)
                answers += [t.get(k, q, timeout=0.3) for k, q in requests.items()]
            time.sleep(0.2)
        window_end = time.monotonic()
        # both processes publish Stats once a second, each on its own phase: wait for both
        watch.wait(lambda: watch.value("actor", "a0", "policy_version", since=window_end + 0.5)
                   is not None, 10, "fresh actor stats")  # fmt: skip
        watch.wait(lambda: watch.value("replay", "replay", "log_records", since=window_end)
                   is not None, 10, "fresh replay server stats")  # fmt: skip
        assert watch.value("actor", "a0", "policy_version", since=window_end) == last
        assert watch.value("actor", "a0", "refused", since=window_end) == 0
        assert watch.acks == [], "the replay server stored an intruder's chunk"
        assert answers and all(a is None for a in answers), [a for a in answers if a][:1]
        assert heard == [], heard[:5]
        assert watch.value("replay", "replay", "log_records", since=window_end)  # heard here

        # the control: the same bytes and queries from the credentialed client take effect
        for key, payload in forged.values():
            me.publish(key, payload, block=True)
        watch.wait(lambda: watch.value("actor", "a0", "policy_version") == FORGED_VERSION,
                   30, "the forged weights, sent with credentials")  # fmt: skip
        watch.wait(lambda: watch.acks, 30, "the ack of the chunk sent with credentials")
        got = {k: me.get(k, q, timeout=5.0) for k, q in requests.items()}
        assert all(got.values()), [k for k, v in got.items() if not v]

        for name in ("actor", "replay"):
            assert procs.stop(name) == 0, procs.tails()
        stored = collections.Counter(
            Receiver(RolloutChunk, run=run).receive(p).msg.actor_id
            for p in ChunkLog(run_dir / "replay" / "chunks.log").replay()
        )
        assert stored["a0"] > 0 and stored["intruder"] == 1 and len(stored) == 2, stored
    finally:
        for t in intruders:
            t.close()
        if watch is not None:
            watch.close()
        if me is not None:
            me.close()
        procs.kill_all()


# --------------------------------------------------------------------------------------
# run ids


@pytest.mark.slow  # six processes start
def test_two_runs_on_one_hub_never_see_each_other(tmp_path: Path) -> None:
    """Two complete runs (replay server, learner, actor each) are clients of one router.
    Run B's learner goes three times as far as run A's, so weights of B applied by A's actor
    would show in its version; and since every message carries its run id, one of the other
    run that reached any process would be refused and counted. Run B's id extends run A's,
    so a key that matched by prefix would mix them."""
    ep = loopback_endpoint(free_port())
    u = uuid.uuid4().hex[:6]
    runs = {f"two-{u}": ("ua", 1), f"two-{u}-b": ("ub", 3)}  # run: (actor id, iterations)
    hub = ZenohTransport.open(listen=[ep], mode="router")  # as `ppor run` opens its router
    procs = Procs(tmp_path / "logs")
    watches = {run: RunWatch(hub, run) for run in runs}
    heard: dict[str, list[tuple[str, str, str]]] = {run: [] for run in runs}

    def hear(run: str) -> Callable[[str, bytes], None]:
        rx = Receiver(None)  # any schema, any run: the envelope says whose it is

        def on(key: str, payload: bytes) -> None:
            got = rx.receive(payload, key)
            if got is not None:
                heard[run].append((got.env.run, got.env.sender, key))

        return on

    for run in runs:
        hub.subscribe(keys.everything(run), hear(run))
    try:
        for run in runs:
            d = ["--connect", ep, "--run", run, "--run-dir", str(tmp_path / run)]
            procs.start(f"replay-{run}", ["replay", *d, "--batch-size", "200", "--no-fsync"])
        for run, (actor_id, iterations) in runs.items():
            d = ["--connect", ep, "--run", run, "--run-dir", str(tmp_path / run)]
            procs.wait_line(f"replay-{run}", "replay server up", 90)
            procs.start(f"learner-{run}", ["learner", *d, *TINY,
                                           "--steps", str(200 * iterations)])  # fmt: skip
            procs.start(f"actor-{run}", ["actor", "--env", "ur5-sim", "--clock", "fast", *d,
                                         "--actor-id", actor_id, "--flush", "2"])  # fmt: skip
        last = {}
        for run in runs:
            assert procs.wait_exit(f"learner-{run}", 300) == 0, procs.tails()
            w = watches[run]
            assert w.weights, f"no weights of {run} heard"
            last[run] = Receiver(Weights, run=run).receive(w.weights[-1]).msg.version
        a, b = list(runs)
        assert last[a] < last[b], last
        for run, (actor_id, _) in runs.items():
            w = watches[run]
            w.wait(lambda w=w, run=run, actor_id=actor_id: w.value("actor", actor_id,
                   "policy_version") == last[run], 60, f"{run}'s last weights")  # fmt: skip
            # no process of either run was ever handed a message of the other run
            assert w.value("actor", actor_id, "refused") == 0, w.stats
            assert w.value("replay", "replay", "refused") == 0, w.stats
            assert w.value("replay", "replay", "chunks_accepted") > 0, w.stats
        # on each run's keys, only that run's messages, from its own processes
        for run, (actor_id, _) in runs.items():
            runs_heard = collections.Counter(r for r, _, _ in heard[run])
            assert runs_heard and set(runs_heard) == {run}, runs_heard
            senders = {sender for _, sender, _ in heard[run]}
            assert senders == {"replay/replay", "learner/learner", f"actor/{actor_id}"}, senders
            stats_of = {sender for _, sender, key in heard[run] if "/stats/" in key}
            assert stats_of == senders, stats_of
        for run in runs:
            for role in ("actor", "replay"):
                assert procs.stop(f"{role}-{run}") == 0, procs.tails()
        # each replay server stored its own actor's chunks only
        for run, (actor_id, _) in runs.items():
            log = ChunkLog(tmp_path / run / "replay" / "chunks.log")
            stored = collections.Counter(
                Receiver(RolloutChunk, run=run).receive(p).msg.actor_id for p in log.replay()
            )
            assert set(stored) == {actor_id} and stored[actor_id] > 0, (run, stored)
    finally:
        for w in watches.values():
            w.close()
        procs.kill_all()
        hub.close()
