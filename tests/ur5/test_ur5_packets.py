"""The realtime parser against packets packed by hand from the facts sheet's offset table."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from ppor.ur5.link.packets import (
    LAYOUTS,
    PacketError,
    build_packet,
    layout_for_firmware,
    parse_packet,
    state_to_bytes,
)

# Offsets copied from ../shared/reference/ur5-senseact-facts.md (and UR's client-interface
# description for the 1044 layout's tail), written out here so the test does not share the
# module's own table.
OFFSETS = {
    "time": (4, 1),
    "q_target": (12, 6),
    "qd_target": (60, 6),
    "qdd_target": (108, 6),
    "i_target": (156, 6),
    "m_target": (204, 6),
    "q_actual": (252, 6),
    "qd_actual": (300, 6),
    "i_actual": (348, 6),
    "i_control": (396, 6),
    "tool_vector_actual": (444, 6),
    "tcp_speed_actual": (492, 6),
    "tcp_force": (540, 6),
    "tool_vector_target": (588, 6),
    "tcp_speed_target": (636, 6),
    "digital_input_bits": (684, 1),
    "motor_temperatures": (692, 6),
    "controller_timer": (740, 1),
    "test_value": (748, 1),
    "robot_mode": (756, 1),
    "joint_modes": (764, 6),
    "safety_mode": (812, 1),
    "speed_scaling": (940, 1),
}
OFFSETS_1060 = {"program_state": (1052, 1)}
OFFSETS_1108 = {"elbow_position": (1060, 3), "elbow_velocity": (1084, 3)}
INTEGERS = {"digital_input_bits": 5.0, "robot_mode": 7.0, "safety_mode": 1.0}


def hand_packet(size: int, seed: int = 0) -> tuple[bytes, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    table = dict(OFFSETS)
    if size >= 1060:
        table |= OFFSETS_1060
    if size == 1108:
        table |= OFFSETS_1108
    buf = bytearray(size)
    struct.pack_into(">i", buf, 0, size)
    values: dict[str, np.ndarray] = {}
    for name, (offset, count) in table.items():
        if name in INTEGERS:
            vals = np.array([INTEGERS[name]])
        elif name == "joint_modes":
            vals = np.full(6, 253.0)
        else:
            vals = rng.uniform(-3.0, 3.0, count)
        struct.pack_into(f">{count}d", buf, offset, *vals)
        values[name] = vals
    return bytes(buf), values


@pytest.mark.parametrize("size", [1044, 1060, 1108])
def test_parser_reads_hand_packed_fields(size: int) -> None:
    raw, values = hand_packet(size, seed=size)
    state = parse_packet(raw)
    assert state.message_size == size
    for name, expected in values.items():
        got = getattr(state, name)
        np.testing.assert_array_equal(np.atleast_1d(np.asarray(got, dtype=float)), expected)
    assert isinstance(state.robot_mode, int) and state.robot_mode == 7
    assert isinstance(state.safety_mode, int) and state.safety_mode == 1
    assert (state.program_state is None) == (size == 1044)
    assert (state.elbow_position is None) == (size != 1108)


def test_state_arrays_are_read_only() -> None:
    state = parse_packet(hand_packet(1108)[0])
    with pytest.raises(ValueError):
        state.q_actual[0] = 1.0


@pytest.mark.parametrize("size", [1044, 1060, 1108])
def test_builder_round_trips_and_matches_hand_packing(size: int) -> None:
    raw, values = hand_packet(size, seed=1)
    state = parse_packet(raw)
    # The builder packs the same fields to the same bytes (reserved fields are zero in both).
    assert state_to_bytes(state) == raw
    assert build_packet(size, values) == raw


def test_layout_sizes_match_firmware() -> None:
    assert layout_for_firmware(3.5).size == 1108
    assert layout_for_firmware(3.4).size == 1060
    assert layout_for_firmware(3.2).size == 1060
    assert layout_for_firmware(3.1).size == 1044
    assert sorted(LAYOUTS) == [1044, 1060, 1108]
    with pytest.raises(PacketError, match="older than 3.0"):
        layout_for_firmware(1.8)


def test_unknown_size_is_a_clear_error() -> None:
    raw = bytearray(hand_packet(1108)[0])
    struct.pack_into(">i", raw, 0, 812)
    with pytest.raises(PacketError, match="unknown realtime packet size 812"):
        parse_packet(bytes(raw[:812]))


def test_size_mismatch_is_an_error() -> None:
    raw = hand_packet(1060)[0]
    with pytest.raises(PacketError, match="holds 1059 bytes"):
        parse_packet(raw[:-1])
    with pytest.raises(PacketError, match="no message_size"):
        parse_packet(raw[:3])


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("safety_mode", 3.5, "not an integer"),
        ("safety_mode", 0.0, "safety_mode 0"),
        ("robot_mode", 42.0, "robot_mode 42"),
        ("q_actual", float("nan"), "not finite"),
        ("joint_modes", 1.25e-300, "joint_modes"),
    ],
)
def test_nonsense_values_are_rejected(name: str, value: float, match: str) -> None:
    raw = bytearray(hand_packet(1108)[0])
    struct.pack_into(">d", raw, OFFSETS[name][0], value)
    with pytest.raises(PacketError, match=match):
        parse_packet(bytes(raw))


def test_builder_rejects_typos_and_wrong_lengths() -> None:
    with pytest.raises(PacketError, match="not in the 1044-byte layout"):
        build_packet(1044, {"elbow_position": [0, 0, 0]})
    with pytest.raises(PacketError, match="needs 6 values"):
        build_packet(1108, {"q_actual": [0.0, 1.0]})
