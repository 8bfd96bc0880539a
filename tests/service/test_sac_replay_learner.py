"""SAC on the service, in one process over the in-memory transport: the replay server's
uniform FIFO, and the SAC learner's pacing, weights and exact resume."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
import torch
from test_replay_server import chunks_from_env, make_server, wait_for

from ppor.learner.sac.presets import get_sac_preset
from ppor.learner.sac.process import SACLearnerProcess, SACLearnerSpec, updates_due
from ppor.policy.sac_networks import SACActingPolicy
from ppor.policy.weights import weights_to_agent
from ppor.protocol import keys
from ppor.protocol.messages import (
    Encoder,
    Receiver,
    RolloutAck,
    RolloutChunk,
    TransitionReply,
    TransitionRequest,
    Weights,
)
from ppor.protocol.transport import InMemoryHub
from ppor.replaymath.stores import FifoStoreConfig

RUN = "t"
LOW, HIGH = (-1.0, -1.0), (1.0, 1.0)  # ur5-sim's action box


@pytest.fixture(scope="module")
def chunks() -> list[RolloutChunk]:
    return chunks_from_env(12, 50)


def ask(t, rows: int, seed: int | None = 1) -> TransitionReply:
    enc = Encoder(RUN, "learner/l")
    req = TransitionRequest(request_id="r1", batch_size=rows, seed=seed if rows else None)
    raw = t.get(keys.transitions(RUN), enc.encode(req), 5.0)
    return Receiver(TransitionReply, run=RUN).receive(raw).msg


def publish(t, chunks: list[RolloutChunk]) -> None:
    enc = Encoder(RUN, "actor/a0")
    for c in chunks:
        t.publish(keys.rollouts(RUN, c.actor_id), enc.encode(c))


def test_fifo_serves_uniform_draws_of_stored_rows_and_survives_a_restart(tmp_path, chunks):
    hub = InMemoryHub()
    server = make_server(hub, tmp_path, FifoStoreConfig(400))
    t = hub.transport()
    empty = ask(t, 8)
    assert empty.error is not None and "empty" in empty.error and empty.added == 0
    publish(t, chunks[:10])
    wait_for(lambda: server.counters["chunks_accepted"] == 10)
    count = ask(t, 0)
    assert (count.stored, count.added, len(count)) == (400, 500, 0)  # FIFO capacity 400
    assert count.episodes == server.store.episodes.total and count.error is None
    r = ask(t, 256)
    assert len(r) == 256 and r.error is None
    # every drawn row is a row the actors sent, with its own next obs, action and reward,
    # and only the newest 400 (the FIFO dropped the oldest 100)
    newest = {
        c.obs[i].tobytes(): (c.next_obs[i], c.action[i], c.reward[i], c.terminated[i])
        for c in chunks[2:10]
        for i in range(len(c))
    }
    for i in range(len(r)):
        nxt, act, rew, term = newest[r.obs[i].tobytes()]
        np.testing.assert_array_equal(r.next_obs[i], nxt)
        np.testing.assert_array_equal(r.action[i], act)
        assert r.reward[i] == rew and r.terminated[i] == term
    assert len({r.obs[i].tobytes() for i in range(len(r))}) > 100  # uniform, not one row
    # no batches and no recompute in SAC mode
    version, st = server._stats()
    assert version == -1 and st["batches"] == 0 and st["buffer_version"] == -1
    fifo = server.store.fifo
    before = {f: getattr(fifo, f)[: fifo.size].copy() for f in ("obs", "actions")}
    server.close()

    again = make_server(hub, tmp_path, FifoStoreConfig(400))
    assert again.counters["restored_chunks"] == 10
    assert (again.store.fifo.size, again.store.fifo.added, again.store.fifo.pos) == (400, 500, 100)
    for f, arr in before.items():
        np.testing.assert_array_equal(getattr(again.store.fifo, f)[:400], arr)
    # the same seed draws the same rows from the restored FIFO
    np.testing.assert_array_equal(ask(t, 64, seed=7).obs, ask(t, 64, seed=7).obs)
    again.close()
    hub.close()


def test_fifo_refuses_chunks_of_other_sizes_and_a_ppo_server_refuses_sac_requests(tmp_path, chunks):
    hub = InMemoryHub()
    server = make_server(hub, tmp_path / "sac", FifoStoreConfig(1000))
    t = hub.transport()
    acks: list[RolloutAck] = []
    rx = Receiver(RolloutAck, run=RUN)
    t.subscribe(keys.acks(RUN, "*"), lambda k, p: acks.append(rx.receive(p).msg))
    publish(t, chunks[:2])
    c = chunks[2]
    wide = dataclasses.replace(
        c, actor_id="wide", obs=np.hstack([c.obs, c.obs]), next_obs=np.hstack([c.obs, c.obs])
    )
    publish(t, [wide])
    wait_for(lambda: server.counters["chunks_unfit"] == 1)
    assert ask(t, 0).added == 100  # only the two chunks that fit
    assert {a.actor_id for a in acks} == {"a0"}  # the unfit chunk is not acknowledged
    server.close()

    ppo = make_server(hub, tmp_path / "ppo")
    r = ask(t, 16)
    assert r.error is not None and "family ppo" in r.error and len(r) == 0
    ppo.close()
    hub.close()


def test_updates_due_follows_sb3s_schedule() -> None:
    cfg = get_sac_preset("ur5-sac")  # learning_starts 100, train_freq 1, gradient_steps 1
    assert [updates_due(cfg, n) for n in (0, 100, 101, 250)] == [0, 0, 1, 150]
    every4 = dataclasses.replace(cfg, train_freq=4, gradient_steps=2)
    # SB3 trains at t = 104, 108, ... (t > 100 and t % 4 == 0), 2 steps each
    assert [updates_due(every4, n) for n in (103, 104, 111, 112)] == [0, 2, 4, 6]


def small_spec(tmp_path, total: int) -> SACLearnerSpec:
    cfg = dataclasses.replace(get_sac_preset("ur5-sac"), batch_size=100, minibatch_size=32)
    return SACLearnerSpec(cfg, 8, 2, LOW, HIGH, total, seed=3, run_dir=tmp_path, publish_every=8)


def state_of(learner: SACLearnerProcess) -> dict:
    return {
        "agent": {k: v.clone() for k, v in learner.agent.state_dict().items()},
        "updater": learner.updater.state_dict(),
        "rng": learner.rng.bit_generator.state,
    }


def assert_same(a, b, where: str = "") -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_sac_learner_keeps_the_ratio_publishes_actor_weights_and_resumes_exactly(tmp_path, chunks):
    hub = InMemoryHub()
    server = make_server(hub, tmp_path, FifoStoreConfig(10_000))
    t = hub.transport()
    weights: list[Weights] = []
    wrx = Receiver(Weights, run=RUN)
    t.subscribe(keys.weights(RUN), lambda k, p: weights.append(wrx.receive(p).msg))
    spec = small_spec(tmp_path, total=400)
    learner = SACLearnerProcess(hub.transport(), RUN, spec)
    alpha0 = learner.agent.log_alpha.item()
    publish(t, chunks[:6])  # 300 transitions: 200 updates are due
    wait_for(lambda: server.counters["chunks_accepted"] == 6)
    while learner.step():
        pass
    assert learner.updater.updates == updates_due(spec.cfg, 300) == 200
    assert learner.update_to_data() == pytest.approx(1.0)
    assert learner.iteration == 3  # rows at 100, 200 and 300 transitions
    assert (tmp_path / "learner.pt").exists()
    assert learner.agent.log_alpha.item() != alpha0  # the temperature was tuned
    # the weights an actor gets act as the learner's actor does, scaled to the env's box:
    # one version per 8 steps, the last at step 200
    assert [x.meta["updates"] for x in weights] == list(range(0, 201, 8))
    w = weights[-1]
    assert w.version == learner.version and w.meta["family"] == "sac"
    pol = weights_to_agent(w)
    assert isinstance(pol, SACActingPolicy)
    obs = chunks[0].obs[:1]
    with torch.no_grad():
        mine = torch.tanh(learner.agent.actor.dist(torch.from_numpy(obs))[0])[0].numpy()
    theirs, logp = pol.act(obs[0], np.random.default_rng(0), deterministic=True)
    np.testing.assert_allclose(theirs, mine, atol=1e-6)
    assert np.isfinite(logp)
    learner.save()
    saved = state_of(learner)
    learner.close()

    # a restarted learner holds exactly the saved networks, targets, temperature,
    # optimisers and RNGs, and goes on from there to the end of the run
    again = SACLearnerProcess(hub.transport(), RUN, spec, resume=True)
    assert_same(state_of(again), saved)
    assert again.version == learner.version and again.updater.updates == 200
    publish(t, chunks[6:10])
    wait_for(lambda: server.counters["chunks_accepted"] == 10)
    worker = threading.Thread(target=again.run_forever)
    worker.start()
    worker.join(60)
    assert again.state == "done" and again.updater.updates == updates_due(spec.cfg, 400)
    assert again.iteration == 4
    again.close()
    server.close()
    hub.close()


def test_sac_learner_waits_for_transitions_without_updating(tmp_path, chunks):
    hub = InMemoryHub()
    server = make_server(hub, tmp_path, FifoStoreConfig(1000))
    learner = SACLearnerProcess(hub.transport(), RUN, small_spec(tmp_path, total=400))
    publish(hub.transport(), chunks[:2])  # 100 transitions: not beyond learning_starts
    wait_for(lambda: server.counters["chunks_accepted"] == 2)
    t0 = time.monotonic()
    assert not learner.step()
    assert learner.state == "waiting for transitions" and learner.updater.updates == 0
    assert time.monotonic() - t0 < 2.0
    learner.close()
    server.close()
    hub.close()
