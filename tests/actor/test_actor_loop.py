"""The RT loop on real MuJoCo envs (fast clock): chunks, log-probs, swaps, holds."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Iterator

import gymnasium as gym
import numpy as np
import pytest
import torch

from ppor.actor.bus_side.feeder import WeightsFeeder
from ppor.actor.loop_side.loop import ActorLoop, LoopConfig
from ppor.actor.loop_side.policy_slot import AgentOffers, PolicyHandle, PolicySlot
from ppor.actor.loop_side.telemetry import OVERRUN_PHASES
from ppor.clock import FastClock, RealtimeClock
from ppor.envs.registry import make_env
from ppor.policy.networks import Agent
from ppor.policy.weights import agent_to_weights
from ppor.protocol import keys
from ppor.protocol.codec import pack
from ppor.protocol.messages import Encoder, RolloutChunk, Stats, Weights, decode, encode
from ppor.protocol.transport import InMemoryHub

RUN = "loop-test"


class ListOutbox:
    """An in-memory outbox with an optional capacity (put says False when full)."""

    def __init__(self, capacity: int | None = None) -> None:
        self.capacity = capacity
        self.chunks: list[RolloutChunk] = []
        self._lock = threading.Lock()

    def put(self, chunk: RolloutChunk) -> bool:
        with self._lock:
            if self.capacity is not None and len(self.chunks) >= self.capacity:
                return False
            self.chunks.append(chunk)
            return True

    def take_all(self) -> list[RolloutChunk]:
        with self._lock:
            out, self.chunks = self.chunks, []
            return out


class Recording(gym.Wrapper):
    """Records the actions the env receives; calls `on_step(n)` inside step n (mid-cycle)."""

    def __init__(self, env: gym.Env, on_step: Callable[[int], None] | None = None) -> None:
        super().__init__(env)
        self.received: list[np.ndarray] = []
        self.on_step = on_step

    def step(self, action: np.ndarray):  # type: ignore[no-untyped-def]
        self.received.append(np.array(action))
        if self.on_step is not None:
            self.on_step(len(self.received) - 1)
        return self.env.step(action)


def agent_for(env: gym.Env, seed: int, log_std: float = 0.0) -> Agent:
    torch.manual_seed(seed)
    agent = Agent(env.observation_space.shape[0], env.action_space.shape[0])
    rng = np.random.default_rng(seed)
    d = agent.obs_dim
    agent.normalizer.load_arrays(rng.normal(size=d), rng.uniform(0.5, 2.0, size=d), 100.0)
    with torch.no_grad():
        agent.pi.log_std.fill_(log_std)
    agent.eval()
    return agent


def rows(chunks: list[RolloutChunk]) -> dict[str, np.ndarray]:
    fields = [f.name for f in dataclasses.fields(RolloutChunk) if f.name not in ("actor_id",)]
    out = {k: np.concatenate([getattr(c, k) for c in chunks]) for k in fields if k != "chunk_seq"}
    out["chunk_seq"] = np.array([c.chunk_seq for c in chunks])
    return out


def run_in_thread(loop: ActorLoop, max_steps: int) -> threading.Thread:
    th = threading.Thread(target=loop.run, args=(max_steps,), daemon=True)
    th.start()
    return th


def wait_for(cond: Callable[[], object], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return bool(cond())


@pytest.fixture(scope="module")
def ur5() -> Iterator[gym.Env]:
    env = make_env("ur5-sim", 0, clock="fast")
    yield env
    env.close()


@pytest.mark.parametrize(
    ("name", "episode", "steps"), [("ur5-sim", 100, 250), ("fetchreach-dense", 50, 130)]
)
def test_chunks_are_contiguous_and_carry_the_acting_logp(
    name: str, episode: int, steps: int
) -> None:
    options = {"clock": "fast"} if name == "ur5-sim" else {}
    env = Recording(make_env(name, 3, **options))
    agent = agent_for(env, 1, log_std=0.7)  # wide: many sampled actions leave the box
    slot, out = PolicySlot(), ListOutbox()
    slot.offer(PolicyHandle(agent, 5, 5))
    cfg = LoopConfig(chunk_max=32, seed=3)
    loop = ActorLoop(env, FastClock(), slot, out, actor_id="a1", config=cfg, seq_base=1000,
                     episode_base=70)  # fmt: skip
    assert loop.run(steps) == steps
    env.close()
    chunks = out.chunks
    r = rows(chunks)
    n = len(r["obs"])
    assert n == steps and loop.steps == steps
    assert all(c.actor_id == "a1" and 1 <= len(c) <= 32 for c in chunks)
    assert r["chunk_seq"].tolist() == list(range(1000, 1000 + len(chunks)))
    # a chunk never spans two episodes; episodes are numbered from the base, in order
    assert all(len(set(c.episode_id.tolist())) == 1 for c in chunks)
    ep = r["episode_id"]
    assert ep[0] == 70 and set(np.diff(ep).tolist()) <= {0, 1}
    ends = np.flatnonzero(r["truncated"] | r["terminated"])
    assert ends.tolist() == list(range(episode - 1, n, episode))
    same = ep[1:] == ep[:-1]
    np.testing.assert_array_equal(r["next_obs"][:-1][same], r["obs"][1:][same])
    assert np.all(r["policy_version"] == 5)
    # mu(a|s) is the acting policy's log-prob of the stored (unclipped) action
    logp, _ = agent.evaluate(r["obs"], r["action"])
    np.testing.assert_allclose(r["logp_mu"], logp, atol=1e-4)
    received = np.array(env.received)
    low, high = env.action_space.low, env.action_space.high
    assert np.any(np.abs(r["action"]) > 1.0), "the test needs actions outside the box"
    np.testing.assert_array_equal(received, np.clip(r["action"], low, high))
    s = loop.stats()
    assert s["episodes"] == steps // episode and s["cycles"] == steps
    assert "return_mean_100" in s and s["policy_version"] == 5
    if name == "fetchreach-dense":
        assert "success_mean_100" in s


def test_weights_swap_between_cycles(ur5: gym.Env) -> None:
    a0, a1 = agent_for(ur5, 10), agent_for(ur5, 11)
    slot, out = PolicySlot(), ListOutbox()
    k = 37

    stamped: list[int] = []

    def offer_mid_cycle(i: int) -> None:
        if i == k:  # inside env.step of row k: that row keeps the policy it acted with
            stamped.append(time.monotonic_ns())
            slot.offer(PolicyHandle(a1, 1, 1, stamped[0]))

    env = Recording(ur5, offer_mid_cycle)
    slot.offer(PolicyHandle(a0, 0, 0))
    loop = ActorLoop(env, FastClock(), slot, out, config=LoopConfig(seed=4))
    loop.run(80)
    r = rows(out.chunks)
    v = r["policy_version"]
    assert v[: k + 1].tolist() == [0] * (k + 1) and v[k + 1 :].tolist() == [1] * (80 - k - 1)
    lp0, _ = a0.evaluate(r["obs"][: k + 1], r["action"][: k + 1])
    lp1, _ = a1.evaluate(r["obs"][k + 1 :], r["action"][k + 1 :])
    np.testing.assert_allclose(r["logp_mu"], np.concatenate([lp0, lp1]), atol=1e-4)
    s = loop.stats()
    assert s["swaps"] == 2 and s["policy_version"] == 1
    # one timed swap (a0 had no stamp): from its stamp to row k+1's act, inside the run
    elapsed_ms = (time.monotonic_ns() - stamped[0]) / 1e6
    assert loop.telemetry.latencies == 1 and 0.0 < s["weights_latency_max_ms"] <= elapsed_ms
    assert s["weights_latency_p50_ms"] == s["weights_latency_max_ms"]


def test_swap_from_another_thread_lands_whole_at_one_boundary(ur5: gym.Env) -> None:
    agents = [agent_for(ur5, 20 + i) for i in range(6)]
    slot, out = PolicySlot(), ListOutbox()
    slot.offer(PolicyHandle(agents[0], 0, 0))
    loop = ActorLoop(ur5, FastClock(), slot, out, config=LoopConfig(seed=5))
    th = run_in_thread(loop, 600)
    for i in range(1, 6):
        assert wait_for(lambda i=i: loop.steps >= i * 90)
        slot.offer(PolicyHandle(agents[i], i, i))
    th.join(30)
    r = rows(out.chunks)
    v = r["policy_version"]
    assert np.all(np.diff(v) >= 0) and v[0] == 0
    switches = np.flatnonzero(np.diff(v))
    assert len(switches) >= 1 and len(switches) == len(set(v.tolist())) - 1
    for ver in set(v.tolist()):  # every row acted with exactly the policy it is tagged with
        m = v == ver
        lp, _ = agents[ver].evaluate(r["obs"][m], r["action"][m])
        np.testing.assert_allclose(r["logp_mu"][m], lp, atol=1e-4)


def test_waits_for_first_weights_then_lockstep_waits_for_each_iteration(ur5: gym.Env) -> None:
    slot, out = PolicySlot(), ListOutbox()
    loop = ActorLoop(ur5, FastClock(), slot, out, config=LoopConfig(lockstep_batch=40, seed=6))
    th = run_in_thread(loop, 120)
    time.sleep(0.3)
    assert loop.steps == 0 and loop.holding == "weights"
    slot.offer(PolicyHandle(agent_for(ur5, 30), 0, 0))
    assert wait_for(lambda: loop.holding == "lockstep")
    time.sleep(0.2)
    assert loop.steps == 40  # the batch boundary: no step until iteration >= 1
    assert sum(len(c) for c in out.chunks) == 40  # the partial chunk went out first
    slot.offer(PolicyHandle(agent_for(ur5, 31), 1, 0))  # a newer version, same iteration
    time.sleep(0.2)
    assert loop.steps == 40 and loop.policy is not None and loop.policy.version == 1
    slot.offer(PolicyHandle(agent_for(ur5, 32), 2, 1))
    assert wait_for(lambda: loop.steps == 80 and loop.holding == "lockstep")
    slot.offer(PolicyHandle(agent_for(ur5, 33), 3, 2))
    th.join(30)
    assert not th.is_alive() and loop.steps == 120
    r = rows(out.chunks)
    v = r["policy_version"]
    assert v.tolist() == [0] * 40 + [2] * 40 + [3] * 40
    # the holds at steps 40 and 80 fall inside 100-step episodes: the arm was stopped and
    # the episode went on from a fresh observation (joint speeds 0, a gap in the data)
    assert loop.halts == 2
    for t in (40, 80):
        assert not np.array_equal(r["next_obs"][t - 1], r["obs"][t])
        assert np.abs(r["obs"][t][2:4]).max() < 0.05  # joint speeds, in units of speed_max
        assert r["episode_id"][t] == r["episode_id"][t - 1]
    s = loop.stats()
    assert s["weights_wait_s"] >= 0.25 and s["lockstep_wait_s"] >= 0.35
    assert 0.0 < s["idle_fraction"] < 1.0


def test_full_outbox_finishes_the_episode_then_holds_without_dropping(ur5: gym.Env) -> None:
    slot, out = PolicySlot(), ListOutbox(capacity=3)
    slot.offer(PolicyHandle(agent_for(ur5, 40), 0, 0))
    loop = ActorLoop(ur5, FastClock(), slot, out, config=LoopConfig(chunk_max=16, seed=7))
    th = run_in_thread(loop, 300)
    assert wait_for(lambda: loop.holding == "backpressure")
    time.sleep(0.2)
    assert loop.steps == 100  # the episode was finished, the next one not begun
    assert len(out.chunks) == 3 and len(loop.held) == 4  # 7 chunks of 16 rows per episode
    got = out.take_all()
    out.capacity = None  # room again: the held chunks go out, in order, and it goes on
    th.join(30)
    got += out.take_all()
    r = rows(got)
    assert len(r["obs"]) == 300
    assert r["chunk_seq"].tolist() == list(range(len(got)))
    assert loop.stats()["backpressure_wait_s"] >= 0.15


def _weights_wire(w: Weights, sender: str = "learner/l0") -> bytes:
    """Weights on the wire without the sender's checks: what a buggy learner could send."""
    body = {f.name: f.metadata["spec"].to_wire(getattr(w, f.name)) for f in dataclasses.fields(w)}
    env = {"schema": "weights", "v": 1, "run": RUN, "sender": sender, "seq": 0}
    return pack({**env, "t_ns": time.monotonic_ns(), "body": body})


def test_nan_weights_are_refused_and_never_reach_the_policy(ur5: gym.Env) -> None:
    hub = InMemoryHub()
    learner, actor = hub.transport(), hub.transport()
    stop = threading.Event()
    slot = PolicySlot()
    feeder = WeightsFeeder(actor, RUN, AgentOffers(slot), 8, 2, stop, query_every_s=60.0)
    try:
        bad = agent_to_weights(agent_for(ur5, 50), 3, iteration=3)
        name = next(iter(bad.params))
        bad.params[name][0] = np.nan
        bad = dataclasses.replace(bad, digest="")  # a digest that matches the NaN params
        learner.publish(keys.weights(RUN), _weights_wire(bad))
        assert hub.flush()
        assert wait_for(lambda: feeder.receiver.counts().get("refused.non_finite") == 1)
        time.sleep(0.1)
        assert slot.take() is None and feeder.version == -1
        good = agent_to_weights(agent_for(ur5, 51), 4, iteration=4)
        learner.publish(keys.weights(RUN), Encoder(RUN, "learner/l0").encode(good))
        assert wait_for(lambda: feeder.version == 4)
        handle = slot.take()
        assert handle is not None and handle.version == 4 and handle.iteration == 4
        assert all(torch.isfinite(p).all() for p in handle.agent.parameters())
        assert handle.t_ns is not None
    finally:
        stop.set()
        feeder.close()
        hub.close()


def test_stats_encode_before_and_after_episodes(ur5: gym.Env) -> None:
    slot, out = PolicySlot(), ListOutbox()
    loop = ActorLoop(ur5, FastClock(), slot, out, config=LoopConfig(seed=8))
    values = loop.stats()
    assert "return_mean_100" not in values and "policy_version" not in values
    for v in (values, {}):
        payload = encode(Stats(role="actor", process_id="a", weights_version=-1, values=v),
                         run=RUN, sender="actor/a", seq=0)  # fmt: skip
        assert decode(payload, Stats).msg.values == v
    slot.offer(PolicyHandle(agent_for(ur5, 60), 0, 0))
    loop.run(120)
    values = loop.stats()
    assert values["episodes"] == 1 and values["steps"] == 120 and values["chunks"] == 2
    encode(Stats(role="actor", process_id="a", weights_version=0, values=values),
           run=RUN, sender="actor/a", seq=1)  # fmt: skip


def test_recycled_agents_never_change_under_the_loop(ur5: gym.Env) -> None:
    hub = InMemoryHub()
    learner, actor = hub.transport(), hub.transport()
    stop = threading.Event()
    slot = PolicySlot()
    offers = AgentOffers(slot)
    feeder = WeightsFeeder(actor, RUN, offers, 8, 2, stop, query_every_s=60.0)
    enc = Encoder(RUN, "learner/l0")
    probe = np.random.default_rng(0).normal(size=(16, 8)).astype(np.float32)
    acts = np.zeros((16, 2), np.float32)
    try:
        sources = {v: agent_for(ur5, 100 + v) for v in range(12)}
        expected = {v: a.evaluate(probe, acts)[0] for v, a in sources.items()}
        in_hand: list[PolicyHandle] = []  # what the loop would be acting with
        for v, agent in sources.items():
            learner.publish(keys.weights(RUN), enc.encode(agent_to_weights(agent, v)))
            assert wait_for(lambda v=v: feeder.version == v)
            if v % 3 == 0:  # the loop takes only some versions; the others are replaced
                got = slot.take()
                assert got is not None and got.version == v
                in_hand.append(got)
            current = in_hand[-1]
            np.testing.assert_allclose(
                current.agent.evaluate(probe, acts)[0], expected[current.version], atol=1e-6
            )
        assert len({id(a) for a in offers._pool}) == len(offers._pool) <= 4
    finally:
        stop.set()
        feeder.close()
        hub.close()


def test_an_overrun_names_the_phase_its_time_went_to(ur5: gym.Env) -> None:
    """A late cycle is logged with where its period went, so an own overrun points at its
    cause: here an env step that stalled 60 ms in a 20 ms loop."""
    stall = 5

    def on_step(n: int) -> None:
        if n == stall:
            time.sleep(0.06)

    env = Recording(ur5, on_step)
    slot, out = PolicySlot(), ListOutbox()
    slot.offer(PolicyHandle(agent_for(ur5, 61), 0, 0))
    loop = ActorLoop(env, RealtimeClock(0.02), slot, out, config=LoopConfig(dt=0.02, seed=9))
    loop.run(10)
    events, phases = loop.telemetry.overrun_events(), loop.telemetry.overrun_phases()
    assert len(events) == len(phases) == loop.telemetry.overruns >= 1
    (due, late), ph = max(zip(events, phases, strict=True), key=lambda e: e[0][1])
    assert set(ph) == set(OVERRUN_PHASES)
    parts = ("tail", "swap", "act", "env", "wait")
    assert sum(ph[k] for k in parts) == 20_000_000 + late  # the period, split without a gap
    assert late >= 40_000_000  # the event is the late stretch: from `due`, the period's end
    assert ph["env"] >= 60_000_000 and max(ph[k] for k in parts) == ph["env"]
    assert ph["clock_busy"] >= 60_000_000  # the loop's clock saw the work run long...
    assert ph["clock_late"] >= 30_000_000  # ...and woke that late after its deadline
