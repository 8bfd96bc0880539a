"""The experiment report over hand-written progress logs: steps to a threshold, and a
results.json that strict JSON parsers read (a figure that could not be measured is null)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from ppor.experiments.report import write_report


def _progress(folder: Path, returns: list[float]) -> None:
    folder.mkdir(parents=True)
    with open(folder / "progress.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, ["iteration", "steps", "mean_return_100", "success_rate_100"])
        w.writeheader()
        for i, r in enumerate(returns, 1):
            w.writerow({"iteration": i, "steps": 1000 * i, "mean_return_100": r,
                        "success_rate_100": ""})  # fmt: skip


def test_a_variant_that_never_reaches_the_threshold_reads_null_not_nan(tmp_path: Path) -> None:
    _progress(tmp_path / "ppo10-s0", [0.0, 50.0, 100.0, 200.0])
    _progress(tmp_path / "slow-s0", [0.0, 10.0, 20.0, 30.0])
    table, md = write_report(
        tmp_path, ["ppo10", "slow"], [0], 4000, at=[2000, 4000], threshold=None
    )
    assert table["threshold"] == 200.0
    assert table["variants"]["ppo10"]["at"]["4000"]["return_mean"] == 200.0
    assert table["variants"]["ppo10"]["curve_steps_to_threshold"] <= 4000

    def refuse(token: str) -> None:
        raise AssertionError(f"{token} in results.json")

    doc = json.loads((tmp_path / "results.json").read_text(), parse_constant=refuse)
    slow = doc["variants"]["slow"]
    assert slow["at"]["4000"]["return_mean"] == 30.0
    assert slow["curve_steps_to_threshold"] is None  # never reached: null, not NaN
    assert slow["speedup"] is None
    assert slow["at"]["4000"]["success_mean"] is None  # no success column logged
    assert "slow" in md


def _costly(folder: Path, returns: list[float], per_step: float, learn_per_1000: float) -> None:
    folder.mkdir(parents=True)
    fields = [
        "iteration",
        "steps",
        "mean_return_100",
        "success_rate_100",
        "policy_steps",
        "value_steps",
        "learn_s",
    ]
    with open(folder / "progress.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fields)
        w.writeheader()
        for i, r in enumerate(returns, 1):
            n = 1000 * i
            w.writerow({"iteration": i, "steps": n, "mean_return_100": r,
                        "policy_steps": per_step * n, "value_steps": 3 * per_step * n,
                        "learn_s": learn_per_1000 * n / 1000})  # fmt: skip


def test_levels_and_compute_per_transition_are_reported(tmp_path: Path) -> None:
    _costly(tmp_path / "cheap-s0", [0.0, 100.0, 200.0, 260.0], 0.5, 2.0)
    _costly(tmp_path / "cheap-s1", [0.0, 150.0, 250.0, 310.0], 0.5, 4.0)
    _costly(tmp_path / "busy-s0", [0.0, 260.0, 310.0, 320.0], 2.0, 10.0)
    _progress(tmp_path / "busy-s1", [0.0, 240.0, 300.0, 330.0])  # logs no compute columns
    table, md = write_report(
        tmp_path, ["cheap", "busy"], [0, 1], 4000, at=[4000], threshold=300.0,
        levels=[250.0, 300.0],
    )  # fmt: skip
    cheap, busy = table["variants"]["cheap"], table["variants"]["busy"]
    assert cheap["levels"]["250"]["per_seed"][0] == 4000.0  # seed 0 at 4k, seed 1 at 3k
    assert cheap["levels"]["250"]["reached"] == 2 and cheap["levels"]["300"]["reached"] == 1
    assert busy["levels"]["300"]["curve"] < 4000 and math.isnan(cheap["levels"]["300"]["curve"])
    assert cheap["compute"]["policy_steps_per_transition"] == 0.5
    assert cheap["compute"]["value_steps_per_transition"] == 1.5
    assert cheap["compute"]["learn_s_per_1000"] == 3.0  # the mean of 2 and 4
    assert busy["compute"]["learn_s_per_1000"] == 10.0  # the seed without the columns is left out
    assert "| cheap | 0.50 | 1.50 | 3.00 |" in md and "to 250" in md
