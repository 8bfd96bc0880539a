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
import torch
from service_support import SMALL, StatsWatch, learner_rows, plan

from ppor.policy.networks import Agent
from ppor.policy.weights import agent_to_weights
from ppor.protocol import keys
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.messages import BatchRequest, Encoder, OnPolicyBatch, Receiver, RolloutChunk
from ppor.protocol.transport import ZenohTransport, free_port, loopback_endpoint
from ppor.replay.server import ReplayServer, ReplayServerConfig
from ppor.replaymath.recompute import RecomputeConfig, recompute_to_meta
from ppor.replaymath.stores import BatchStoreConfig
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


def distinct_agent(seed: int, log_std: float) -> Agent:
    """A UR5-sim agent of its own: random layers, normaliser statistics and spread."""
    torch.manual_seed(seed)
    agent = Agent(8, 2)
    agent.normalizer.update(np.random.default_rng(seed).normal(0.3, 2.0, (64, 8)))
    with torch.no_grad():
        agent.pi.log_std.fill_(log_std)
    return agent


def log_pi(agent: Agent, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """log π(a|s) of raw rows, straight from the policy network."""
    with torch.no_grad():
        obs_n = agent.normalizer(torch.from_numpy(obs))
        return agent.pi.log_prob(obs_n, torch.from_numpy(actions)).double().numpy()


def test_a_lagging_actors_rows_are_weighted_by_their_own_rho(tmp_path) -> None:
    """Lockstep off, two real actor processes on one router: a0 acts 200 steps with
    weights v1 (agent A), then a1 acts 200 with v5 (agent B), then the learner's weights are
    v6 (agent C). In the replay server's recompute every stored row has ρ = π_C/μ with its
    own actor's logged μ: for the lagging a0 that is π_C/π_A, for a1 π_C/π_B. The truncated
    weights (the policy sampler's ρ capped at 1.5, the value sampler's 8-step trajectory
    ratio capped at 2, V-trace's min(ρ̄, ρ) and c = λ·min(c̄, ρ)) are checked against a
    direct computation on the stored rows."""
    steps, batch = 200, 100
    p = plan(
        tmp_path, actors=2, clock="fast", batch_size=batch,
        extra_actor=["--max-steps", str(steps), "--flush", "30"],
    )  # fmt: skip
    rc = RecomputeConfig(policy_rho_clip=1.5)
    agents = {1: distinct_agent(1, -0.4), 5: distinct_agent(5, 0.1), 6: distinct_agent(6, -0.1)}
    svc = Service(p, batch, start=False)
    server_t = ZenohTransport.open(connect=[p.endpoint], mode="client")
    store = BatchStoreConfig(batch_size=batch, buffer_size=1000)
    server = ReplayServer(server_t, p.run, p.out, ReplayServerConfig(store, fsync=False))
    enc = Encoder(p.run, "learner/test")
    latest = [b""]
    served = svc.hub.queryable(keys.weights_latest(p.run), lambda _q: latest[0])

    def learner_publishes(version: int) -> None:
        w = agent_to_weights(
            agents[version], version, iteration=version, stage="final",
            reward_scale=1.0, recompute=recompute_to_meta(rc),
        )  # fmt: skip
        latest[0] = enc.encode(w)
        svc.hub.publish(keys.weights(p.run), latest[0], block=True)

    try:
        learner_publishes(1)
        svc.start("actor-a0")
        assert svc.procs["actor-a0"].wait(timeout=90) == 0
        learner_publishes(5)
        svc.start("actor-a1")
        assert svc.procs["actor-a1"].wait(timeout=90) == 0
        learner_publishes(6)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            snap = server.store.snapshot
            if snap is not None and snap.version == 6 and len(snap.flat) == 2 * steps:
                break
            time.sleep(0.05)
        assert snap is not None and snap.version == 6 and len(snap.flat) == 2 * steps
    finally:
        served.close()
        server.close()
        server_t.close()
        svc.stop_all()

    # the stored rows, in the order they were stored, are the rows of the recompute
    rx = Receiver(RolloutChunk, run=p.run)
    chunks = [rx.receive(x).msg for x in ChunkLog(p.out / "replay" / "chunks.log").replay()]
    actor = np.concatenate([np.full(len(c), c.actor_id) for c in chunks])
    obs = np.concatenate([c.obs for c in chunks])
    actions = np.concatenate([c.action for c in chunks])
    logp_mu = np.concatenate([c.logp_mu for c in chunks]).astype(np.float64)
    flat = snap.flat
    np.testing.assert_array_equal(flat.obs, obs)
    np.testing.assert_array_equal(flat.actions, actions)
    assert Counter(actor.tolist()) == {"a0": steps, "a1": steps}
    acted_by = {"a0": 1, "a1": 5}
    for aid, v in acted_by.items():
        assert set(flat.policy_version[actor == aid].tolist()) == {v}
        # each actor logged μ = its own weights' log-prob of what it did
        mine = actor == aid
        np.testing.assert_allclose(logp_mu[mine], log_pi(agents[v], obs[mine], actions[mine]),
                                   atol=1e-4)  # fmt: skip

    res = snap.result
    log_rho = log_pi(agents[6], obs, actions) - logp_mu
    np.testing.assert_allclose(res.log_rho, log_rho, atol=1e-4)
    lag = actor == "a0"
    # with the other actor's μ a0's ρ would be far off: the weights differ, the test can tell
    other = log_pi(agents[6], obs[lag], actions[lag]) - log_pi(agents[5], obs[lag], actions[lag])
    assert np.abs(other - log_rho[lag]).mean() > 0.1
    rho = np.exp(log_rho)
    capped = np.minimum(rho, 1.5)
    assert (rho > 1.5).any() and (rho < 1.5).any()  # the cap bites on some rows only
    np.testing.assert_allclose(
        snap.samplers["policy"].probabilities(), capped / capped.sum(), rtol=1e-3
    )

    # value sampler: ρ of the steps t..t+7 of t's segment, capped at 2
    seg = flat.seg_end
    assert seg[np.flatnonzero(actor[1:] != actor[:-1])].all()  # never across the two actors
    n = len(flat)
    traj = np.empty(n)
    for t in range(n):
        s, k = 0.0, t
        while True:
            s += log_rho[k]
            if seg[k] or k == t + rc.traj_horizon - 1:
                break
            k += 1
        traj[t] = min(s, np.log(rc.traj_clip))
    np.testing.assert_allclose(res.traj_log_ratio, traj, atol=1e-4)

    # V-trace, backwards row by row: δ_t = min(ρ̄, ρ_t)(r + γV' − V), c_t = λ_t·min(c̄, ρ_t)
    with torch.no_grad():
        c_agent = agents[6]
        v = c_agent.v(c_agent.normalizer(torch.from_numpy(obs))).double().numpy()
        v_next = c_agent.v(c_agent.normalizer(torch.from_numpy(flat.next_obs))).double().numpy()
    lam = rc.lam ** (3 - np.arange(n) // batch + 1.0)  # four batches, the oldest first
    targets = np.empty(n)
    acc = 0.0
    for t in reversed(range(n)):
        if seg[t]:
            boot, acc = (0.0 if flat.terminated[t] else v_next[t]), 0.0
        else:
            boot = v[t + 1]
        delta = min(rc.rho_bar, rho[t]) * (flat.rewards[t] + rc.gamma * boot - v[t])
        acc = delta + rc.gamma * lam[t] * min(rc.c_bar, rho[t]) * acc
        targets[t] = v[t] + acc
    np.testing.assert_allclose(res.lambdas, lam)
    np.testing.assert_allclose(res.vtrace_targets, targets, rtol=1e-4, atol=1e-4)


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
        # Two batches of 100 can come from one survivor in 4 s while the other is in a reset
        # movej (2 s or more, no steps): each is given the same 45 s to step on.
        watch.wait(
            lambda: all(watch.get("actor", "steps", 0, pid=a) > steps[a] + 50 for a in steps),
            45,
            "both surviving actors stepping",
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
