"""The experiment report over hand-written progress logs: steps to a threshold, and a
results.json that strict JSON parsers read (a figure that could not be measured is null)."""

from __future__ import annotations

import csv
import json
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
