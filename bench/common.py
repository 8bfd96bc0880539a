"""Shared pieces of the benchmarks: synthetic buffers, medians, and the table/JSON output."""

from __future__ import annotations

import contextlib
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator

import numpy as np

from ppor.cores import usable_cores
from ppor.finite_json import json_line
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


@contextlib.contextmanager
def training_load(cpu: int | None = None) -> Iterator[subprocess.Popen]:
    """A real ``ppor train`` run (UR5-sim, replay) beside a benchmark, pinned to ``cpu``:
    the load of a robot host that also learns. Stopped when the block ends."""
    folder = tempfile.mkdtemp(prefix="ppor-bench-load-")
    cmd = [
        sys.executable, "-m", "ppor.cli", "train", "--env", "ur5-sim", "--variant", "replay",
        "--steps", "100000000", "--out", folder, "--quiet",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        if cpu is not None and hasattr(os, "sched_setaffinity"):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(proc.pid, {cpu})
        yield proc
    finally:
        proc.kill()
        proc.wait()
        shutil.rmtree(folder, ignore_errors=True)


def other_cpu() -> tuple[int | None, int | None]:
    """(this process's core, another core) of the ones it may use (`usable_cores`: an outer
    ``taskset`` holds) when there are two, else (None, None)."""
    if not hasattr(os, "sched_setaffinity"):
        return None, None
    cpus = sorted(usable_cores())
    return (cpus[0], cpus[1]) if len(cpus) >= 2 else (None, None)


def report(title: str, rows: list[tuple[str, str]], payload: dict, as_json: bool) -> None:
    """A rich table for people, or exactly one JSON line for scripts."""
    if as_json:
        print(json_line(payload))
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
