"""The communicator's vocabulary: its configuration, counters, and the typed faults it reports.

Kept apart from the thread so that the actor, the status console and the tests can read
faults without importing sockets and threads.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from ppor.errors import PporError
from ppor.ur5.link.packets import layout_for_firmware

__all__ = [
    "SAFETY_NAMES",
    "FaultEvent",
    "FaultKind",
    "LinkConfig",
    "LinkError",
    "LinkStats",
]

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
    """Where the controller is and how strict the link is (seconds, rad/s^2)."""

    host: str = "127.0.0.1"
    port: int = 30003
    dashboard_port: int = 29999
    firmware: float | None = None  # None: detect the layout from the first packet
    speedj_timeout: float = 0.5  # an action older than this is answered with stopj
    stale_limit: float = 0.1  # no packet for this long is a stale-stream fault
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

    def expected_size(self) -> int | None:
        if self.firmware is None:
            return None
        return layout_for_firmware(self.firmware).size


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
