"""UR controller software versions as integer tuples, and what each version streams.

Versions are tuples, never floats: as floats 3.10 == 3.1, and a CB3 on 3.10 streams a
different realtime layout than one on 3.1. A version is written the way PolyScope prints it
("3.15", "5.12.2", "5.12.2.1101534"); only (major, minor) decides a layout or a rate.

CB3 controllers (software 3.x) stream the realtime port and RTDE at 125 Hz; e-series
controllers (PolyScope 5.x) at 500 Hz.
"""

from __future__ import annotations

import re

from ppor.errors import PporError

__all__ = [
    "CB3_PERIOD",
    "ESERIES_PERIOD",
    "Version",
    "VersionError",
    "format_version",
    "is_e_series",
    "parse_polyscope_reply",
    "parse_version",
    "stream_period",
]

Version = tuple[int, ...]
CB3_PERIOD = 0.008  # s between packets: 125 Hz
ESERIES_PERIOD = 0.002  # 500 Hz
_TEXT = re.compile(r"^\s*(\d+)\.(\d+)(?:[.-](\d+))?(?:[.-](\d+))?\s*$")
_POLYSCOPE = re.compile(r"URSoftware\s+(\d+\.\d+(?:[.-]\d+){0,2})\b")


class VersionError(PporError, ValueError):
    """A controller version that cannot be read, or that ppor cannot drive."""


def parse_version(value: str | Version) -> Version:
    """``"3.15"`` -> (3, 15); a tuple passes through checked. A float is refused: 3.10 and
    3.1 are the same float."""
    if isinstance(value, tuple):
        if len(value) < 2 or not all(isinstance(v, int) and v >= 0 for v in value):
            raise VersionError(f"version {value!r} is not a tuple of at least two integers")
        return value
    if not isinstance(value, str):
        raise VersionError(
            f"version {value!r} must be a string such as '3.10' or a tuple such as (3, 10), "
            "not a float (3.10 and 3.1 are the same float)"
        )
    match = _TEXT.match(value)
    if match is None:
        raise VersionError(f"cannot read a UR software version from {value!r} (e.g. '5.12')")
    return tuple(int(part) for part in match.groups() if part is not None)


def parse_polyscope_reply(reply: str) -> Version:
    """The version in the dashboard's answer to ``PolyscopeVersion``, e.g. "URSoftware
    5.12.2.1101534 (Jul 14 2022)" -> (5, 12, 2, 1101534); VersionError for any other line
    (an old controller answers "could not understand: ...")."""
    match = _POLYSCOPE.search(reply)
    if match is None:
        raise VersionError(f"the dashboard's PolyscopeVersion reply {reply!r} names no version")
    return parse_version(match.group(1))


def format_version(version: Version) -> str:
    return ".".join(str(v) for v in version)


def is_e_series(version: Version) -> bool:
    """PolyScope 5.x runs on e-series controllers (CB3s top out at 3.15)."""
    return version[0] >= 5


def stream_period(version: Version | None) -> float:
    """Seconds between state packets for this version (a CB3's 8 ms when unknown)."""
    return ESERIES_PERIOD if version is not None and is_e_series(version) else CB3_PERIOD
