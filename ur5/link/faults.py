"""The communicator's vocabulary: its configuration, counters, and the typed faults it reports.

Kept apart from the thread so that the actor, the status console and the tests can read
faults without importing sockets and threads.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from ppor.errors import PporError
from ppor.ur5.link.packets import layout_for_version
from ppor.ur5.link.versions import CB3_PERIOD, Version, format_version, parse_version

__all__ = [
    "SAFETY_NAMES",
    "FaultEvent",
    "FaultKind",
    "LinkConfig",
    "LinkError",
    "LinkStats",
    "STATE_SOURCES",
]

STATE_SOURCES = ("realtime", "rtde", "auto")

SAFETY_NAMES = {
    0: "none",
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system e-stop",
    7: "robot e-stop",
    8: "violation",
    9: "fault",
}


class LinkError(PporError):
    """The controller could not be reached, or the link is permanently unusable."""


class FaultKind(str, enum.Enum):
    """What went wrong; ``fatal`` kinds need a person before the arm may move again."""

    DISCONNECTED = "disconnected"
    CONNECT_FAILED = "connect_failed"
    STALE_STREAM = "stale_stream"
    MALFORMED_PACKET = "malformed_packet"
    PROTECTIVE_STOP = "protective_stop"
    PROTECTIVE_STOP_LIMIT = "protective_stop_limit"
    UNLOCK_FAILED = "unlock_failed"
    FATAL_SAFETY = "fatal_safety"

    @property
    def fatal(self) -> bool:
        return self in (FaultKind.PROTECTIVE_STOP_LIMIT, FaultKind.FATAL_SAFETY)


@dataclass(frozen=True)
class FaultEvent:
    """One detected fault. Times are ``time.monotonic()``; ``stopj_sent_at`` is None when the
    link was down and no stop could be sent."""

    kind: FaultKind
    message: str
    detected_at: float
    stopj_sent_at: float | None
    safety_mode: int | None = None

    @property
    def fatal(self) -> bool:
        return self.kind.fatal

    @property
    def stop_latency(self) -> float | None:
        """Seconds from detection to the stopj leaving the socket."""
        return None if self.stopj_sent_at is None else self.stopj_sent_at - self.detected_at


@dataclass
class LinkConfig:
    """Where the controller is and how strict the link is (seconds, rad/s^2).

    ``stale_limit`` is stated for a 125 Hz stream and scales with the stream's period (12.5
    packets either way): a 500 Hz stream is stale after 25 ms. ``command_period`` is the
    control tick: one command per period, whatever the stream's rate (SenseAct's 125 Hz).
    """

    host: str = "127.0.0.1"
    port: int = 30003
    dashboard_port: int = 29999
    # None: detect the layout from the first packet; else a version string or tuple
    firmware: str | Version | None = None
    speedj_timeout: float = 0.5  # an action older than this is answered with stopj
    stale_limit: float = 0.1  # no packet for this long (at 125 Hz) is a stale-stream fault
    reconnect_after: float = 1.0  # a stream silent this long is dropped and reconnected
    connect_timeout: float = 1.0
    reconnect_delay: float = 0.1
    reconnect: bool = True
    timeout_stop_a: float = 3.0  # SenseAct's stopj on a stale action
    fault_stop_a: float = 3.0
    auto_unlock: bool = True
    unlock_delay: float = 2.0
    max_stops: int = 10
    stop_window: float = 600.0
    command_period: float = CB3_PERIOD  # one command per control tick (125 Hz)
    state: str = "realtime"  # where states come from: realtime (30003), rtde (30004), auto
    rtde_port: int = 30004

    def __post_init__(self) -> None:
        if self.firmware is not None:
            self.firmware = parse_version(self.firmware)
        if self.state not in STATE_SOURCES:
            raise LinkError(f"unknown state source {self.state!r} ({', '.join(STATE_SOURCES)})")
        if not 0.001 <= self.command_period <= 0.1:
            raise LinkError(f"command period {self.command_period} s is outside 1-100 ms")

    @property
    def version(self) -> Version | None:
        return None if self.firmware is None else parse_version(self.firmware)

    def expected_size(self) -> int | None:
        version = self.version
        if version is None:
            return None
        layout = layout_for_version(version)
        return None if layout is None else layout.size

    def firmware_label(self) -> str | None:
        version = self.version
        return None if version is None else format_version(version)


@dataclass
class LinkStats:
    """Counters the status console and the benchmark read."""

    connects: int = 0
    packets: int = 0
    speedj_sent: int = 0
    stopj_sent: int = 0
    movej_sent: int = 0
    refused: int = 0
    unlocks: int = 0
    packet_size: int | None = None
    stream_period: float | None = None  # s between state packets, from controller time
