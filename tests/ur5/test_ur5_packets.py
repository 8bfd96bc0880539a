"""The realtime parser against packets packed by hand from the facts sheet's offset table."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from ppor.ur5.link.packets import (
    LAYOUTS,
    PacketError,
    PacketFramer,
    build_packet,
    layout_for_firmware,
    layout_for_version,
    parse_packet,
    state_to_bytes,
)
from ppor.ur5.link.versions import VersionError, parse_version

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
OFFSETS_1116 = {"safety_status": (1108, 1)}  # ur_modern_driver PR #334, UR's RealTime 5.9
# UR's RealTime 5.10: payload mass, CoG (x, y, z), inertia (Ixx, Iyy, Izz, Ixy, Ixz, Iyz)
OFFSETS_1196 = {"payload_mass": (1116, 1), "payload_cog": (1124, 3), "payload_inertia": (1148, 6)}
INTEGERS = {"digital_input_bits": 5.0, "robot_mode": 7.0, "safety_mode": 1.0, "safety_status": 1.0}
SIZES = [1044, 1060, 1108, 1116, 1196]


def hand_packet(size: int, seed: int = 0) -> tuple[bytes, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    table = dict(OFFSETS)
    if size >= 1060:
        table |= OFFSETS_1060
    if size >= 1108:
        table |= OFFSETS_1108
    if size >= 1116:
        table |= OFFSETS_1116
    if size >= 1196:
        table |= OFFSETS_1196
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


@pytest.mark.parametrize("size", SIZES)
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
    assert (state.elbow_position is None) == (size < 1108)
    assert (state.safety_status is None) == (size < 1116)
    assert (state.payload_inertia is None) == (size < 1196)


def test_state_arrays_are_read_only() -> None:
    state = parse_packet(hand_packet(1108)[0])
    with pytest.raises(ValueError):
        state.q_actual[0] = 1.0


@pytest.mark.parametrize("size", SIZES)
def test_builder_round_trips_and_matches_hand_packing(size: int) -> None:
    raw, values = hand_packet(size, seed=1)
    state = parse_packet(raw)
    # The builder packs the same fields to the same bytes (reserved fields are zero in both).
    assert state_to_bytes(state) == raw
    assert build_packet(size, values) == raw


@pytest.mark.parametrize(
    ("version", "size"),
    [
        ("3.0", 1044),
        ("3.1", 1044),
        ("3.2", 1060),
        ("3.4", 1060),
        ("3.5", 1108),
        ("3.9", 1108),
        ("3.10", 1116),  # the float 3.10 is 3.1: the reason versions are tuples
        ("3.15.7.106331", 1116),
        ("5.4", 1116),
        ("5.9", 1116),
        ("5.10", 1196),
        ("5.12.2", 1196),
        ((5, 23), 1196),
    ],
)
def test_layout_sizes_match_the_software_version(version: str, size: int) -> None:
    layout = layout_for_version(version)
    assert layout is not None and layout.size == size
    assert sorted(LAYOUTS) == SIZES


def test_versions_without_a_settled_layout() -> None:
    assert layout_for_version("5.2") is None  # detected from the first packet instead
    with pytest.raises(PacketError, match="no source settles .* 5.2"):
        layout_for_firmware("5.2")
    with pytest.raises(PacketError, match="older than 3.0"):
        layout_for_version("1.8")


def test_versions_are_tuples_never_floats() -> None:
    assert parse_version("3.10") == (3, 10) != parse_version("3.1")
    assert parse_version("5.12.2.1101534") == (5, 12, 2, 1101534)
    with pytest.raises(VersionError, match="not a float"):
        parse_version(3.10)  # type: ignore[arg-type]
    with pytest.raises(VersionError, match="cannot read"):
        parse_version("five")


def test_a_longer_packet_of_a_newer_version_is_read_by_its_known_prefix(
    caplog: pytest.LogCaptureFixture,
) -> None:
    raw, values = hand_packet(1116, seed=3)
    longer = struct.pack(">i", 1260) + raw[4:] + bytes(144)
    state = parse_packet(longer)
    assert state.message_size == 1260
    np.testing.assert_array_equal(state.q_actual, values["q_actual"])
    assert state.safety_status == 1 and state.payload_mass is None
    assert state_to_bytes(state) == longer
    # A configured 5.12 (1196) accepts it as newer; a configured 3.5 (1108) does too, but no
    # configuration accepts another known layout's size.
    with caplog.at_level("WARNING"):
        for _ in range(2):
            assert PacketFramer(1196, "5.12").feed(longer + longer) == [longer, longer]
    assert sum("1260-byte realtime packets" in r.message for r in caplog.records) == 1
    with pytest.raises(PacketError, match="1116-byte packets, but firmware 5.12 with 1196"):
        PacketFramer(1196, "5.12").feed(raw)


@pytest.mark.parametrize("size", [1120, 1117, 5000, -8])
def test_sizes_no_layout_explains_are_refused(size: int) -> None:
    raw = struct.pack(">i", size) + bytes(max(0, size - 4))
    with pytest.raises(PacketError, match=f"unknown realtime packet size {size}"):
        PacketFramer().feed(raw)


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
