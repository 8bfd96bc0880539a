"""The actor's shared memory: the row ring and the weights segments, raced across processes,
and the loop over them giving exactly the chunks it gives in one process."""

from __future__ import annotations

import dataclasses
import multiprocessing
import threading
import time
from collections.abc import Iterator
from multiprocessing import shared_memory
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from ppor.actor.bus_side.assembler import ChunkAssembler
from ppor.actor.bus_side.weights_out import WeightsOut
from ppor.actor.loop_side.loop import ActorLoop, LoopConfig
from ppor.actor.loop_side.policy_slot import PolicyHandle, PolicySlot
from ppor.actor.loop_side.rollouts import RingRollouts
from ppor.actor.loop_side.shared_policy_slot import SharedPolicySlot
from ppor.actor.shared_memory import (
    LOOP_GEN,
    LOOP_STATS,
    ActorBlock,
    decode_stats,
    encode_stats,
)
from ppor.clock import FastClock
from ppor.envs.registry import make_env
from ppor.ipc.ring import RowRing
from ppor.policy.networks import Agent
from ppor.protocol.messages import RolloutChunk

SPAWN = multiprocessing.get_context("spawn")
FIELDS = [("i", "<i8", ()), ("x", "<f4", (5,)), ("flag", "|b1", ())]


# ------------------------------------------------------------------------------- the ring
def _write_rows(name: str, capacity: int, n: int, full: Any) -> None:
    """Writer process: rows 0..n-1, each retried until the ring has room."""
    shm = shared_memory.SharedMemory(name=name)
    ring = RowRing(shm.buf, 0, capacity, FIELDS)
    s = ring.scratch
    waits = 0
    for i in range(n):
        s["i"], s["x"], s["flag"] = i, np.float32(i) + np.arange(5, dtype=np.float32), i % 3 == 0
        while not ring.push():
            waits += 1
            time.sleep(0.0001)
    full.value = waits
    del ring, s


def test_ring_never_loses_or_reorders_a_row_under_a_racing_reader() -> None:
    capacity, n = 64, 30_000
    shm = shared_memory.SharedMemory(create=True, size=RowRing.nbytes(capacity, FIELDS))
    ring = RowRing(shm.buf, 0, capacity, FIELDS, create=True)
    full = SPAWN.Value("q", -1)
    proc = SPAWN.Process(target=_write_rows, args=(shm.name, capacity, n, full), daemon=True)
    proc.start()
    rng = np.random.default_rng(0)
    got: list[np.ndarray] = []
    deadline = time.monotonic() + 120
    try:
        while sum(len(g) for g in got) < n and time.monotonic() < deadline:
            rows = ring.read_new(int(rng.integers(1, 100)))
            got.append(rows.copy())
            if len(rows):
                ring.release(len(rows))
            if rng.random() < 0.3:
                time.sleep(float(rng.uniform(0, 0.002)))  # the writer laps, and waits
        proc.join(30)
    finally:
        if proc.is_alive():
            proc.kill()
    rows = np.concatenate(got)
    assert rows["i"].tolist() == list(range(n))  # every row, once, in order
    np.testing.assert_array_equal(rows["x"][:, 0], rows["i"].astype(np.float32))
    np.testing.assert_array_equal(rows["x"][:, 4] - rows["x"][:, 0], 4.0)
    assert rows["flag"].tolist() == [i % 3 == 0 for i in range(n)]
    assert full.value > 0, "the writer never found the ring full: the race was not tested"
    del ring, rows
    shm.close()
    shm.unlink()


def test_a_full_ring_refuses_instead_of_overwriting() -> None:
    buf = memoryview(bytearray(RowRing.nbytes(8, FIELDS)))
    ring = RowRing(buf, 0, 8, FIELDS, create=True)
    reader = RowRing(buf, 0, 8, FIELDS)
    for i in range(8):
        ring.scratch["i"] = i
        assert ring.push()
    ring.scratch["i"] = 99
    assert not ring.push() and ring.room() == 0
    saved = ring.saved()
    first = reader.read_new(3)
    assert first["i"].tolist() == [0, 1, 2]
    assert not ring.push(saved)  # read but not released: still not overwritable
    reader.release(3)
    assert ring.push(saved) and ring.room() == 2
    assert reader.read_new()["i"].tolist() == [3, 4, 5, 6, 7, 99]
    with pytest.raises(ValueError):
        reader.release(7)


# ------------------------------------------------------------------------------- the loop
@pytest.fixture(scope="module")
def ur5() -> Iterator[gym.Env]:
    env = make_env("ur5-sim", 0, clock="fast")
    yield env
    env.close()


def agent_for(env: gym.Env, seed: int) -> Agent:
    torch.manual_seed(seed)
    agent = Agent(env.observation_space.shape[0], env.action_space.shape[0])
    agent.eval()
    return agent


class ListOutbox:
    def __init__(self, capacity: int | None = None) -> None:
        self.capacity = capacity
        self.chunks: list[RolloutChunk] = []

    def put(self, chunk: RolloutChunk) -> bool:
        if self.capacity is not None and len(self.chunks) >= self.capacity:
            return False
        self.chunks.append(chunk)
        return True


def _fields(c: RolloutChunk) -> dict[str, Any]:
    return {f.name: getattr(c, f.name) for f in dataclasses.fields(c)}


def _same_chunks(a: list[RolloutChunk], b: list[RolloutChunk]) -> None:
    assert [c.chunk_seq for c in a] == [c.chunk_seq for c in b]
    for x, y in zip(a, b, strict=True):
        fx, fy = _fields(x), _fields(y)
        for k, v in fx.items():
            if isinstance(v, np.ndarray):
                assert v.dtype == fy[k].dtype, k
                np.testing.assert_array_equal(v, fy[k], err_msg=k)
            else:
                assert v == fy[k], k


def test_chunks_through_the_ring_are_the_chunks_of_one_process() -> None:
    """Same boundaries (episode end, chunk_max, lockstep, the stop's partial chunk), seqs,
    episode ids and rows; and a ring too small for one episode holds the loop at the
    episode's end, never mid-episode and never dropping a row."""
    cfg = LoopConfig(chunk_max=16, lockstep_batch=70, seed=3)
    # FetchReach (50-step episodes) has no halt(): a hold does not touch the physics, so
    # the two runs see the very same transitions
    envs = [make_env("fetchreach-dense", 0) for _ in range(2)]
    agent = agent_for(envs[0], 1)

    def loop_with(out: Any) -> ActorLoop:
        env = envs.pop()
        slot = PolicySlot()
        for it in range(10):  # every iteration at once: lockstep never holds
            now = time.monotonic_ns()
            slot.offer(PolicyHandle(agent, it, it, now, now))
        return ActorLoop(env, FastClock(), slot, out, actor_id="a7", config=cfg,
                         seq_base=500, episode_base=40)  # fmt: skip

    reference = ListOutbox()
    assert loop_with(reference).run(250) == 250

    block = ActorBlock.create(13, 4, ring_rows=150)
    try:
        rollouts = RingRollouts(block.ring, seq_base=500)
        loop = loop_with(rollouts)
        out = ListOutbox()
        assembler = ChunkAssembler(block.ring, "a7", out)
        th = threading.Thread(target=loop.run, args=(250,), daemon=True)
        th.start()
        deadline = time.monotonic() + 30
        while loop.holding != "backpressure" and time.monotonic() < deadline:
            time.sleep(0.005)
        assert loop.holding == "backpressure"
        time.sleep(0.1)
        assert loop.steps == 200 and len(loop.held) == 50  # episode 4 finished, 5 not begun
        while th.is_alive() or not assembler.drained():
            assembler.pump()
            time.sleep(0.001)
        assert assembler.drained() and not loop.held
        _same_chunks(out.chunks, reference.chunks)
        values = loop.stats()
        assert values["chunks"] == len(reference.chunks)
        assert "weights_arrival_latency_p99_ms" in values and "success_mean_100" in values
        assert set(values) <= {k for k, _ in LOOP_STATS}  # every number reaches the bus
        s = rollouts.stats()
        assert s["rows_written"] == 250 and s["row_write_max_us"] > 0
        assert set(s) <= {k for k, _ in LOOP_STATS}
    finally:
        block.close()


def test_a_full_outbox_fills_the_ring_and_loses_nothing(ur5: gym.Env) -> None:
    block = ActorBlock.create(8, 2, ring_rows=4096)
    try:
        slot = PolicySlot()
        slot.offer(PolicyHandle(agent_for(ur5, 2), 0, 0))
        rollouts = RingRollouts(block.ring, seq_base=0)
        loop = ActorLoop(ur5, FastClock(), slot, rollouts, config=LoopConfig(chunk_max=32))
        out = ListOutbox(capacity=2)
        assembler = ChunkAssembler(block.ring, "a", out)
        loop.run(300)
        for _ in range(3):
            assembler.pump()
        assert len(out.chunks) == 2 and assembler.refused >= 1
        assert assembler.waiting == 300 - sum(len(c) for c in out.chunks)
        out.capacity = None
        assembler.pump()
        assert assembler.drained()
        seqs = [c.chunk_seq for c in out.chunks]
        assert seqs == list(range(len(seqs))) and sum(len(c) for c in out.chunks) == 300
    finally:
        block.close()


def test_stats_record_round_trip() -> None:
    values = {"steps": 12, "jitter_p99_ms": 0.25, "not_a_loop_key": 3.0, "robot": "sim"}
    back = decode_stats(encode_stats(values, np.zeros(len(LOOP_STATS))))
    assert back == {"steps": 12, "jitter_p99_ms": 0.25}
    assert isinstance(back["steps"], int)


# ---------------------------------------------------------------------------- the weights
def _manifest(hidden: tuple[int, ...] = (64, 64)) -> list[tuple[str, tuple[int, ...]]]:
    return [(k, tuple(p.shape)) for k, p in Agent(8, 2, hidden).named_parameters()]


def _params(manifest: list[tuple[str, tuple[int, ...]]], value: float) -> dict[str, np.ndarray]:
    return {k: np.full(s, value, np.float32) for k, s in manifest}


def _value(version: int) -> float:
    """Every number of a test version: exact in float32, and small enough that the policy
    still acts finitely (all weights at 875 do not, and take() refuses such a version, so a
    writer that ran past about version 5,700 never had its last one taken). Versions 4,096
    apart share a value; a torn copy would mix two neighbours, never those."""
    return (version % 4096) / 8.0


def _write_versions(name: str, manifest: list, n_max: int, enough: Any, last: Any) -> None:
    """Writer process: versions 1, 2, ... as fast as it can, every number in one equal to it,
    until the reader says it has read enough (or ``n_max``); ``last`` is the final version."""
    block = ActorBlock.attach(name)
    out = WeightsOut(block)
    meta = {"hidden": "64,64", "state_std": False}
    d = block.obs_dim
    v = 0
    while v < n_max and not (v > 0 and enough.is_set()):
        v += 1
        x = _value(v)
        out.write(v, v, v, v, meta, _params(manifest, x), np.full(d, x), np.full(d, x), x)
        if v % 4 == 0:
            time.sleep(0.0005)  # some versions land mid-copy, some between takes
    last.value = v
    del out
    block.close()


def test_the_weights_double_buffer_never_yields_a_torn_parameter_set() -> None:
    # The writer runs until the reader has taken 50 versions and copied 100 raw records while
    # it wrote, so a slow spawn or a slow first take on a loaded machine cannot end the race
    # before it has been run; then the reader must still get the writer's very last version.
    n_max = 1_000_000
    block = ActorBlock.create(8, 2, ring_rows=16)
    slot = SharedPolicySlot(block)
    enough, last = SPAWN.Event(), SPAWN.Value("q", 0)
    args = (block.name, _manifest(), n_max, enough, last)
    proc = SPAWN.Process(target=_write_versions, args=args, daemon=True)
    proc.start()
    seen: list[int] = []
    raw = 0
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if not enough.is_set() and len(seen) >= 50 and raw >= 100:
                enough.set()
            if enough.is_set() and not proc.is_alive() and seen and seen[-1] == last.value:
                break
            seg = slot._seg
            got = seg.record.read() if seg is not None else None
            if got is not None:  # the record itself, copied while the writer writes
                f = seg.unpack(got[1])
                x = _value(int(f["version"]))
                assert bool((f["params"] == x).all() and (f["norm_mean"] == x).all()), x
                raw += 1
            h = slot.take()
            if h is None:
                continue
            v = _value(h.version)
            flat = torch.cat([p.detach().reshape(-1) for p in h.agent.parameters()])
            assert bool((flat == v).all()), f"torn: v{h.version} holds {flat.unique()[:5]}"
            norm = h.agent.normalizer
            assert bool((norm.mean == v).all() and (norm.var == v).all()), h.version
            assert float(norm.count) == v and h.iteration == h.version == h.t_ns
            seen.append(h.version)
        proc.join(30)
    finally:
        if proc.is_alive():
            proc.kill()
        slot.close()
        block.close()
    assert enough.is_set(), f"only {len(seen)} versions taken, {raw} records copied in 120 s"
    assert 0 < last.value < n_max, "the writer never saw the reader's signal"
    assert seen and seen[-1] == last.value and seen == sorted(set(seen))
    assert seen[-1] - seen[0] + 1 > len(seen), "the writer never outran the reader"
    s = slot.stats()
    assert s["weights_copies"] == len(seen) and s["weights_copy_max_ms"] > 0
    assert set(s) <= {k for k, _ in LOOP_STATS}


def test_another_architecture_is_a_new_generation_and_unfit_ones_are_refused() -> None:
    block = ActorBlock.create(8, 2, ring_rows=16)
    out = WeightsOut(block)
    slot = SharedPolicySlot(block)
    d = 8
    try:
        m64, m32 = _manifest((64, 64)), _manifest((32, 32))
        out.write(
            1, 1, None, 0, {"hidden": "64,64"}, _params(m64, 1.0), np.zeros(d), np.ones(d), 1.0
        )
        h = slot.take()
        assert h is not None and h.agent.hidden == (64, 64) and h.t_ns is None
        first_segment = block.segment_name(1)
        out.write(2, 2, 5, 0, {"hidden": "32,32"}, _params(m32, 2.0), np.zeros(d), np.ones(d), 1.0)
        h = slot.take()
        assert h is not None and h.version == 2 and h.agent.hidden == (32, 32)
        assert int(block.loop[LOOP_GEN]) == 2 and out.generation == 2
        out.collect()  # the loop moved past generation 1: its segment is removed
        with pytest.raises(FileNotFoundError):
            shared_memory.SharedMemory(name=first_segment)
        # parameters that do not fit the architecture they name: refused, counted, and
        # the loop keeps the policy it has
        out.write(3, 3, 5, 0, {"hidden": "16,16"}, _params(m32, 3.0), np.zeros(d), np.ones(d), 1.0)
        assert slot.take() is None and slot.stats()["weights_refused_arch"] == 1
        out.write(4, 4, 5, 0, {"hidden": "64,64"}, _params(m64, 4.0), np.zeros(d), np.ones(d), 1.0)
        h = slot.take()
        assert h is not None and h.version == 4
    finally:
        slot.close()
        out.close()
        block.close()


def test_weights_whose_policy_overflows_are_refused_and_the_loop_keeps_its_policy() -> None:
    block = ActorBlock.create(8, 2, ring_rows=16)
    out = WeightsOut(block)
    slot = SharedPolicySlot(block)
    d, meta = 8, {"hidden": "64,64"}
    try:
        torch.manual_seed(0)
        good = {k: p.detach().numpy().copy() for k, p in Agent(8, 2).named_parameters()}
        out.write(1, 1, None, 0, meta, good, np.zeros(d), np.ones(d), 1.0)
        first = slot.take()
        assert first is not None and first.version == 1
        # finite parameters whose policy is not: a log-std of 800 (exp overflows), and a
        # mean layer of 3e38 (its sum overflows float32)
        for v, name, value in ((2, "pi.log_std", 800.0), (3, "pi.mean_net.4.weight", 3e38)):
            bad = {**good, name: np.full_like(good[name], value)}
            out.write(v, v, None, 0, meta, bad, np.zeros(d), np.ones(d), 1.0)
            assert slot.take() is None
        assert slot.stats()["weights_refused_non_finite"] == 2
        a, logp = first.agent.act(np.zeros(8, np.float32), np.random.default_rng(0))
        assert np.isfinite(a).all() and np.isfinite(logp)  # the policy it had is untouched
        out.write(4, 4, None, 0, meta, good, np.zeros(d), np.ones(d), 1.0)
        h = slot.take()
        assert h is not None and h.version == 4 and h.agent is not first.agent
    finally:
        slot.close()
        out.close()
        block.close()
