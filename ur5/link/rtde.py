"""UR's Real-Time Data Exchange (RTDE, port 30004): messages, the variable table, a framer,
and the output recipe the link reads its state by.

Written here rather than taken from ur-rtde or UR's Python client because the link needs
RTDE as a *state source inside its own select loop*, next to the realtime socket that carries
the commands: one thread, one clock, the same fault path for both sockets. ur-rtde's receive
interface runs its own thread and hides a stalled or garbled stream behind its reconnects;
UR's client blocks per call. The emulator's server half is written against the same table,
and ur-rtde (a client ppor did not write) is the test that both halves speak RTDE.

Every message is a big-endian uint16 ``size`` (header included), a uint8 ``type`` and a
payload. Protocol version 2 adds the output frequency to a setup request and a recipe id to
setups and data packages; version 1 has neither. A variable the controller does not know
is answered ``NOT_FOUND``, an input another client holds ``IN_USE``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ppor.errors import PporError

__all__ = [
    "INPUTS",
    "OUTPUTS",
    "RECIPE",
    "RtdeError",
    "RtdeFramer",
    "RtdeState",
    "Recipe",
    "message",
]

# message types
REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")
TYPES = {
    REQUEST_PROTOCOL_VERSION,
    GET_URCONTROL_VERSION,
    TEXT_MESSAGE,
    DATA_PACKAGE,
    SETUP_OUTPUTS,
    SETUP_INPUTS,
    START,
    PAUSE,
}
HEADER = struct.Struct(">HB")
MAX_MESSAGE = 4096  # a data package of every variable fits; more is garbage

# RTDE type name -> struct format of its value
FORMATS = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_V6 = "VECTOR6D"
OUTPUTS: dict[str, str] = {
    "timestamp": "DOUBLE",
    **{
        name: _V6
        for name in (
            "target_q",
            "target_qd",
            "target_qdd",
            "target_current",
            "target_moment",
            "actual_q",
            "actual_qd",
            "actual_current",
            "joint_control_output",
            "actual_TCP_pose",
            "actual_TCP_speed",
            "actual_TCP_force",
            "target_TCP_pose",
            "target_TCP_speed",
            "joint_temperatures",
            "actual_joint_voltage",
        )
    },
    "ft_raw_wrench": _V6,
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": _V6,
    "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "runtime_state": "UINT32",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    **{f"output_int_register_{i}": "INT32" for i in range(48)},
    **{f"output_double_register_{i}": "DOUBLE" for i in range(48)},
}
INPUTS: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
}
# What the link asks for: the list, plus what LinkState carries.
RECIPE = (
    "timestamp",
    "actual_q",
    "actual_qd",
    "target_q",
    "target_qd",
    "target_qdd",
    "actual_TCP_pose",
    "target_TCP_pose",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "speed_scaling",
    "robot_status_bits",
    "safety_status_bits",
)


class RtdeError(PporError):
    """An RTDE message that cannot be trusted, or a setup the controller refused."""


def message(kind: int, payload: bytes = b"") -> bytes:
    """One whole message: header and payload."""
    return HEADER.pack(HEADER.size + len(payload), kind) + payload


@dataclass(frozen=True)
class Recipe:
    """An output or input recipe: its variables, their types and the packed layout."""

    rid: int
    names: tuple[str, ...]
    types: tuple[str, ...]

    @property
    def struct(self) -> struct.Struct:
        return struct.Struct(">" + "".join(FORMATS[t] for t in self.types))

    def unpack(self, payload: bytes) -> dict[str, object]:
        """Values of a data package's payload (after the recipe id in version 2)."""
        layout = self.struct
        if len(payload) != layout.size:
            raise RtdeError(f"data package of {len(payload)} bytes for a {layout.size}-byte recipe")
        flat = layout.unpack(payload)
        out: dict[str, object] = {}
        i = 0
        for name, kind in zip(self.names, self.types, strict=True):
            n = int(FORMATS[kind][0]) if FORMATS[kind][0].isdigit() else 1
            out[name] = flat[i] if n == 1 else flat[i : i + n]
            i += n
        return out

    def pack(self, values: dict[str, object]) -> bytes:
        flat: list[object] = []
        for name, kind in zip(self.names, self.types, strict=True):
            value = values.get(name)
            code = FORMATS[kind]
            if code[0].isdigit():  # a vector: absent ones are zeros
                flat.extend([0] * int(code[0]) if value is None else value)  # type: ignore[arg-type]
            else:
                flat.append(0 if value is None else value)
        return self.struct.pack(*flat)


def _ro(values: object) -> NDArray[np.float64]:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class RtdeState:
    """One data package of :data:`RECIPE`, under the realtime state's field names (what the
    arm, the reacher and the link process read). ``message_size`` is the package's size."""

    message_size: int
    time: float
    q_actual: NDArray[np.float64]
    qd_actual: NDArray[np.float64]
    q_target: NDArray[np.float64]
    qd_target: NDArray[np.float64]
    qdd_target: NDArray[np.float64]
    tool_vector_actual: NDArray[np.float64]
    tool_vector_target: NDArray[np.float64]
    robot_mode: int
    safety_mode: int
    runtime_state: int
    speed_scaling: float
    robot_status_bits: int
    safety_status_bits: int

    @classmethod
    def from_values(cls, size: int, v: dict[str, object]) -> RtdeState:
        state = cls(
            message_size=size,
            time=float(v["timestamp"]),  # type: ignore[arg-type]
            q_actual=_ro(v["actual_q"]),
            qd_actual=_ro(v["actual_qd"]),
            q_target=_ro(v["target_q"]),
            qd_target=_ro(v["target_qd"]),
            qdd_target=_ro(v["target_qdd"]),
            tool_vector_actual=_ro(v["actual_TCP_pose"]),
            tool_vector_target=_ro(v["target_TCP_pose"]),
            robot_mode=int(v["robot_mode"]),  # type: ignore[call-overload]
            safety_mode=int(v["safety_mode"]),  # type: ignore[call-overload]
            runtime_state=int(v["runtime_state"]),  # type: ignore[call-overload]
            speed_scaling=float(v["speed_scaling"]),  # type: ignore[arg-type]
            robot_status_bits=int(v["robot_status_bits"]),  # type: ignore[call-overload]
            safety_status_bits=int(v["safety_status_bits"]),  # type: ignore[call-overload]
        )
        for name in ("q_actual", "qd_actual", "q_target", "qd_target", "tool_vector_actual"):
            if not np.all(np.isfinite(getattr(state, name))):
                raise RtdeError(f"RTDE {name} is not finite: the stream is corrupt")
        if not np.isfinite(state.time):
            raise RtdeError("RTDE timestamp is not finite: the stream is corrupt")
        if not -1 <= state.robot_mode <= 9:
            raise RtdeError(f"RTDE robot_mode {state.robot_mode} is out of range")
        if not 1 <= state.safety_mode <= 11:
            raise RtdeError(f"RTDE safety_mode {state.safety_mode} is out of range")
        return state


class RtdeFramer:
    """Cut an RTDE byte stream into (type, payload) by its uint16 sizes; a size under the
    header's or over :data:`MAX_MESSAGE`, or an unknown type, fails it for good."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.failed: str | None = None

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        if self.failed is not None:
            raise RtdeError(f"RTDE framer already failed: {self.failed}")
        self._buf += data
        out: list[tuple[int, bytes]] = []
        while len(self._buf) >= HEADER.size:
            size, kind = HEADER.unpack_from(self._buf, 0)
            if kind not in TYPES or not HEADER.size <= size <= MAX_MESSAGE:
                self.failed = f"RTDE message of type {kind} and size {size}: misframed"
                self._buf.clear()
                raise RtdeError(self.failed)
            if len(self._buf) < size:
                break
            out.append((kind, bytes(self._buf[HEADER.size : size])))
            del self._buf[:size]
        return out


def split_names(payload: bytes) -> list[str]:
    text = payload.decode("ascii", "replace").strip()
    return [n.strip() for n in text.split(",") if n.strip()]


def text_message(text: str, source: str = "ppor", level: int = 2) -> bytes:
    """A TEXT_MESSAGE (version 2 layout: lengths, message, source, warning level)."""
    m, s = text.encode()[:255], source.encode()[:255]
    return message(TEXT_MESSAGE, bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level]))
