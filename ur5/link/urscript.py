"""The three URScript lines this project sends to port 30003, formatted and parsed.

The communicator formats them; the emulator parses them. Formatting refuses non-finite
numbers, so a NaN from a policy can never reach a controller as ``speedj([nan, ...])``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

from ppor.errors import PporError

__all__ = [
    "MoveJ",
    "SpeedJ",
    "StopJ",
    "URScriptError",
    "check_speedj",
    "format_movej",
    "format_speedj",
    "format_stopj",
    "parse_command",
]


class URScriptError(PporError):
    """A URScript line that is not one of speedj/stopj/movej or has malformed arguments."""


@dataclass(frozen=True)
class SpeedJ:
    """``speedj(qd, a, t_min)``: accelerate to joint speeds ``qd`` (rad/s)."""

    qd: tuple[float, ...]
    a: float = 1.4
    t_min: float = 0.008


@dataclass(frozen=True)
class StopJ:
    """``stopj(a)``: decelerate every joint to rest at ``a`` rad/s^2."""

    a: float


@dataclass(frozen=True)
class MoveJ:
    """``movej(q, a, v, t, r)``: joint-space move; ``t`` > 0 fixes its duration."""

    q: tuple[float, ...]
    a: float = 1.4
    v: float = 1.05
    t: float = 0.0
    r: float = 0.0


Command = SpeedJ | StopJ | MoveJ


def _finite(x: float) -> float:
    value = float(x)
    if not math.isfinite(value):
        raise URScriptError(f"refusing to send a non-finite number {value!r} to the controller")
    return value


def _num(x: float) -> str:
    return repr(_finite(x))


def _joints(values: Sequence[float]) -> list[float]:
    items = [float(v) for v in values]
    if len(items) != 6:
        raise URScriptError(f"a joint vector needs 6 entries, got {len(items)}")
    return [_finite(v) for v in items]


def _vec6(values: Sequence[float]) -> str:
    return "[" + ", ".join(repr(v) for v in _joints(values)) + "]"


def check_speedj(qd: Sequence[float], a: float = 1.4, t_min: float = 0.008) -> None:
    """Raise URScriptError where :func:`format_speedj` would, without building the line
    (a process that hands the numbers to another one to send checks them here)."""
    _joints(qd)
    _finite(a)
    _finite(t_min)


def format_speedj(qd: Sequence[float], a: float = 1.4, t_min: float = 0.008) -> str:
    """The speedj line, newline-terminated."""
    return f"speedj({_vec6(qd)}, {_num(a)}, {_num(t_min)})\n"


def format_stopj(a: float) -> str:
    """The stopj line, newline-terminated."""
    return f"stopj({_num(a)})\n"


def format_movej(
    q: Sequence[float], a: float = 1.4, v: float = 1.05, t: float = 0.0, r: float = 0.0
) -> str:
    """The movej line, newline-terminated."""
    return f"movej({_vec6(q)}, a={_num(a)}, v={_num(v)}, t={_num(t)}, r={_num(r)})\n"


_CALL = re.compile(r"^\s*([a-z_]+)\s*\((.*)\)\s*$", re.DOTALL)
_SIGNATURES: dict[str, tuple[str, ...]] = {
    "speedj": ("qd", "a", "t_min"),
    "stopj": ("a",),
    "movej": ("q", "a", "v", "t", "r"),
}
_REQUIRED = {"speedj": 2, "stopj": 1, "movej": 1}


def _split_args(body: str) -> list[str]:
    parts: list[str] = []
    depth = 0
    current: list[str] = []
    for ch in body:
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
            if depth < 0:
                raise URScriptError("unbalanced ']'")
        if ch == "," and depth == 0:
            parts.append("".join(current).strip())
            current = []
        else:
            current.append(ch)
    if depth != 0:
        raise URScriptError("unbalanced '['")
    tail = "".join(current).strip()
    if tail or parts:
        parts.append(tail)
    return parts


def _parse_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise URScriptError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise URScriptError(f"not a finite number: {text!r}")
    return value


def _parse_vec6(text: str) -> tuple[float, ...]:
    text = text.strip()
    if not (text.startswith("[") and text.endswith("]")):
        raise URScriptError(f"expected a joint vector [..], got {text!r}")
    items = [t for t in (s.strip() for s in text[1:-1].split(",")) if t]
    if len(items) != 6:
        raise URScriptError(f"a joint vector needs 6 entries, got {len(items)}")
    return tuple(_parse_float(t) for t in items)


def parse_command(line: str) -> Command:
    """Parse one speedj/stopj/movej line (positional or ``name=value`` arguments)."""
    match = _CALL.match(line)
    if match is None:
        raise URScriptError(f"not a URScript call: {line.strip()!r}")
    name, body = match.group(1), match.group(2)
    signature = _SIGNATURES.get(name)
    if signature is None:
        raise URScriptError(f"unsupported URScript function {name!r}")
    args: dict[str, str] = {}
    positional = True
    for index, part in enumerate(_split_args(body)):
        if not part:
            raise URScriptError(f"empty argument in {line.strip()!r}")
        key, eq, value = part.partition("=")
        if eq and "[" not in key:
            positional = False
            key = key.strip()
            if key not in signature:
                raise URScriptError(f"{name} has no argument {key!r}")
            if key in args:
                raise URScriptError(f"{name}: argument {key!r} given twice")
            args[key] = value.strip()
        else:
            if not positional:
                raise URScriptError(f"{name}: positional argument after a keyword")
            if index >= len(signature):
                raise URScriptError(f"{name} takes at most {len(signature)} arguments")
            args[signature[index]] = part
    missing = [k for k in signature[: _REQUIRED[name]] if k not in args]
    if missing:
        raise URScriptError(f"{name} is missing {', '.join(missing)}")
    if name == "speedj":
        return SpeedJ(
            _parse_vec6(args["qd"]),
            _parse_float(args["a"]),
            _parse_float(args.get("t_min", "0.008")),
        )
    if name == "stopj":
        return StopJ(_parse_float(args["a"]))
    return MoveJ(
        _parse_vec6(args["q"]),
        _parse_float(args.get("a", "1.4")),
        _parse_float(args.get("v", "1.05")),
        _parse_float(args.get("t", "0")),
        _parse_float(args.get("r", "0")),
    )
