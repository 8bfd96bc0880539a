"""URScript lines: formatting round-trips through the parser; bad lines are refused."""

from __future__ import annotations

import math

import pytest

from ppor.ur5.link.urscript import (
    MoveJ,
    SpeedJ,
    StopJ,
    URScriptError,
    check_speedj,
    format_movej,
    format_speedj,
    format_stopj,
    parse_command,
)


def test_round_trip_exact() -> None:
    qd = (0.1, -0.2, 1 / 3, 0.0, -0.0, 1e-9)
    assert format_speedj(qd).endswith("\n")
    assert parse_command(format_speedj(qd, 1.4, 0.008)) == SpeedJ(qd, 1.4, 0.008)
    assert parse_command(format_stopj(3.0)) == StopJ(3.0)
    q = (1.58724391, -2.4, 1.5, -0.71790582, 1.63685572, 1.00910473)
    assert parse_command(format_movej(q, t=2.0)) == MoveJ(q, 1.4, 1.05, 2.0, 0.0)


def test_senseact_spellings_parse() -> None:
    assert parse_command("stopj(a=2.0)") == StopJ(2.0)
    line = "movej([1, 2, 3, 4, 5, 6], a=1.4, v=1.05, t=2, r=0)"
    assert parse_command(line) == MoveJ((1, 2, 3, 4, 5, 6), 1.4, 1.05, 2.0, 0.0)
    assert parse_command("speedj([0,0,0,0,0,0], 1.4)") == SpeedJ((0.0,) * 6, 1.4, 0.008)


@pytest.mark.parametrize(
    "line",
    [
        "servoj([0,0,0,0,0,0], t=0.008)",
        "speedj([0,0,0,0,0], 1.4, 0.008)",
        "speedj([0,0,0,0,0,nan], 1.4, 0.008)",
        "stopj()",
        "stopj(a=1, a=2)",
        "movej([0,0,0,0,0,0], a=1, 2)",
        "popup('hi')",
        "speedj([0,0,0,0,0,0]",
        "def prog(): end",
    ],
)
def test_bad_lines_are_refused(line: str) -> None:
    with pytest.raises(URScriptError):
        parse_command(line)


def test_formatting_refuses_non_finite() -> None:
    with pytest.raises(URScriptError, match="non-finite"):
        format_speedj([0, 0, math.nan, 0, 0, 0])
    with pytest.raises(URScriptError, match="6 entries"):
        format_movej([0, 0, 0])


@pytest.mark.parametrize(
    "args",
    [([0, 0, math.nan, 0, 0, 0], 1.4, 0.008), ([0.1] * 5, 1.4, 0.008),
     ([0.1] * 6, math.inf, 0.008), ([0.1] * 6, 1.4, math.nan)],
)  # fmt: skip
def test_check_speedj_refuses_what_formatting_refuses(args: tuple) -> None:
    with pytest.raises(URScriptError):
        format_speedj(*args)
    with pytest.raises(URScriptError):
        check_speedj(*args)
    check_speedj([0.1] * 6, 1.4, 0.008)  # a good one passes
