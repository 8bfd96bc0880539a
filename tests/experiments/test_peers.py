"""The SB3 peers as experiment variants: a tiny run end to end, and a clean refusal."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from ppor.experiments.peers import run_peer
from ppor.experiments.runner import read_progress

pytest.importorskip("stable_baselines3")


def _experiment(tmp_path, variants: str, steps: int, env: dict | None = None):
    cmd = [
        sys.executable, "-m", "ppor.cli", "experiment", "--env", "ur5-sim", "--variants",
        variants, "--seeds", "0", "--steps", str(steps), "--out", str(tmp_path / "exp"),
        "--at", str(steps),
    ]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


def test_sb3_variants_run_a_tiny_experiment_end_to_end(tmp_path) -> None:
    done = _experiment(tmp_path, "sb3-ppo,sb3-sac", 400)
    assert done.returncode == 0, done.stderr
    for label in ("sb3-ppo", "sb3-sac"):
        rows = read_progress(tmp_path / "exp" / f"{label}-s0")
        assert rows and rows[0]["steps"] == 400 and rows[-1]["episodes"] >= 4
        assert all(r["mean_return_100"] == r["mean_return_100"] for r in rows)  # not NaN
    table = json.loads((tmp_path / "exp" / "results.json").read_text())
    assert set(table["variants"]) == {"sb3-ppo", "sb3-sac"}
    assert (tmp_path / "exp" / "curves.png").stat().st_size > 0


def test_a_peer_logs_its_last_transition_too(tmp_path) -> None:
    """500 steps logged every 400: rows at 400 and 500, so a report at --steps has a value."""
    run_peer("sac", "ur5-sim", 500, 0, tmp_path / "sac", 400)
    assert [r["steps"] for r in read_progress(tmp_path / "sac")] == [400, 500]


def test_a_peer_counts_its_gradient_steps_and_learner_seconds(tmp_path) -> None:
    """SAC's defaults (100 random steps first, then one update of the actor and of the
    critics per transition) show in the counted columns, and the report turns them into
    the compute table's figures."""
    from ppor.experiments.report import compute_cost

    run_peer("sac", "ur5-sim", 500, 0, tmp_path / "sac", 250)
    rows = read_progress(tmp_path / "sac")
    first, last = rows[0], rows[-1]
    assert last["policy_steps"] == last["value_steps"]
    assert abs(last["policy_steps"] - (500 - 100)) <= 1, last["policy_steps"]
    assert first["policy_steps"] < last["policy_steps"]
    assert 0.0 < first["learn_s"] < last["learn_s"] < last["wall_s"]
    cost = compute_cost(rows)
    assert abs(cost["policy_steps_per_transition"] - 0.8) < 0.01
    assert cost["learn_s_per_1000"] == 1000.0 * last["learn_s"] / 500


def test_sb3_variants_are_refused_in_one_line_without_the_extra(tmp_path) -> None:
    # A stand-in package that fails to import, as SB3 does when it is not installed.
    fake = tmp_path / "site" / "stable_baselines3"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named stable_baselines3')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), *sys.path])}
    done = _experiment(tmp_path, "ppo10,sb3-sac", 400, env)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert lines == [lines[-1]] and "sb3-sac needs Stable-Baselines3" in lines[-1]
    assert "pip install 'ppor[peers]'" in lines[-1] and "Traceback" not in done.stderr
    assert not (tmp_path / "exp" / "ppo10-s0").exists()  # refused before anything ran
