"""The stream framer: split reads wait for bytes, coalesced reads split, bad sizes fail."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from ppor.ur5.link.packets import PacketError, PacketFramer, build_packet, parse_packet


def packets(size: int, n: int) -> list[bytes]:
    fixed = {"joint_modes": np.full(6, 253.0), "robot_mode": 7.0, "safety_mode": 1.0}
    return [
        build_packet(size, {"time": 0.008 * i, "q_actual": np.full(6, i), **fixed})
        for i in range(n)
    ]


@pytest.mark.parametrize("size", [1044, 1060, 1108])
def test_byte_by_byte_reads_never_pad(size: int) -> None:
    stream = b"".join(packets(size, 3))
    framer = PacketFramer()
    out: list[bytes] = []
    for i in range(len(stream)):
        got = framer.feed(stream[i : i + 1])
        # A packet appears exactly when its last byte arrives, never earlier.
        if (i + 1) % size == 0:
            assert len(got) == 1
        else:
            assert got == []
        out += got
    assert out == packets(size, 3)
    assert framer.buffered == 0
    assert framer.size == size


def test_reads_split_at_random_points() -> None:
    rng = np.random.default_rng(0)
    expected = packets(1108, 20)
    stream = b"".join(expected)
    cuts = np.sort(rng.choice(np.arange(1, len(stream)), 60, replace=False))
    framer = PacketFramer()
    out: list[bytes] = []
    start = 0
    for cut in [*cuts.tolist(), len(stream)]:
        out += framer.feed(stream[start:cut])
        start = cut
    assert out == expected
    assert [parse_packet(p).time for p in out] == pytest.approx([0.008 * i for i in range(20)])


def test_coalesced_packets_split_in_one_read() -> None:
    expected = packets(1060, 5)
    framer = PacketFramer()
    # Five whole packets plus a header's worth of the sixth in one read.
    tail = packets(1060, 6)[5]
    assert framer.feed(b"".join(expected) + tail[:7]) == expected
    assert framer.buffered == 7
    assert framer.feed(tail[7:]) == [tail]


def test_short_header_waits() -> None:
    framer = PacketFramer()
    assert framer.feed(b"\x00\x00") == []
    assert framer.buffered == 2


def test_unknown_size_is_a_clear_error_and_the_framer_stays_failed() -> None:
    framer = PacketFramer()
    with pytest.raises(PacketError, match="unknown realtime packet size 999"):
        framer.feed(struct.pack(">i", 999) + bytes(20))
    with pytest.raises(PacketError, match="already failed"):
        framer.feed(packets(1108, 1)[0])


def test_size_change_mid_stream_is_an_error() -> None:
    framer = PacketFramer()
    framer.feed(packets(1108, 1)[0])
    with pytest.raises(PacketError, match="changed from 1108 to 1060"):
        framer.feed(packets(1060, 1)[0])


def test_expected_size_rejects_other_firmware() -> None:
    framer = PacketFramer(expected_size=1044)
    with pytest.raises(PacketError, match="1108-byte packets, but firmware with 1044"):
        framer.feed(packets(1108, 1)[0])


def test_truncated_packet_is_caught_by_framing_or_validation() -> None:
    """A packet cut short and followed by whole ones misframes; the error must come, and no
    hybrid of two packets may parse as a state."""
    for cut in (5, 8, 12, 100, 557, 1000, 1100):
        good = packets(1108, 4)
        stream = good[0][:cut] + b"".join(good[1:])
        framer = PacketFramer()
        with pytest.raises(PacketError):
            for p in framer.feed(stream):
                parse_packet(p)
