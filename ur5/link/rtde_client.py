"""The link's RTDE state source: the handshake, then data packages as states.

Why not ur-rtde here: see :mod:`ppor.ur5.link.rtde`. The handshake blocks (it runs once per
connection, before the stream); :meth:`RtdeSource.feed` never does, so the communicator's
select loop reads this socket as it reads the realtime one. Commands never go this way:
they stay URScript lines on port 30003.
"""

from __future__ import annotations

import logging
import socket
import struct
import time

from ppor.ur5.link import rtde
from ppor.ur5.link.rtde import RECIPE, Recipe, RtdeError, RtdeFramer, RtdeState, message
from ppor.ur5.link.versions import Version, format_version, stream_period

__all__ = ["RtdeSource"]

log = logging.getLogger(__name__)


class RtdeSource:
    """An RTDE connection streaming :data:`~ppor.ur5.link.rtde.RECIPE` at the controller's
    own rate. ``open`` raises RtdeError (a refusal, named) or OSError (no connection)."""

    def __init__(self, sock: socket.socket, protocol: int, version: Version, recipe: Recipe):
        self.sock = sock
        self.protocol = protocol
        self.version = version
        self.recipe = recipe
        self._framer = RtdeFramer()

    @classmethod
    def open(cls, host: str, port: int, timeout: float) -> RtdeSource:
        sock = socket.create_connection((host, port), timeout=timeout)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            framer = RtdeFramer()
            pending: list[tuple[int, bytes]] = []
            deadline = time.monotonic() + timeout

            def ask(kind: int, payload: bytes = b"") -> bytes:
                sock.sendall(message(kind, payload))
                while True:
                    for i, (k, p) in enumerate(pending):
                        if k == kind:
                            del pending[i]
                            return p
                        if k == rtde.TEXT_MESSAGE:
                            del pending[i]
                            log.info("ur5 RTDE text: %s", p.decode("utf-8", "replace"))
                            break
                    else:
                        if time.monotonic() > deadline:
                            raise RtdeError(f"no RTDE answer to message {chr(kind)!r}")
                        data = sock.recv(65536)
                        if not data:
                            raise RtdeError("the controller closed RTDE during the handshake")
                        pending.extend(framer.feed(data))

            protocol = 0
            for wanted in (2, 1):
                if ask(rtde.REQUEST_PROTOCOL_VERSION, struct.pack(">H", wanted)) == b"\x01":
                    protocol = wanted
                    break
            if not protocol:
                raise RtdeError("the controller accepts neither RTDE protocol version 2 nor 1")
            reply = ask(rtde.GET_URCONTROL_VERSION)
            version: Version = tuple(int(v) for v in struct.unpack(">IIII", reply[:16]))
            names = ",".join(RECIPE).encode()
            if protocol >= 2:
                frequency = 1.0 / stream_period(version)
                reply = ask(rtde.SETUP_OUTPUTS, struct.pack(">d", frequency) + names)
                rid, text = reply[0], reply[1:]
            else:
                rid, text = 1, ask(rtde.SETUP_OUTPUTS, names)
            types = tuple(text.decode("ascii", "replace").split(","))
            refused = [
                f"{n} ({t})"
                for n, t in zip(RECIPE, types, strict=False)
                if t in ("NOT_FOUND", "IN_USE")
            ]
            if refused or len(types) != len(RECIPE) or rid == 0:
                why = ", ".join(refused) or f"recipe id {rid}, types {','.join(types)}"
                raise RtdeError(
                    f"the controller (software {format_version(version)}) refused the RTDE "
                    f"output recipe: {why}"
                )
            if ask(rtde.START) != b"\x01":
                raise RtdeError("the controller refused to start the RTDE stream")
            source = cls(sock, protocol, version, Recipe(rid, RECIPE, types))
            source._framer = framer
            source._pending = [p for p in pending if p[0] == rtde.DATA_PACKAGE]
            sock.settimeout(0.5)
            return source
        except BaseException:
            sock.close()
            raise

    _pending: list[tuple[int, bytes]] = []

    def feed(self, data: bytes) -> list[RtdeState]:
        """States from received bytes; RtdeError on anything that is not a whole, sane
        package of our recipe (a text message is logged)."""
        messages = self._pending + self._framer.feed(data)
        self._pending = []
        states = []
        for kind, payload in messages:
            if kind == rtde.TEXT_MESSAGE:
                log.warning("ur5 RTDE text: %s", payload.decode("utf-8", "replace"))
                continue
            if kind != rtde.DATA_PACKAGE:
                raise RtdeError(f"unexpected RTDE message type {kind} in the stream")
            if self.protocol >= 2:
                if not payload or payload[0] != self.recipe.rid:
                    raise RtdeError(f"RTDE data package of an unknown recipe {payload[:1]!r}")
                payload = payload[1:]
            size = rtde.HEADER.size + len(payload) + (self.protocol >= 2)
            states.append(RtdeState.from_values(size, self.recipe.unpack(payload)))
        return states

    def close(self) -> None:
        try:
            self.sock.sendall(message(rtde.PAUSE))
        except OSError:
            pass
        self.sock.close()
