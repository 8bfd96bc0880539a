"""UR realtime-interface (port 30003) state packets: layouts, parser, builder and stream framer.

The controller streams one packet every 8 ms. Every packet starts with a big-endian int32
``message_size``; every other field is a big-endian float64 (or an array of them). The size
tells the firmware layout apart (1044 for 3.0-3.1, 1060 for 3.2-3.4, 1108 for 3.5+).

TCP is a byte stream, so the framer cuts packets by ``message_size``: a short read waits for
more bytes (it never pads), coalesced packets are split, and an unknown size is an error,
because a misframed stream cannot be trusted to steer an arm.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ppor.errors import PporError

__all__ = [
    "LAYOUTS",
    "FIELDS_1044",
    "FIELDS_1060",
    "FIELDS_1108",
    "FieldSpec",
    "Layout",
    "PacketError",
    "PacketFramer",
    "RealtimeState",
    "build_packet",
    "layout_for_firmware",
    "parse_packet",
    "state_to_bytes",
]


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


@dataclass(frozen=True)
class Layout:
    """A firmware's packet layout: its total size and its field table."""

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
    1108: Layout(1108, ">=3.5", FIELDS_1108),
}
_HEADER = struct.Struct(">i")
# Packets are read as a single big-endian float64 array after the 4-byte header.
_F8 = np.dtype(">f8")


def layout_for_firmware(firmware: float) -> Layout:
    """The layout a controller of this software version streams (3.0 or newer only)."""
    if firmware >= 3.5:
        return LAYOUTS[1108]
    if firmware >= 3.2:
        return LAYOUTS[1060]
    if firmware >= 3.0:
        return LAYOUTS[1044]
    raise PacketError(f"firmware {firmware} is older than 3.0; its realtime layout is unsupported")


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


_STATE_FIELDS = {f.name for f in fields(RealtimeState)}
_INT_FIELDS = {"digital_input_bits", "robot_mode", "safety_mode", "digital_outputs"}
# Values that must be finite for the packet to steer anything. Together with the integer
# and range checks below they catch a misframed packet, whose fields are shifted bytes.
_FINITE_FIELDS = ("time", "q_actual", "qd_actual", "q_target", "qd_target", "tool_vector_actual")


def _as_int(name: str, value: float) -> int:
    if not math.isfinite(value) or value != round(value):
        raise PacketError(f"field {name} = {value!r} is not an integer: the stream is misframed")
    return int(value)


def parse_packet(data: bytes | bytearray | memoryview) -> RealtimeState:
    """Parse one whole packet; raise PacketError on any size mismatch or nonsense value."""
    if len(data) < 4:
        raise PacketError(f"packet of {len(data)} bytes has no message_size header")
    (size,) = _HEADER.unpack_from(data, 0)
    layout = LAYOUTS.get(size)
    if layout is None:
        raise PacketError(f"unknown realtime packet size {size} (known: {sorted(LAYOUTS)})")
    if len(data) != size:
        raise PacketError(f"packet says message_size {size} but holds {len(data)} bytes")
    flat = np.frombuffer(data, dtype=_F8, offset=4).astype(np.float64)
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
    modes = np.asarray(values["joint_modes"])
    if not np.all((modes >= 236) & (modes <= 255) & (modes == np.round(modes))):
        raise PacketError(f"joint_modes {modes} are not UR joint modes (236-255)")
    return RealtimeState(**values)  # type: ignore[arg-type]


def build_packet(size: int, values: Mapping[str, ArrayLike]) -> bytes:
    """Pack field values into a packet of the given layout; absent fields are zero.

    Used by the emulator. Unknown names and wrong lengths are errors, so a typo cannot
    silently stream zeros.
    """
    layout = LAYOUTS.get(size)
    if layout is None:
        raise PacketError(f"unknown realtime packet size {size} (known: {sorted(LAYOUTS)})")
    by_name = {spec.name: spec for spec in layout.fields}
    flat = np.zeros((size - 4) // 8, dtype=_F8)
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
    return _HEADER.pack(size) + flat.tobytes()


def state_to_bytes(state: RealtimeState) -> bytes:
    """Pack a RealtimeState back into wire bytes in its own layout."""
    values = {f.name: getattr(state, f.name) for f in fields(state) if f.name != "message_size"}
    if state.message_size != 1108:
        values.pop("elbow_position", None)
        values.pop("elbow_velocity", None)
    if state.message_size == 1044:
        values.pop("digital_outputs", None)
        values.pop("program_state", None)
    return build_packet(state.message_size, values)


class PacketFramer:
    """Cut a TCP byte stream into whole packets by ``message_size``.

    The first packet fixes the layout (or ``expected_size`` does); a later packet of another
    size, or an unknown size, raises PacketError and the framer refuses further bytes: once
    misframed, the only safe recovery is a new connection.
    """

    def __init__(self, expected_size: int | None = None) -> None:
        if expected_size is not None and expected_size not in LAYOUTS:
            raise PacketError(f"unknown realtime packet size {expected_size}")
        self._buf = bytearray()
        self.size: int | None = expected_size
        self._configured = expected_size is not None
        self.failed: str | None = None

    @property
    def buffered(self) -> int:
        """Bytes held that do not yet make a whole packet."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Add received bytes; return the whole packets they complete, oldest first."""
        if self.failed is not None:
            raise PacketError(f"framer already failed: {self.failed}")
        self._buf += data
        out: list[bytes] = []
        while len(self._buf) >= 4:
            (size,) = _HEADER.unpack_from(self._buf, 0)
            if size not in LAYOUTS:
                self._fail(f"unknown realtime packet size {size} (known: {sorted(LAYOUTS)})")
            if self.size is None:
                self.size = size
            elif size != self.size:
                if self._configured:
                    self._fail(
                        f"controller sends {size}-byte packets, but firmware with {self.size}-byte"
                        " packets was configured"
                    )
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
