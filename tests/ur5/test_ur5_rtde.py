"""The emulator's RTDE server over real TCP: with raw messages, and with ur-rtde, a client
ppor did not write."""

from __future__ import annotations

import contextlib
import json
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest
from ur5_link_support import emulator

from ppor.ur5.link import rtde
from ppor.ur5.link.rtde import RECIPE, Recipe, RtdeFramer, message
from ppor.ur5.sim.setups import UR5_DEFAULT


class Raw:
    """A bare RTDE connection: send a message, read the next one of a type."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.framer = RtdeFramer()
        self.pending: list[tuple[int, bytes]] = []

    def ask(self, kind: int, payload: bytes = b"") -> bytes:
        self.sock.sendall(message(kind, payload))
        return self.next(kind)

    def next(self, kind: int) -> bytes:
        while True:
            for i, (k, p) in enumerate(self.pending):
                if k == kind:
                    del self.pending[i]
                    return p
            self.pending += self.framer.feed(self.sock.recv(65536))

    def close(self) -> None:
        self.sock.close()


@contextlib.contextmanager
def raw(port: int) -> Iterator[Raw]:
    client = Raw(port)
    try:
        yield client
    finally:
        client.close()


def test_protocol_2_version_recipe_and_data() -> None:
    with emulator(firmware="5.12") as emu, raw(emu.rtde_port) as c:  # type: ignore[arg-type]
        assert c.ask(rtde.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == b"\x01"
        assert struct.unpack(">IIII", c.ask(rtde.GET_URCONTROL_VERSION)) == (5, 12, 0, 0)
        reply = c.ask(rtde.SETUP_OUTPUTS, struct.pack(">d", 125.0) + ",".join(RECIPE).encode())
        rid, types = reply[0], reply[1:].decode().split(",")
        assert rid > 0 and types[:2] == ["DOUBLE", "VECTOR6D"] and "NOT_FOUND" not in types
        assert c.ask(rtde.START) == b"\x01"
        recipe = Recipe(rid, RECIPE, tuple(types))
        first = c.next(rtde.DATA_PACKAGE)
        second = c.next(rtde.DATA_PACKAGE)
        assert first[0] == rid
        a, b = recipe.unpack(first[1:]), recipe.unpack(second[1:])
        np.testing.assert_allclose(a["actual_q"], UR5_DEFAULT.q_ref, atol=1e-6)
        assert a["safety_mode"] == 1 and a["robot_mode"] == 7 and a["safety_status_bits"] == 1
        # 125 Hz asked of a 500 Hz controller: every fourth 2 ms tick
        assert b["timestamp"] - a["timestamp"] == pytest.approx(0.008)  # type: ignore[operator]
        assert c.ask(rtde.PAUSE) == b"\x01"


def test_protocol_1_fallback_not_found_and_in_use() -> None:
    with emulator(firmware="3.15") as emu, raw(emu.rtde_port) as c, raw(emu.rtde_port) as d:  # type: ignore[arg-type]
        assert c.ask(rtde.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 3)) == b"\x00"
        assert c.ask(rtde.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 1)) == b"\x01"
        # version 1: no frequency, no recipe id; an unknown variable is NOT_FOUND
        types = c.ask(rtde.SETUP_OUTPUTS, b"timestamp,no_such_thing").decode().split(",")
        assert types == ["DOUBLE", "NOT_FOUND"]
        assert c.ask(rtde.SETUP_OUTPUTS, b"timestamp,actual_q").decode() == "DOUBLE,VECTOR6D"
        assert c.ask(rtde.START) == b"\x01"
        package = c.next(rtde.DATA_PACKAGE)
        assert len(package) == 8 + 48  # no recipe id in version 1
        # an input one client holds is IN_USE for another
        d.ask(rtde.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
        assert d.ask(rtde.SETUP_INPUTS, b"input_int_register_0")[1:] == b"INT32"
        assert c.ask(rtde.SETUP_INPUTS, b"input_int_register_0") == b"IN_USE"


def test_text_message_on_a_protective_stop() -> None:
    with emulator(firmware="5.12") as emu, raw(emu.rtde_port) as c:  # type: ignore[arg-type]
        c.ask(rtde.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
        emu.raise_protective_stop("test")
        text = c.next(rtde.TEXT_MESSAGE)
        assert b"protective stop: test" in text


@contextlib.contextmanager
def emulator_process(firmware: str) -> Iterator[dict[str, int]]:
    """``ppor ur5-emulator`` in its own process (ur-rtde's constructor holds the GIL while it
    waits for the controller, so the controller cannot be a thread of the test)."""
    cmd = [sys.executable, "-m", "ppor.ur5.link.commands", "ur5-emulator", "--port", "0"]
    cmd += ["--dashboard-port", "0", "--rtde-port", "30004", "--firmware", firmware]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 20.0)
        line = proc.stdout.readline() if ready else ""
        if not line:
            pytest.skip("the emulator could not listen on RTDE's port 30004 (in use?)")
        yield json.loads(line)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.promise
def test_ur_rtde_reads_joint_positions_from_the_emulator() -> None:
    """One test for both firmwares: both need port 30004, which ur-rtde cannot change. The
    README promises the RTDE server was checked against ur-rtde, so under CI=true a skip
    (ur-rtde missing, the port taken) fails."""
    rtde_receive = pytest.importorskip("rtde_receive")  # ur-rtde, a dev extra
    for firmware in ("3.15", "5.12"):
        with emulator_process(firmware):
            receiver = rtde_receive.RTDEReceiveInterface("127.0.0.1")  # its default recipe
            try:
                deadline = time.monotonic() + 2.0
                while not receiver.getActualQ() and time.monotonic() < deadline:
                    time.sleep(0.01)
                np.testing.assert_allclose(receiver.getActualQ(), UR5_DEFAULT.q_ref, atol=1e-6)
                assert receiver.getSafetyMode() == 1 and receiver.getRobotMode() == 7
                t0 = receiver.getTimestamp()
                time.sleep(0.1)
                assert receiver.getTimestamp() > t0
            finally:
                receiver.disconnect()
