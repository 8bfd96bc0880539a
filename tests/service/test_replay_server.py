"""The replay server over the in-memory transport: durability, dedup, batches, sampling."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from ppor.envs.collector import Collector
from ppor.envs.registry import make_env
from ppor.learner.presets import get_preset
from ppor.learner.process import LearnerProcess, LearnerSpec
from ppor.policy.evaluation import evaluate_buffer
from ppor.policy.networks import Agent
from ppor.policy.weights import agent_to_weights
from ppor.protocol import keys
from ppor.protocol.messages import (
    BatchRequest,
    Encoder,
    OnPolicyBatch,
    Receiver,
    RolloutAck,
    RolloutChunk,
    SampleReply,
    SampleRequest,
)
from ppor.protocol.transport import InMemoryHub
from ppor.replay.assembly import BatchAssembler
from ppor.replay.server import ReplayServer, ReplayServerConfig
from ppor.replaymath.recompute import RecomputeConfig, recompute, recompute_to_meta
from ppor.replaymath.stores import BatchStoreConfig
from ppor.replaymath.wire import derive_seg_end

RUN = "t"


def chunks_from_env(
    n_chunks: int, rows: int, seed: int = 0, actor_id: str = "a0"
) -> list[RolloutChunk]:
    """Real UR5-sim transitions from a random-init policy, cut into chunks like an actor."""
    env = make_env("ur5-sim", seed=seed)
    agent = Agent(8, 2)
    col = Collector(env, agent, seed)
    out = []
    ep = 0
    for seq in range(n_chunks):
        b, _ = col.collect(rows)
        eps = np.empty(rows, np.int64)
        for t in range(rows):
            eps[t] = ep
            if b.terminated[t] or b.truncated[t]:
                ep += 1
        out.append(
            RolloutChunk(
                actor_id=actor_id, chunk_seq=seq, obs=b.obs, next_obs=b.next_obs, action=b.actions,
                reward=b.rewards, terminated=b.terminated, truncated=b.truncated,
                logp_mu=b.logp_mu, policy_version=b.policy_version, episode_id=eps,
            )
        )  # fmt: skip
    return out


@pytest.fixture(scope="module")
def chunks() -> list[RolloutChunk]:
    return chunks_from_env(12, 50)


def wait_for(cond, timeout=10.0):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


def make_server(hub, tmp_path, store=None):
    store = store or BatchStoreConfig(batch_size=200, buffer_size=400)
    return ReplayServer(hub.transport(), RUN, tmp_path, ReplayServerConfig(store, fsync=True))


def test_acks_dedup_batches_and_restart_restores_exactly(tmp_path, chunks) -> None:
    hub = InMemoryHub()
    server = make_server(hub, tmp_path)
    actor = hub.transport()
    acks: list[RolloutAck] = []
    rx = Receiver(RolloutAck, run=RUN)
    actor.subscribe(keys.acks(RUN, "a0"), lambda k, p: acks.append(rx.receive(p).msg))
    enc = Encoder(RUN, "actor/a0")
    for c in chunks[:9]:
        actor.publish(keys.rollouts(RUN, "a0"), enc.encode(c))
    actor.publish(keys.rollouts(RUN, "a0"), enc.encode(chunks[3]))  # a resend
    wait_for(lambda: len(acks) == 10)
    assert acks[-1].through == 8 and acks[-1].acked(3)
    st = server._stats()[1]
    assert st["chunks_accepted"] == 9 and st["chunks_duplicate"] == 1
    assert st["batches"] == 2 and st["size"] == 400 and st["pending_rows"] == 50
    flat_before = server.store.buffer.flat()
    server.close()

    # "kill" and restart: the log restores the same buffer and batches, bit for bit
    server2 = make_server(hub, tmp_path)
    assert server2.counters["restored_chunks"] == 9
    flat_after = server2.store.buffer.flat()
    for f in ("obs", "actions", "rewards", "logp_mu", "seg_end"):
        np.testing.assert_array_equal(getattr(flat_before, f), getattr(flat_after, f))
    # the resent duplicate is still recognised after the restart
    actor.publish(keys.rollouts(RUN, "a0"), enc.encode(chunks[5]))
    wait_for(lambda: server2.counters["chunks_duplicate"] == 1)
    # batches are pulled by id: batch 0, then 1, then nothing yet
    benc = Encoder(RUN, "learner/l")
    brx = Receiver(OnPolicyBatch, run=RUN)
    got0 = brx.receive(actor.get(keys.batch_query(RUN), benc.encode(BatchRequest(after=-1))))
    got1 = brx.receive(actor.get(keys.batch_query(RUN), benc.encode(BatchRequest(after=0))))
    assert got0.msg.batch_id == 0 and got1.msg.batch_id == 1 and len(got1.msg) == 200
    assert actor.get(keys.batch_query(RUN), benc.encode(BatchRequest(after=1)), 0.5) is None
    server2.close()
    hub.close()


def test_torn_log_tail_is_cut_and_acked_chunks_survive(tmp_path, chunks) -> None:
    hub = InMemoryHub()
    server = make_server(hub, tmp_path)
    enc = Encoder(RUN, "actor/a0")
    t = hub.transport()
    for c in chunks[:3]:
        t.publish(keys.rollouts(RUN, "a0"), enc.encode(c))
    wait_for(lambda: server.counters["chunks_accepted"] == 3)
    server.close()
    with open(tmp_path / "replay" / "chunks.log", "ab") as fh:
        fh.write(b"PPRC\x10\x00\x00\x00garbage")  # a crash in the middle of a write
    server2 = make_server(hub, tmp_path)
    assert server2.counters["restored_chunks"] == 3 and server2.log.torn_bytes > 0
    server2.close()
    hub.close()


def test_sampling_waits_for_recompute_of_the_asked_version(tmp_path, chunks) -> None:
    hub = InMemoryHub()
    server = make_server(hub, tmp_path)
    t = hub.transport()
    enc = Encoder(RUN, "learner/l")
    for c in chunks[:8]:
        t.publish(keys.rollouts(RUN, "a0"), Encoder(RUN, "actor/a0").encode(c))
    wait_for(lambda: server._stats()[1]["size"] == 400)
    rx = Receiver(SampleReply, run=RUN)
    req = SampleRequest(request_id="r1", kind="policy", batch_size=64, weights_version=3, seed=1)
    reply = rx.receive(t.get(keys.sample(RUN), enc.encode(req))).msg
    assert reply.error is not None and "empty" in reply.error
    agent = Agent(8, 2)
    t.publish(keys.weights(RUN), enc.encode(agent_to_weights(agent, 2)))
    wait_for(lambda: server.store.snapshot is not None)
    reply = rx.receive(t.get(keys.sample(RUN), enc.encode(req))).msg
    assert reply.error is not None and "stale" in reply.error
    t.publish(keys.weights(RUN), enc.encode(agent_to_weights(agent, 3)))
    wait_for(lambda: server.store.snapshot is not None and server.store.snapshot.version == 3)
    reply = rx.receive(t.get(keys.sample(RUN), enc.encode(req))).msg
    assert reply.error is None and reply.obs.shape == (64, 8) and reply.buffer_version == 3
    # the same seed draws the same rows
    again = rx.receive(t.get(keys.sample(RUN), enc.encode(req))).msg
    np.testing.assert_array_equal(reply.obs, again.obs)
    assert 0.0 < reply.ess_frac <= 1.0
    server.close()
    hub.close()


def test_server_recomputes_with_the_learners_settings_and_reward_scale(tmp_path, chunks) -> None:
    hub = InMemoryHub()
    server = make_server(hub, tmp_path)
    t = hub.transport()
    enc = Encoder(RUN, "learner/l")
    for c in chunks[:8]:
        t.publish(keys.rollouts(RUN, "a0"), Encoder(RUN, "actor/a0").encode(c))
    wait_for(lambda: server._stats()[1]["size"] == 400)
    agent = Agent(8, 2)
    rc = RecomputeConfig(lam=0.9, lambda_decay=False, policy_rho_clip=1.1, traj_horizon=3)
    meta = dict(recompute=recompute_to_meta(rc), reward_scale=0.05)
    t.publish(keys.weights(RUN), enc.encode(agent_to_weights(agent, 1, **meta)))
    wait_for(lambda: server.store.snapshot is not None and server.store.snapshot.version == 1)
    flat, ages = server.store.buffer.flat(), server.store.buffer.ages()
    want = recompute(flat, ages, *evaluate_buffer(agent, flat), rc, 0.05)
    np.testing.assert_allclose(server.store.snapshot.result.vtrace_targets, want.vtrace_targets)
    np.testing.assert_allclose(server.store.snapshot.result.returns, want.returns)
    # settings that cannot be right are refused and counted, and the snapshot stays
    bad = dict(recompute='{"gamma": 3}', reward_scale=0.05)
    t.publish(keys.weights(RUN), enc.encode(agent_to_weights(agent, 2, **bad)))
    # one at a time: the server keeps only the newest weights waiting for its recompute
    wait_for(lambda: server.counters["weights_refused"] == 1)
    t.publish(keys.weights(RUN), enc.encode(agent_to_weights(agent, 3, reward_scale=-1.0)))
    wait_for(lambda: server.counters["weights_refused"] == 2)
    assert server.store.snapshot.version == 1
    server.close()
    hub.close()


def learn_from_chunks(hub, spec, chunks) -> LearnerProcess:
    """A learner over ``hub`` that runs until ``spec.total_steps``, fed ``chunks`` as actor a0."""
    learner = LearnerProcess(hub.transport(), RUN, spec)
    worker = threading.Thread(target=learner.run_forever)
    worker.start()
    t = hub.transport()
    enc = Encoder(RUN, "actor/a0")
    for c in chunks:
        t.publish(keys.rollouts(RUN, "a0"), enc.encode(c))
    worker.join(120)
    return learner


def test_learner_and_replay_server_train_together(tmp_path, chunks) -> None:
    hub = InMemoryHub()
    server = make_server(hub, tmp_path)
    cfg = dataclasses.replace(
        get_preset("ur5-replay"), batch_size=200, minibatch_size=50, on_epochs=2,
        off_epochs=2, buffer_size=400,
    )  # fmt: skip
    spec = LearnerSpec(cfg, 8, 2, total_steps=600, seed=0, run_dir=tmp_path)
    learner = learn_from_chunks(hub, spec, chunks[:12])
    assert learner.state == "done" and learner.iteration == 3
    assert learner.version == 6  # two versions per replay iteration, after v0
    assert 0.0 < learner.last_stats["ess_frac_value"] <= 1.0
    assert (tmp_path / "learner.pt").exists()
    learner.close()
    # a restarted learner resumes from its checkpoint
    again = LearnerProcess(hub.transport(), RUN, dataclasses.replace(spec, total_steps=800), True)
    assert again.iteration == 3 and again.last_batch == 2 and again.version == 6
    again.close()
    server.close()
    hub.close()


def test_each_off_policy_round_waits_for_the_servers_recompute_of_its_weights(
    tmp_path, chunks
) -> None:
    """Off-policy rounds in the service (issue 21, hypothesis 4): every round publishes the
    weights it starts from and draws only from R recomputed with them, so an iteration of
    two rounds publishes three versions (two recomputes, then the final weights)."""
    hub = InMemoryHub()
    server = make_server(hub, tmp_path)
    cfg = dataclasses.replace(
        get_preset("ur5-replay"), batch_size=200, minibatch_size=50, on_epochs=1,
        off_epochs=2, buffer_size=400, off_rounds=2,
    )  # fmt: skip
    spec = LearnerSpec(cfg, 8, 2, total_steps=400, seed=0, run_dir=tmp_path)
    learner = learn_from_chunks(hub, spec, chunks[:8])
    assert learner.state == "done" and learner.iteration == 2
    assert learner.version == 6  # three versions per iteration of two rounds
    assert learner.last_stats["off_epochs_run"] == 4.0
    learner.close()
    server.close()
    hub.close()


def test_seg_end_marks_actor_episode_and_gap_changes() -> None:
    obs = np.arange(12, dtype=np.float32).reshape(6, 2)
    nxt = obs + 2.0  # row t's successor is row t+1
    nxt[2] = 99.0  # a gap: the next stored row is not the successor
    term = np.zeros(6, bool)
    trunc = np.zeros(6, bool)
    actor = np.array([0, 0, 0, 0, 1, 1], np.int32)
    ep = np.array([0, 0, 0, 0, 0, 0], np.int64)
    seg = derive_seg_end(obs, nxt, term, trunc, actor, ep)
    np.testing.assert_array_equal(seg, [False, False, True, True, False, True])


def test_batches_of_many_actors_keep_each_rows_actor_and_never_chain_across_them() -> None:
    """Two actors' chunks interleaved (30 rows each, cut mid-episode), and one stalled:
    batches fill from whoever sends, every row keeps its actor, episode and weights version,
    and every actor change ends a segment, even where obs happen to match."""
    a = chunks_from_env(6, 30, seed=1, actor_id="a0")
    b = chunks_from_env(6, 30, seed=2, actor_id="a1")
    stalled = chunks_from_env(1, 30, seed=3, actor_id="a2")
    # a1's first row made equal to a0's successor: only the actor tells them apart
    b[0].obs[0] = a[0].next_obs[-1]
    asm = BatchAssembler(batch_size=100)
    sent = [stalled[0]] + [c for pair in zip(a, b, strict=True) for c in pair]
    batches = [m for c in sent for m in asm.add(c)]
    assert [len(m) for m in batches] == [100, 100, 100] and asm.pending_rows == 90
    enc, rx = Encoder(RUN, "replay/r"), Receiver(OnPolicyBatch, run=RUN)
    rows: dict[str, list] = {"a0": [], "a1": [], "a2": []}
    for m in batches:
        m = rx.receive(enc.encode(m)).msg  # as the learner gets it
        names = [m.actors[i] for i in m.actor_index]
        assert set(m.actors) == set(names)  # only this batch's actors are listed
        for t, name in enumerate(names):
            rows[name].append((m.obs[t], m.policy_version[t], m.episode_id[t]))
        seg = derive_seg_end(
            m.obs, m.next_obs, m.terminated, m.truncated, m.actor_index, m.episode_id
        )
        switch = np.flatnonzero(np.diff(m.actor_index) != 0)
        assert len(switch) > 0 and seg[switch].all()
    # every row of the sent chunks, in its actor's order, exactly once (up to the cut)
    for name, chunks in (("a0", a), ("a1", b), ("a2", stalled)):
        want = np.concatenate([c.obs for c in chunks])[: len(rows[name])]
        np.testing.assert_array_equal(np.array([r[0] for r in rows[name]]), want)
        ver = np.concatenate([c.policy_version for c in chunks])[: len(rows[name])]
        np.testing.assert_array_equal([r[1] for r in rows[name]], ver)
    assert len(rows["a2"]) == 30 and len(rows["a0"]) + len(rows["a1"]) == 270


def test_a_batch_lists_its_own_actors_however_many_came_and_went() -> None:
    """Actors that restart with fresh default ids (sim-<pid>) must not pile up in every
    batch's actors list until the message limit refuses all batches."""
    one = chunks_from_env(1, 10, seed=4)[0]
    asm = BatchAssembler(batch_size=20)
    out = []
    for i in range(1100):
        c = dataclasses.replace(one, actor_id=f"sim-{i}")
        out += asm.add(c)
    assert len(out) == 550
    last = Receiver(OnPolicyBatch, run=RUN).receive(Encoder(RUN, "replay/r").encode(out[-1]))
    assert last is not None and last.msg.actors == ["sim-1098", "sim-1099"]
