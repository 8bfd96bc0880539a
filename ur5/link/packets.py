"""UR realtime-interface (port 30003) state packets: layouts, parser, builder and stream framer.

The controller streams one packet per period (8 ms on a CB3, 2 ms on an e-series). Every
packet starts with a big-endian int32 ``message_size``; every other field is a big-endian
float64 (or an array of them). The size tells the layout apart:

=========================  =====  ============================================
software                   bytes  added at the end
=========================  =====  ============================================
3.0-3.1                    1044
3.2-3.4                    1060   digital_outputs, program_state
3.5-3.9                    1108   elbow_position (3), elbow_velocity (3)
3.10-3.15, 5.4-5.9         1116   safety_status
5.10 and later             1196   payload_mass, payload_cog (3), payload_inertia (6)
=========================  =====  ============================================

The 1196-byte size is the sum of the fields UR's "RealTime 5.10" page lists; no controller
was measured here. A packet longer than 1116 bytes of a size not in the table comes from a
newer software version: its first 1116 bytes (the prefix every newer layout shares) are
parsed and the size is logged once. 5.0-5.3 are absent: no source settles their size.

TCP is a byte stream, so the framer cuts packets by ``message_size``: a short read waits for
more bytes (it never pads), coalesced packets are split, and an unknown size is an error,
because a misframed stream cannot be trusted to steer an arm.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ppor.errors import PporError
from ppor.ur5.link.versions import Version, format_version, parse_version

__all__ = [
    "LAYOUTS",
    "FIELDS_1044",
    "FIELDS_1060",
    "FIELDS_1108",
    "FIELDS_1116",
    "FIELDS_1196",
    "MAX_PACKET",
    "FieldSpec",
    "Layout",
    "PacketError",
    "PacketFramer",
    "RealtimeState",
    "build_packet",
    "layout_for_firmware",
    "layout_for_size",
    "layout_for_version",
    "parse_packet",
    "state_to_bytes",
]

log = logging.getLogger(__name__)


class PacketError(PporError):
    """A realtime packet that cannot be trusted: unknown size, truncated, or nonsense values."""


@dataclass(frozen=True)
class FieldSpec:
    """One float64 field (``count`` > 1 for an array) at a byte offset in a packet."""

    name: str
    offset: int
    count: int = 1

    @property
    def end(self) -> int:
        return self.offset + 8 * self.count


# Offsets from UR's realtime client-interface description (CB3, software 3.x); the
# `reserved_*` fields exist on the wire but carry nothing we use.
FIELDS_1044: tuple[FieldSpec, ...] = (
    FieldSpec("time", 4),
    FieldSpec("q_target", 12, 6),
    FieldSpec("qd_target", 60, 6),
    FieldSpec("qdd_target", 108, 6),
    FieldSpec("i_target", 156, 6),
    FieldSpec("m_target", 204, 6),
    FieldSpec("q_actual", 252, 6),
    FieldSpec("qd_actual", 300, 6),
    FieldSpec("i_actual", 348, 6),
    FieldSpec("i_control", 396, 6),
    FieldSpec("tool_vector_actual", 444, 6),
    FieldSpec("tcp_speed_actual", 492, 6),
    FieldSpec("tcp_force", 540, 6),
    FieldSpec("tool_vector_target", 588, 6),
    FieldSpec("tcp_speed_target", 636, 6),
    FieldSpec("digital_input_bits", 684),
    FieldSpec("motor_temperatures", 692, 6),
    FieldSpec("controller_timer", 740),
    FieldSpec("test_value", 748),
    FieldSpec("robot_mode", 756),
    FieldSpec("joint_modes", 764, 6),
    FieldSpec("safety_mode", 812),
    FieldSpec("reserved_0", 820, 6),
    FieldSpec("tool_accelerometer_values", 868, 3),
    FieldSpec("reserved_1", 892, 6),
    FieldSpec("speed_scaling", 940),
    FieldSpec("linear_momentum_norm", 948),
    FieldSpec("reserved_2", 956),
    FieldSpec("reserved_3", 964),
    FieldSpec("v_main", 972),
    FieldSpec("v_robot", 980),
    FieldSpec("i_robot", 988),
    FieldSpec("v_actual", 996, 6),
)
FIELDS_1060: tuple[FieldSpec, ...] = FIELDS_1044 + (
    FieldSpec("digital_outputs", 1044),
    FieldSpec("program_state", 1052),
)
FIELDS_1108: tuple[FieldSpec, ...] = FIELDS_1060 + (
    FieldSpec("elbow_position", 1060, 3),
    FieldSpec("elbow_velocity", 1084, 3),
)
# ur_modern_driver PR #334 ("update for SW 3.10 and 5.4"); UR's RealTime 5.9 page.
FIELDS_1116: tuple[FieldSpec, ...] = FIELDS_1108 + (FieldSpec("safety_status", 1108),)
# UR's RealTime 5.10 page lists these three after safety_status, with no gap.
FIELDS_1196: tuple[FieldSpec, ...] = FIELDS_1116 + (
    FieldSpec("payload_mass", 1116),
    FieldSpec("payload_cog", 1124, 3),
    FieldSpec("payload_inertia", 1148, 6),
)


@dataclass(frozen=True)
class Layout:
    """A software range's packet layout: its total size and its field table."""

    size: int
    firmware: str
    fields: tuple[FieldSpec, ...]

    def __post_init__(self) -> None:
        end = 4
        for spec in self.fields:
            if spec.offset != end:
                raise ValueError(f"layout {self.size}: {spec.name} at {spec.offset}, not {end}")
            end = spec.end
        if end != self.size:
            raise ValueError(f"layout {self.size}: fields end at {end}")


LAYOUTS: dict[int, Layout] = {
    1044: Layout(1044, "3.0-3.1", FIELDS_1044),
    1060: Layout(1060, "3.2-3.4", FIELDS_1060),
    1108: Layout(1108, "3.5-3.9", FIELDS_1108),
    1116: Layout(1116, "3.10-3.15, 5.4-5.9", FIELDS_1116),
    1196: Layout(1196, "5.10+", FIELDS_1196),
}
# The prefix a longer packet of an unknown newer layout is read by: the last size that two
# independent sources agree on.
_PREFIX = LAYOUTS[1116]
MAX_PACKET = 4096  # a message_size above this is garbage, not a newer layout
_HEADER = struct.Struct(">i")
# Packets are read as a single big-endian float64 array after the 4-byte header.
_F8 = np.dtype(">f8")


def layout_for_size(size: int) -> Layout | None:
    """The layout a packet of ``size`` bytes is parsed by: its own, the shared prefix for a
    longer packet of a newer version, or None for a size no controller sends."""
    layout = LAYOUTS.get(size)
    if layout is not None:
        return layout
    if _PREFIX.size < size <= MAX_PACKET and (size - 4) % 8 == 0:
        return _PREFIX
    return None


def layout_for_version(version: str | Version) -> Layout | None:
    """The layout this software version streams; None where no source settles it (5.0-5.3,
    and versions after 5.x), so the first packet's size must tell."""
    major, minor = parse_version(version)[:2]
    if major < 3:
        raise PacketError(
            f"software {format_version((major, minor))} is older than 3.0; "
            "its realtime layout is unsupported"
        )
    if major == 3:
        if minor >= 10:
            return LAYOUTS[1116]
        if minor >= 5:
            return LAYOUTS[1108]
        return LAYOUTS[1060] if minor >= 2 else LAYOUTS[1044]
    if major == 5:
        if minor >= 10:
            return LAYOUTS[1196]
        return LAYOUTS[1116] if minor >= 4 else None
    return None


def layout_for_firmware(firmware: str | Version) -> Layout:
    """Like :func:`layout_for_version`, but a version without a settled layout is an error
    (the emulator must stream something definite)."""
    layout = layout_for_version(firmware)
    if layout is None:
        name = format_version(parse_version(firmware))
        raise PacketError(
            f"no source settles the realtime packet of software {name}"
            " (known: 3.0-3.15, 5.4 and later)"
        )
    return layout


def _ro(values: NDArray[np.float64]) -> NDArray[np.float64]:
    values.setflags(write=False)
    return values


@dataclass(frozen=True)
class RealtimeState:
    """One parsed realtime packet; arrays are read-only float64, fields missing in older
    layouts are None."""

    message_size: int
    time: float
    q_target: NDArray[np.float64]
    qd_target: NDArray[np.float64]
    qdd_target: NDArray[np.float64]
    i_target: NDArray[np.float64]
    m_target: NDArray[np.float64]
    q_actual: NDArray[np.float64]
    qd_actual: NDArray[np.float64]
    i_actual: NDArray[np.float64]
    i_control: NDArray[np.float64]
    tool_vector_actual: NDArray[np.float64]
    tcp_speed_actual: NDArray[np.float64]
    tcp_force: NDArray[np.float64]
    tool_vector_target: NDArray[np.float64]
    tcp_speed_target: NDArray[np.float64]
    digital_input_bits: int
    motor_temperatures: NDArray[np.float64]
    controller_timer: float
    test_value: float
    robot_mode: int
    joint_modes: NDArray[np.float64]
    safety_mode: int
    tool_accelerometer_values: NDArray[np.float64]
    speed_scaling: float
    linear_momentum_norm: float
    v_main: float
    v_robot: float
    i_robot: float
    v_actual: NDArray[np.float64]
    digital_outputs: int | None = None
    program_state: float | None = None
    elbow_position: NDArray[np.float64] | None = None
    elbow_velocity: NDArray[np.float64] | None = None
    safety_status: int | None = None
    payload_mass: float | None = None
    payload_cog: NDArray[np.float64] | None = None
    payload_inertia: NDArray[np.float64] | None = None


_STATE_FIELDS = {f.name for f in fields(RealtimeState)}
_INT_FIELDS = {
    "digital_input_bits",
    "robot_mode",
    "safety_mode",
    "digital_outputs",
    "safety_status",
}
# Values that must be finite for the packet to steer anything. Together with the integer
# and range checks below they catch a misframed packet, whose fields are shifted bytes.
_FINITE_FIELDS = ("time", "q_actual", "qd_actual", "q_target", "qd_target", "tool_vector_actual")


def _as_int(name: str, value: float) -> int:
    if not math.isfinite(value) or value != round(value):
        raise PacketError(f"field {name} = {value!r} is not an integer: the stream is misframed")
    return int(value)


def parse_packet(data: bytes | bytearray | memoryview) -> RealtimeState:
    """Parse one whole packet; raise PacketError on any size mismatch or nonsense value.

    A longer packet of a newer software version is parsed by its known prefix."""
    if len(data) < 4:
        raise PacketError(f"packet of {len(data)} bytes has no message_size header")
    (size,) = _HEADER.unpack_from(data, 0)
    layout = layout_for_size(size)
    if layout is None:
        raise PacketError(f"unknown realtime packet size {size} (known: {sorted(LAYOUTS)})")
    if len(data) != size:
        raise PacketError(f"packet says message_size {size} but holds {len(data)} bytes")
    flat = np.frombuffer(data, dtype=_F8, count=(layout.size - 4) // 8, offset=4)
    flat = flat.astype(np.float64)
    values: dict[str, object] = {"message_size": size}
    for spec in layout.fields:
        if spec.name not in _STATE_FIELDS:
            continue
        start = (spec.offset - 4) // 8
        if spec.count == 1:
            scalar = float(flat[start])
            values[spec.name] = _as_int(spec.name, scalar) if spec.name in _INT_FIELDS else scalar
        else:
            values[spec.name] = _ro(flat[start : start + spec.count].copy())
    for name in _FINITE_FIELDS:
        if not np.all(np.isfinite(values[name])):  # type: ignore[arg-type]
            raise PacketError(f"field {name} is not finite: the stream is misframed or corrupt")
    if not -1 <= values["robot_mode"] <= 9:  # type: ignore[operator]
        raise PacketError(f"robot_mode {values['robot_mode']} is out of range")
    if not 1 <= values["safety_mode"] <= 11:  # type: ignore[operator]
        raise PacketError(f"safety_mode {values['safety_mode']} is out of range")
    status = values.get("safety_status")
    if status is not None and not 0 <= status <= 13:  # type: ignore[operator]
        raise PacketError(f"safety_status {status} is out of range")
    modes = np.asarray(values["joint_modes"])
    if not np.all((modes >= 236) & (modes <= 255) & (modes == np.round(modes))):
        raise PacketError(f"joint_modes {modes} are not UR joint modes (236-255)")
    return RealtimeState(**values)  # type: ignore[arg-type]


def build_packet(size: int, values: Mapping[str, ArrayLike], total: int | None = None) -> bytes:
    """Pack field values into a packet of the given layout; absent fields are zero.

    ``total`` (longer than ``size``) pads with zeros to stand in for a newer version's longer
    packet. Used by the emulator. Unknown names and wrong lengths are errors, so a typo
    cannot silently stream zeros.
    """
    layout = LAYOUTS.get(size)
    if layout is None:
        raise PacketError(f"unknown realtime packet size {size} (known: {sorted(LAYOUTS)})")
    total = size if total is None else total
    if total < size or (total - 4) % 8:
        raise PacketError(f"a {size}-byte layout cannot fill a {total}-byte packet")
    by_name = {spec.name: spec for spec in layout.fields}
    flat = np.zeros((total - 4) // 8, dtype=_F8)
    for name, value in values.items():
        if name == "message_size" or value is None:
            continue
        spec = by_name.get(name)
        if spec is None:
            raise PacketError(f"field {name!r} is not in the {size}-byte layout")
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
        if arr.size != spec.count:
            raise PacketError(f"field {name!r} needs {spec.count} values, got {arr.size}")
        start = (spec.offset - 4) // 8
        flat[start : start + spec.count] = arr
    return _HEADER.pack(total) + flat.tobytes()


def state_to_bytes(state: RealtimeState) -> bytes:
    """Pack a RealtimeState back into wire bytes in its own layout (a longer packet's
    unknown tail comes back as zeros)."""
    layout = layout_for_size(state.message_size)
    if layout is None:
        raise PacketError(f"unknown realtime packet size {state.message_size}")
    known = {spec.name for spec in layout.fields}
    values = {f.name: getattr(state, f.name) for f in fields(state) if f.name in known}
    return build_packet(layout.size, values, state.message_size)


_LOGGED_SIZES: set[int] = set()


def _note_longer(size: int) -> None:
    """Say once per process that a packet is longer than every layout known here."""
    if size not in _LOGGED_SIZES:
        _LOGGED_SIZES.add(size)
        log.warning(
            "ur5: the controller sends %d-byte realtime packets, longer than any layout known "
            "here; reading their first %d bytes (a newer software version?)",
            size,
            _PREFIX.size,
        )


class PacketFramer:
    """Cut a TCP byte stream into whole packets by ``message_size``.

    The first packet fixes the size (or ``expected_size`` does: the layout of the configured
    ``firmware``, or of the one the controller reported, ``reported_by`` naming who said it);
    a later packet of another size, or an unknown size, raises PacketError and the framer
    refuses further bytes: once misframed, the only safe recovery is a new connection. An
    expected size accepts a longer packet of a size no layout has (a newer minor version),
    never another known layout's size.
    """

    def __init__(
        self,
        expected_size: int | None = None,
        firmware: str | None = None,
        reported_by: str | None = None,
    ) -> None:
        if expected_size is not None and expected_size not in LAYOUTS:
            raise PacketError(f"unknown realtime packet size {expected_size}")
        self._buf = bytearray()
        self.size: int | None = None
        self.expected = expected_size
        self.firmware = firmware
        self.reported_by = reported_by  # who said the firmware, when it was not configured
        self.failed: str | None = None

    @property
    def buffered(self) -> int:
        """Bytes held that do not yet make a whole packet."""
        return len(self._buf)

    def _accept(self, size: int) -> None:
        """Check the first packet's size against the configuration; lock it."""
        if layout_for_size(size) is None:
            self._fail(f"unknown realtime packet size {size} (known: {sorted(LAYOUTS)})")
        expected = self.expected
        if expected is not None and size != expected:
            newer = size not in LAYOUTS and size > expected
            if not newer and self.reported_by is not None:
                self._fail(
                    f"controller sends {size}-byte packets, but {self.reported_by} reports "
                    f"software {self.firmware}, which streams {expected}-byte packets"
                )
            if not newer:
                what = f"firmware {self.firmware}" if self.firmware else "firmware"
                self._fail(
                    f"controller sends {size}-byte packets, but {what} with {expected}-byte"
                    " packets was configured"
                )
        if size not in LAYOUTS:
            _note_longer(size)
        self.size = size

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Add received bytes; return the whole packets they complete, oldest first."""
        if self.failed is not None:
            raise PacketError(f"framer already failed: {self.failed}")
        self._buf += data
        out: list[bytes] = []
        while len(self._buf) >= 4:
            (size,) = _HEADER.unpack_from(self._buf, 0)
            if self.size is None:
                self._accept(size)
            elif size != self.size:
                self._fail(f"packet size changed from {self.size} to {size} mid-stream")
            if len(self._buf) < size:
                break
            out.append(bytes(self._buf[:size]))
            del self._buf[:size]
        return out

    def _fail(self, reason: str) -> None:
        self.failed = reason
        self._buf.clear()
        raise PacketError(reason)
