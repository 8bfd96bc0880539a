"""``ppor bench env``: the figures and the one JSON line."""

from __future__ import annotations

import json

import pytest
import typer
from typer.testing import CliRunner

from ppor.bench.commands import register
from ppor.bench.env import FLOOR_GOAL, run_env_bench
from ppor.errors import PporError


def test_fast_bench_reports_steps_and_reset_cost() -> None:
    result = run_env_bench("ur5-sim", "fast", 300)
    assert result["cycles"] == 300 and result["steps_per_s"] > 0
    assert result["reset_ticks"] == 437 and result["resets"] >= 3
    assert result["physics_floor_steps_per_s"] > 0 and result["steps_per_s"] > 0
    assert result["floor_ratio"] > 0
    assert result["arm_physics_ticks"] == 0 and result["arm_playback_ticks"] > 300 * 5


@pytest.mark.slow
def test_the_env_keeps_at_least_half_its_floor_goal() -> None:
    """A guard against a change like the servo's feed-forward, which made the env 1.75x
    slower unnoticed: the step rate, as a fraction of bare MuJoCo on the same model measured
    beside it, stays above half the goal (0.35 / 2)."""
    result = run_env_bench("ur5-sim", "fast", 20000)
    assert result["floor_ratio"] >= FLOOR_GOAL / 2, result


def test_bench_rejects_unknown_env_and_mode() -> None:
    with pytest.raises(PporError):
        run_env_bench("fetchreach", "fast", 10)
    with pytest.raises(PporError):
        run_env_bench("ur5-sim", "slow", 10)


def test_cli_prints_exactly_one_json_line() -> None:
    app, bench = typer.Typer(), typer.Typer()
    app.add_typer(bench, name="bench")
    register(bench)
    out = CliRunner().invoke(app, ["bench", "env", "--env", "ur5-sim", "--cycles", "50", "--json"])
    assert out.exit_code == 0, out.output
    lines = out.output.strip().splitlines()
    assert len(lines) == 1
    assert json.loads(lines[0])["mode"] == "fast"
