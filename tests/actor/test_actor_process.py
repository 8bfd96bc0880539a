"""The actor process over a real Zenoh session on loopback: this test is the hub, the
learner (it publishes weights) and the replay server (it acks chunks)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

import numpy as np
import torch

from ppor.policy.networks import Agent
from ppor.policy.weights import agent_to_weights
from ppor.protocol import keys
from ppor.protocol.messages import (
    Control,
    Encoder,
    Inbox,
    Receiver,
    RolloutAck,
    RolloutChunk,
    Stats,
)
from ppor.protocol.transport import Transport, ZenohTransport
from ppor.service.status import DEAD, LIVE, attach

RUN = "actor-proc"


def wait_for(cond: Callable[[], object], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


class Hub:
    """The test's side of the bus: chunks and stats in, weights and acks out."""

    def __init__(self, endpoint: str, actor_id: str) -> None:
        self.t: Transport = ZenohTransport.open(listen=[endpoint])
        self.actor_id = actor_id
        self.chunks: Inbox[RolloutChunk] = Inbox(Receiver(RolloutChunk, run=RUN), 4096)
        self.stats: Inbox[Stats] = Inbox(Receiver(Stats, run=RUN), 4096)
        self.t.subscribe(keys.rollouts(RUN, actor_id), self.chunks.on_sample)
        self.t.subscribe(keys.stats(RUN, "actor", actor_id), self.stats.on_sample)
        self.board = attach(self.t, RUN)
        self.learner = Encoder(RUN, "learner/test")
        self.replay = Encoder(RUN, "replay/test")
        self.received: list[RolloutChunk] = []
        self.last_stats: Stats | None = None

    def poll(self) -> None:
        self.received += [g.msg for g in self.chunks.drain()]
        got = self.stats.drain()
        if got:
            self.last_stats = got[-1].msg

    def weights(self, version: int, iteration: int) -> bytes:
        torch.manual_seed(version)
        return self.learner.encode(agent_to_weights(Agent(8, 2), version, iteration=iteration))

    def ack(self, seqs: list[int] | None = None, through: int = -1) -> None:
        ack = RolloutAck(actor_id=self.actor_id, seqs=np.array(seqs or [], np.int64),
                         through=through)  # fmt: skip
        self.t.publish(keys.acks(RUN, self.actor_id), self.replay.encode(ack))

    def close(self) -> None:
        self.t.close()


class Output:
    """Collects a process's output lines on a thread (so the test can wait for one)."""

    def __init__(self, p: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        assert p.stdout is not None
        self._thread = threading.Thread(target=self._read, args=(p.stdout,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.append(line)

    def text(self, join: bool = False) -> str:
        if join:
            self._thread.join(10)
        return "".join(self.lines)


def start_actor(endpoint: str, actor_id: str, *extra: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "ppor.cli", "actor", "--env", "ur5-sim", "--clock", "fast",
           "--run", RUN, "--actor-id", actor_id, "--connect", endpoint, *extra]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )


def test_actor_streams_resends_until_acked_reports_stats_and_exits_clean(
    endpoint: str, procs: list[subprocess.Popen[str]], tmp_path: Path
) -> None:
    # the actor starts before the hub exists: it must wait for it, then connect
    p = start_actor(endpoint, "t1", "--max-steps", "600", "--chunk-max", "50", "--resend",
                    "0.3", "--flush", "20", "--run-dir", str(tmp_path))  # fmt: skip
    procs.append(p)
    output = Output(p)
    assert wait_for(lambda: "waiting for the zenoh hub" in output.text(), 60), output.text()
    hub = Hub(endpoint, "t1")
    try:
        weights = hub.weights(0, 0)
        # weights go out until the first chunk shows the actor acts with them
        deadline = time.monotonic() + 60
        while not hub.received and time.monotonic() < deadline:
            hub.t.publish(keys.weights(RUN), weights, block=True)
            time.sleep(0.2)
            hub.poll()
        assert hub.received, "no chunk arrived"

        # 600 rows in 12 chunks of 50; none acked yet, so each is resent
        def all_seen_twice() -> bool:
            hub.poll()
            seqs = [c.chunk_seq for c in hub.received]
            return len(set(seqs)) == 12 and all(seqs.count(s) >= 2 for s in set(seqs))

        assert wait_for(all_seen_twice, 30), f"{len(hub.received)} chunks"
        by_seq: dict[int, RolloutChunk] = {}
        for c in hub.received:  # de-duplication by seq: every copy is the same chunk
            first = by_seq.setdefault(c.chunk_seq, c)
            np.testing.assert_array_equal(first.obs, c.obs)
            np.testing.assert_array_equal(first.logp_mu, c.logp_mu)
        seqs = sorted(by_seq)
        assert seqs == list(range(seqs[0], seqs[0] + 12))
        unique = [by_seq[s] for s in seqs]
        assert sum(len(c) for c in unique) == 600
        assert all(np.all(c.policy_version == 0) for c in unique)
        obs = np.concatenate([c.obs for c in unique])
        nxt = np.concatenate([c.next_obs for c in unique])
        ep = np.concatenate([c.episode_id for c in unique])
        same = ep[1:] == ep[:-1]
        np.testing.assert_array_equal(nxt[:-1][same], obs[1:][same])
        assert len(set(ep.tolist())) == 6

        # stats: the actor reports itself, including its resends and what is unacked. A
        # stats message published before the resends seen above is still a valid snapshot
        # (steps 600, 12 unacked, fewer resends), so wait for one that counts them all.
        def reported() -> bool:
            hub.poll()
            v = hub.last_stats.values if hub.last_stats is not None else {}
            return v.get("steps") == 600 and v.get("unacked") == 12 and v.get("resent", 0) >= 12

        assert wait_for(reported, 10), hub.last_stats
        s = hub.last_stats
        assert s is not None and s.role == "actor" and s.process_id == "t1"
        v = s.values
        assert s.weights_version == 0 and v["policy_version"] == 0
        assert v["episodes"] == 6 and v["unacked"] == 12 and v["resent"] >= 12
        for k in (
            "cycles",
            "cycle_p99_ms",
            "overruns",
            "return_mean_100",
            "idle_fraction",
            "weights_latency_p99_ms",
            "outbox_len",
            "refused",
            "backpressure_wait_s",
        ):
            assert k in v, k  # fmt: skip
        assert hub.board.snapshot().row("actor", "t1").state == LIVE
        # acks: half by list, the rest by a prefix; then the actor exits 0 on its own
        hub.ack(seqs=seqs[::2])
        hub.ack(through=seqs[-1])
        p.wait(timeout=30)
        out = output.text(join=True)
        assert p.returncode == 0, out
        assert "every chunk acknowledged" in out
        doc = json.loads((tmp_path / "actor-t1.json").read_text())
        assert doc["stats"]["steps"] == 600 and doc["stats"]["unacked"] == 0
        assert doc["stats"]["acked_rows"] == 600  # by list and by prefix, each chunk once
        assert (tmp_path / "actor-t1.log").exists()
        # its liveliness token went away with it
        assert wait_for(lambda: hub.board.snapshot().row("actor", "t1").state == DEAD, 10)
    finally:
        hub.close()


def test_actor_obeys_stop_and_flushes_its_partial_chunk(
    endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    hub = Hub(endpoint, "t2")
    try:
        # no --max-steps: it runs until told to stop; the initial weights come by query
        served = hub.weights(3, 3)
        hub.t.queryable(keys.weights_latest(RUN), lambda _: served)
        p = start_actor(endpoint, "t2", "--chunk-max", "64")
        procs.append(p)

        def acked_some() -> bool:
            hub.poll()
            for c in hub.received:
                hub.ack(seqs=[c.chunk_seq])
            hub.received.clear()
            return hub.last_stats is not None and hub.last_stats.values.get("steps", 0) > 300

        assert wait_for(acked_some, 60)
        assert hub.last_stats is not None and hub.last_stats.weights_version == 3
        stop = Encoder(RUN, "learner/run").encode(Control(command="stop"))
        hub.t.publish(keys.control(RUN, "actor"), stop, block=True)
        deadline = time.monotonic() + 30
        while p.poll() is None and time.monotonic() < deadline:
            acked_some()
            time.sleep(0.05)
        out = p.communicate(timeout=5)[0]
        assert p.returncode == 0, out
        assert "every chunk acknowledged" in out
    finally:
        hub.close()
