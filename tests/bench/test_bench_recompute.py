"""``ppor bench recompute`` reports its floor (the two bare MLPs) and the ratio to it; a slow
guard fails when the ratio is worse than half its goal allows (goal ≤ 1.3, so above 2.6)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

CMD = [sys.executable, "-m", "ppor.cli", "bench", "recompute", "--json"]
GOAL = 1.3  # the recompute within 1.3x of its floor (issue 20)


def run_bench(*args: str) -> dict:
    r = subprocess.run([*CMD, *args], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_bench_recompute_reports_its_floor_and_ratio() -> None:
    doc = run_bench("--size", "2000", "--repeats", "3")
    for key in ("floor_ms", "floor_ratio", "median_ms"):
        assert math.isfinite(doc[key]) and doc[key] > 0, (key, doc)


@pytest.mark.slow  # about 10 s: 30 recomputes of 8000 rows and their floors
def test_bench_recompute_stays_within_twice_its_goal_of_the_floor() -> None:
    doc = run_bench("--size", "8000")
    assert doc["floor_ratio"] <= 2 * GOAL, doc
