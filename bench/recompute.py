"""``ppor bench recompute``: the full recompute of ρ, λ'-returns and V-trace over R.

The paper names this recompute as its main computational cost; it runs once per iteration
over every transition in the buffer. Its floor is the two networks alone: the policy's and
the value's tanh MLPs over the same rows as bare ``nn.Sequential`` calls in raw torch, timed
in the same repetitions, alternately, so that the ratio of the two (the figure to read, goal
≤ 1.3) is measured under the same load.
"""

from __future__ import annotations

import time

import numpy as np
import torch
import typer

from ppor.bench.common import report, synthetic_batch
from ppor.learner.presets import PPOConfig
from ppor.policy.evaluation import evaluate_buffer
from ppor.policy.networks import Agent
from ppor.replaymath.buffer import ReplayBuffer
from ppor.replaymath.recompute import recompute


def command(
    size: int = typer.Option(8000, min=1, help="transitions in the buffer"),
    batch: int = typer.Option(1600, min=1, help="transitions per batch (sets batch ages)"),
    repeats: int = typer.Option(0, min=0, help="timed repeats (0: by size)"),
    threads: int = typer.Option(1, min=1, help="torch threads (the target is one core)"),
    json_out: bool = typer.Option(False, "--json", help="one JSON line"),
) -> None:
    """Time the full recompute over a buffer of ``size`` transitions (13-D obs, 4-D action)."""
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    cfg = PPOConfig(buffer_size=size, batch_size=min(batch, size))
    buf = ReplayBuffer(size)
    left, version = size, 0
    while left > 0:
        n = min(batch, left)
        buf.add(synthetic_batch(n, 13, 4, 50, rng, version))
        left -= n
        version += 1
    agent = Agent(13, 4)
    agent.normalizer.update(buf.flat().obs[:10000])
    repeats = repeats or (30 if size <= 100_000 else 5)
    flat, ages = buf.flat(), buf.ages()

    def one_recompute() -> tuple[float, float]:
        """One full recompute; returns (networks, maths) seconds of this same run."""
        t0 = time.perf_counter()
        lp, v, ev = evaluate_buffer(agent, flat)
        t1 = time.perf_counter()
        r = recompute(flat, ages, lp, v, ev, cfg.recompute)
        r.policy_sampler()
        r.value_sampler()
        return t1 - t0, time.perf_counter() - t1

    x = torch.from_numpy(flat.obs)

    def one_floor() -> float:
        """The two bare MLPs over the buffer's rows (no normaliser, log-prob or copies)."""
        t0 = time.perf_counter()
        with torch.no_grad():
            agent.pi.mean_net(x)
            agent.v.net(x)
        return time.perf_counter() - t0

    one_recompute()  # warm-up
    one_floor()
    # The parts are timed inside the same repetitions as the total, so neither median can
    # exceed the total's (medians of separate runs could); the floor alternates with them.
    parts, floors = [], []
    for i in range(repeats):
        if i % 2:
            floors.append(one_floor())
            parts.append(one_recompute())
        else:
            parts.append(one_recompute())
            floors.append(one_floor())
    parts_a, floors_a = np.array(parts), np.array(floors)
    t_nets, t_maths = (float(np.median(parts_a[:, i])) for i in range(2))
    full = float(np.median(parts_a.sum(axis=1)))
    floor = float(np.median(floors_a))
    floor_ratio = float(np.median(parts_a.sum(axis=1) / floors_a))
    payload = {
        "bench": "recompute",
        "size": size,
        "batches": buf.num_batches,
        "threads": threads,
        "repeats": repeats,
        "median_ms": 1e3 * full,
        "networks_median_ms": 1e3 * t_nets,
        "maths_median_ms": 1e3 * t_maths,
        "floor_ms": 1e3 * floor,
        "floor_ratio": floor_ratio,
    }
    rows = [
        ("transitions", f"{size:,}"),
        ("batches", str(buf.num_batches)),
        ("full recompute, median", f"{1e3 * full:.2f} ms"),
        ("  networks (log π, V)", f"{1e3 * t_nets:.2f} ms"),
        ("  maths (ρ, λ', V-trace, IR)", f"{1e3 * t_maths:.2f} ms"),
        ("floor: two bare MLPs, median", f"{1e3 * floor:.2f} ms"),
        ("ratio recompute / floor (goal ≤ 1.3)", f"{floor_ratio:.2f}"),
        ("repeats / threads", f"{repeats} / {threads}"),
    ]
    report("recompute", rows, payload, json_out)
