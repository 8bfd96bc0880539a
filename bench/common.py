"""Shared pieces of the benchmarks: synthetic buffers, medians, and the table/JSON output."""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable

import numpy as np

from ppor.replaymath.buffer import Batch


def synthetic_batch(
    n: int, obs_dim: int, act_dim: int, episode_len: int, rng: np.random.Generator, version: int
) -> Batch:
    """n transitions of random data with FetchReach's shape: truncated episodes, one stream."""
    obs = rng.standard_normal((n + 1, obs_dim)).astype(np.float32)
    nxt = obs[1:].copy()
    trunc = (np.arange(n) % episode_len) == episode_len - 1
    seg_end = trunc.copy()
    seg_end[-1] = True
    return Batch(
        obs=obs[:-1],
        next_obs=nxt,
        actions=rng.standard_normal((n, act_dim)).astype(np.float32),
        rewards=rng.standard_normal(n).astype(np.float32),
        terminated=np.zeros(n, bool),
        truncated=trunc,
        seg_end=seg_end,
        logp_mu=(rng.standard_normal(n) - 4.0).astype(np.float32),
        policy_version=np.full(n, version, np.int64),
    )


def time_median(fn: Callable[[], object], repeats: int, warmup: int = 1) -> tuple[float, list]:
    """Median wall seconds of ``fn`` over ``repeats`` calls, after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples), samples


def report(title: str, rows: list[tuple[str, str]], payload: dict, as_json: bool) -> None:
    """A rich table for people, or exactly one JSON line for scripts."""
    if as_json:
        print(json.dumps(payload, sort_keys=True))
        return
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=title)
    table.add_column("measure")
    table.add_column("value", justify="right")
    for k, v in rows:
        table.add_row(escape(k), escape(v))  # "[peers]" is text, not rich markup
    Console().print(table)
