"""``ppor bench fleet``: real services of one and two actors, every acknowledged row stored
once, and one clear line for a bad ``--actors``."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

CMD = [sys.executable, "-m", "ppor.cli", "bench", "fleet"]


@pytest.mark.slow  # about 30 s: two services start and stop
def test_bench_fleet_of_one_and_two_actors_loses_and_duplicates_no_row() -> None:
    r = subprocess.run(
        [*CMD, "--actors", "1,2", "--steps", "400", "--batch-size", "200", "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1
    doc = json.loads(lines[0])
    assert doc["bench"] == "fleet" and [run["actors"] for run in doc["runs"]] == [1, 2]
    for run in doc["runs"]:
        assert not run["timed_out"] and set(run["exit_codes"].values()) == {0}
        assert run["learner_transitions"] == 400 and run["learner_iterations"] == 2
        assert run["rows_lost"] == 0 and run["rows_duplicated"] == 0
        assert run["rows_unacked_at_exit"] == 0
        assert run["rows_acted"] == run["rows_acked"] == run["rows_stored"] > 0
        assert len(run["by_actor"]) == run["actors"]
        for a in run["by_actor"].values():  # every actor of the fleet produced stored rows
            assert a["stored_rows"] == a["acked_rows"] == a["steps"] > 0
        assert run["collection_steps_per_s"] > 0 and run["learner_transitions_per_s"] > 0
        assert run["weights_lag_max"] >= run["weights_lag_median"] >= 0


def test_bench_fleet_refuses_a_bad_actors_list_in_one_line() -> None:
    for bad in ("0,2", "1,x", ","):
        r = subprocess.run([*CMD, "--actors", bad], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.strip().count("\n") == 0 and "--actors" in r.stderr
    r = subprocess.run([*CMD, "--batch-size", "10"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "minibatch must be in [1, batch]" in r.stderr
