"""The numbers docs/robot.md gives an engineer before the first run on the arm are the
code's: a documented constant that drifts from the code fails here (issue 23)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from ppor.ur5.link.faults import LinkConfig
from ppor.ur5.sim import reacher
from ppor.ur5.sim.setups import UR5_DEFAULT

ROBOT_MD = Path(__file__).resolve().parents[2] / "docs" / "robot.md"


def _doc() -> str:
    return ROBOT_MD.read_text()


def _row(name: str) -> str:
    """The cell table's value column of the row named ``name``."""
    for line in _doc().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0] == name:
            return cells[1]
    raise AssertionError(f"robot.md has no row {name!r}")


def _numbers(text: str) -> list[float]:
    return [float(x.replace("−", "-")) for x in re.findall(r"[−-]?\d+(?:\.\d+)?", text)]


def test_the_cell_table_is_ur5_default() -> None:
    box = _numbers(_row("safety box of the flange (base frame, m)"))
    lo, hi = UR5_DEFAULT.end_effector_low, UR5_DEFAULT.end_effector_high
    assert box == [lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]]
    assert np.allclose(
        _numbers(_row("joint limits, low (deg)")), np.degrees(UR5_DEFAULT.angles_low)
    )
    assert np.allclose(
        _numbers(_row("joint limits, high (deg)")), np.degrees(UR5_DEFAULT.angles_high)
    )
    assert _numbers(_row("`speed_max`"))[0] == UR5_DEFAULT.speed_max
    assert _numbers(_row("`reset_speed_limit`"))[0] == UR5_DEFAULT.reset_speed_limit
    assert _numbers(_row("`accel_max`"))[0] == UR5_DEFAULT.accel_max
    buffer = _numbers(_row("`box_bound_buffer`, `angle_bound_buffer`"))[0]  # one for both
    assert buffer == UR5_DEFAULT.box_bound_buffer == UR5_DEFAULT.angle_bound_buffer


def test_the_commands_and_the_reset_are_the_reachers() -> None:
    doc = _doc()
    assert f"a = {reacher.SPEEDJ_ACCEL} rad/s²" in doc
    assert f"t_min = {reacher.SPEEDJ_T_MIN} s" in doc
    assert f"`stopj({reacher.RESET_STOP_ACCEL})`, wait {reacher.RESET_STOP_WAIT} s" in doc
    assert f"t={reacher.RESET_MOVE_T}" in doc and f"`t = {reacher.RESET_MOVE_T}` s" in doc
    assert f"{reacher.EPISODE_STEPS} steps = {reacher.EPISODE_STEPS * reacher.DT:g} s" in doc
    assert reacher.reset_move_wait(reacher.RESET_MOVE_T) == 3.0 and "= 3.0 s" in doc
    # "from more than 0.82 rad away" is where a 2 s trapezoid at 1.4 rad/s² peaks above 0.5
    a, t, v = reacher.SPEEDJ_ACCEL, reacher.RESET_MOVE_T, UR5_DEFAULT.reset_speed_limit
    far = v * t - v * v / a  # the distance a 2 s trapezoid covers cruising at v
    assert math.isclose(round(far, 2), 0.82) and "more than 0.82 rad away" in doc
    assert reacher.reset_move_time(UR5_DEFAULT.q_ref, UR5_DEFAULT.q_ref + 0.8, a, v) == t
    assert reacher.reset_move_time(UR5_DEFAULT.q_ref, UR5_DEFAULT.q_ref + 0.9, a, v) > t


def test_the_links_timeouts_are_the_configs() -> None:
    doc, cfg = _doc(), LinkConfig()
    assert f"older than {cfg.speedj_timeout} s (`speedj_timeout`)" in doc
    assert f"`stopj({cfg.timeout_stop_a})`" in doc
