"""A fleet on one run: several real actor processes, one learner and one replay server, all
clients of the ``ppor run`` router on loopback (real Zenoh, the simulated UR5)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from service_support import SMALL, StatsWatch, learner_rows, plan

from ppor.protocol import keys
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.messages import BatchRequest, Encoder, OnPolicyBatch, Receiver, RolloutChunk
from ppor.protocol.transport import ZenohTransport, free_port, loopback_endpoint
from ppor.replaymath.wire import batch_from_message
from ppor.service.run import Service, child_commands
from ppor.service.status import DEAD, LIVE, attach

BATCH = 300
ROOT = Path(__file__).resolve().parents[2]


def stored_batches(svc: Service, upto: int) -> list[OnPolicyBatch]:
    """Batches 0..upto as the replay server hands them to the learner."""
    enc, rx = Encoder(svc.plan.run, "learner/test"), Receiver(OnPolicyBatch, run=svc.plan.run)
    out = []
    for k in range(upto + 1):
        raw = svc.hub.get(keys.batch_query(svc.plan.run), enc.encode(BatchRequest(after=k - 1)))
        got = None if raw is None else rx.receive(raw)
        assert got is not None and got.msg.batch_id == k, k
        out.append(got.msg)
    return out


def test_fleet_commands_have_distinct_ids_and_seeds_and_share_the_lockstep_batch(
    tmp_path,
) -> None:
    p = plan(tmp_path, actors=3, seed=7, lockstep=True)
    cmds = child_commands(p, 1200)
    names = [n for n in cmds if n.startswith("actor")]
    assert names == ["actor-a0", "actor-a1", "actor-a2"]

    def opt(cmd: list[str], flag: str) -> str:
        return cmd[cmd.index(flag) + 1]

    assert [opt(cmds[n], "--actor-id") for n in names] == ["a0", "a1", "a2"]
    assert [opt(cmds[n], "--seed") for n in names] == ["7", "8", "9"]
    assert {opt(cmds[n], "--lockstep-batch") for n in names} == {"400"}
    assert list(child_commands(plan(tmp_path), 1200)) == ["replay", "learner", "actor"]
    with pytest.raises(Exception, match="divisible by 3"):
        child_commands(p, 1000)


def test_two_actors_and_a_late_third_feed_one_learner(tmp_path) -> None:
    """Started in reverse order (actors, then learner, then replay server): the learner's
    batches hold rows of every actor, no segment crosses actors, and every acknowledged
    row is stored exactly once."""
    per_actor = 1500
    p = plan(
        tmp_path, actors=3, clock="fast", steps=3 * per_actor, batch_size=BATCH,
        extra_learner=SMALL, extra_actor=["--max-steps", str(per_actor), "--flush", "60"],
    )  # fmt: skip
    svc = Service(p, BATCH, start=False)
    watch = StatsWatch(svc)
    try:
        for name in ("actor-a0", "actor-a1", "learner", "replay"):
            svc.start(name)
        watch.wait(lambda: len(learner_rows(p.out)) >= 1, 60, "a first learner iteration")
        joined_at = int(learner_rows(p.out)[-1]["batch"])
        svc.start("actor-a2")
        svc.procs["learner"].wait(timeout=90)
        assert svc.procs["learner"].returncode == 0
        batches = stored_batches(svc, 3 * per_actor // BATCH - 1)
    finally:
        watch.close()
        codes = svc.stop_all()
    assert codes == {"actor-a0": 0, "actor-a1": 0, "actor-a2": 0, "learner": 0, "replay": 0}
    rows = learner_rows(p.out)
    assert [int(r["steps"]) for r in rows] == [BATCH * (i + 1) for i in range(len(batches))]

    seen = Counter()
    for m in batches:
        names = np.array(m.actors)[m.actor_index]
        seen.update(names.tolist())
        b = batch_from_message(m)  # the learner's own Batch, with its segment ends
        starts = np.concatenate(([0], np.flatnonzero(b.seg_end[:-1]) + 1))
        for s, e in zip(starts, np.flatnonzero(b.seg_end) + 1, strict=True):
            assert len(set(names[s:e])) == 1, f"batch {m.batch_id}: a segment crosses actors"
            np.testing.assert_array_equal(b.next_obs[s : e - 1], b.obs[s + 1 : e])
        if m.batch_id <= joined_at:
            assert "a2" not in names  # the third joined later
    assert seen == {"a0": per_actor, "a1": per_actor, "a2": per_actor}

    # every chunk the actors made is in the log once, and was acknowledged
    log = ChunkLog(p.out / "replay" / "chunks.log", fsync=False)
    rx = Receiver(RolloutChunk, run=p.run)
    chunks = [rx.receive(x).msg for x in log.replay()]
    ids = Counter((c.actor_id, c.chunk_seq) for c in chunks)
    assert max(ids.values()) == 1
    for aid in ("a0", "a1", "a2"):
        final = json.loads((p.out / f"actor-{aid}.json").read_text())["stats"]
        assert final["unacked"] == 0 and final["steps"] == per_actor
        assert final["acked"] == sum(1 for a, _ in ids if a == aid)
        assert sum(len(c) for c in chunks if c.actor_id == aid) == per_actor


def test_lockstep_fleet_fills_each_batch_with_one_block_per_actor_on_one_policy(
    tmp_path,
) -> None:
    """Two lockstep actors of batch/2 steps each: every batch is half a0, half a1, all acted
    by the weights the learner published after the iteration before (policy lag 0)."""
    p = plan(
        tmp_path, actors=2, clock="fast", lockstep=True, steps=1000, batch_size=200,
        extra_learner=SMALL,
    )  # fmt: skip
    svc = Service(p, 200)
    try:
        svc.procs["learner"].wait(timeout=90)
        assert svc.procs["learner"].returncode == 0
        batches = stored_batches(svc, 4)
    finally:
        codes = svc.stop_all()
    assert set(codes.values()) == {0}
    rows = learner_rows(p.out)
    assert [int(r["steps"]) for r in rows] == [200, 400, 600, 800, 1000]
    assert all(int(r["policy_lag"]) == 0 for r in rows)
    for m in batches:
        assert Counter(np.array(m.actors)[m.actor_index].tolist()) == {"a0": 100, "a1": 100}
        assert len(set(m.policy_version.tolist())) == 1


@pytest.mark.slow  # about 25 s
def test_killing_one_actor_of_three_stalls_neither_the_learner_nor_the_others(tmp_path) -> None:
    """Paced like the robot (75 rows/s from three actors), so the kill lands mid-run."""
    p = plan(tmp_path, actors=3, clock="realtime", steps=10**6, batch_size=100, extra_learner=SMALL)
    svc = Service(p, 100)
    watch = StatsWatch(svc)
    board = attach(svc.hub, p.run)

    def state(aid: str) -> str | None:
        row = board.snapshot().row("actor", aid)
        return None if row is None else row.state

    try:
        watch.wait(lambda: len(learner_rows(p.out)) >= 1, 60, "a first learner iteration")
        svc.kill("actor-a1")
        watch.wait(lambda: state("a1") == DEAD, 15, "a1 DEAD in the status board")
        iteration = watch.get("learner", "iteration", 0)
        steps = {a: watch.get("actor", "steps", 0, pid=a) for a in ("a0", "a2")}
        watch.wait(
            lambda: watch.get("learner", "iteration", 0) >= iteration + 2, 45, "more iterations"
        )
        for a in ("a0", "a2"):
            assert watch.get("actor", "steps", 0, pid=a) > steps[a] + 50
            assert state(a) == LIVE
            assert svc.procs[f"actor-{a}"].poll() is None
    finally:
        for d in board.declarations:
            d.close()
        watch.close()
        codes = svc.stop_all()
    assert codes["actor-a1"] == -signal.SIGKILL
    assert codes["actor-a0"] == codes["actor-a2"] == codes["learner"] == codes["replay"] == 0


def test_ppor_hub_relays_between_clients_refuses_a_busy_port_and_stops_on_sigterm() -> None:
    """The fleet router's config file, its LAN address overridden to loopback."""
    ep = loopback_endpoint(free_port())
    cmd = [sys.executable, "-m", "ppor.cli", "hub", "--listen", ep]
    router_file = ["--zenoh-config", str(ROOT / "config" / "zenoh-fleet-router.json5")]
    hub = subprocess.Popen(
        cmd + router_file, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    a = b = None
    try:
        line = hub.stdout.readline()
        assert line.startswith("ppor hub up") and ep in line, line + hub.stderr.read()
        a = ZenohTransport.open(connect=[ep], mode="client")
        b = ZenohTransport.open(connect=[ep], mode="client")
        got: list[bytes] = []
        b.subscribe("ppor/t/v1/**", lambda k, v: got.append(v))
        b.queryable("ppor/t/v1/q", lambda req: b"re:" + req)
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            a.publish("ppor/t/v1/x", b"hello", block=True)
            time.sleep(0.1)
        assert got and got[0] == b"hello"
        assert a.get("ppor/t/v1/q", b"1", 5.0) == b"re:1"
        busy = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert busy.returncode == 2 and "Traceback" not in busy.stderr
        assert busy.stderr.strip().count("\n") == 0 and "cannot listen" in busy.stderr
        hub.send_signal(signal.SIGTERM)
        assert hub.wait(timeout=20) == 0
    finally:
        for t in (a, b):
            if t is not None:
                t.close()
        if hub.poll() is None:
            hub.kill()
            hub.wait()
