"""The emulator's RTDE server (port 30004): what a UR controller answers, for any client.

Protocol versions 1 and 2, ``get_urcontrol_version``, output recipes at any frequency up to
the stream's rate (``NOT_FOUND`` for a variable it does not know, and no recipe then), input
recipes (``IN_USE`` for an input another client holds; the values are taken and ignored),
text messages both ways, start and pause. The emulator's tick thread calls :meth:`publish`
once per stream period; each started client gets a data package every ``rate / frequency``
periods. Garbage, a stall and a drop reach RTDE clients too (a truncated packet and latency
are the realtime stream's only).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import struct
import threading
from dataclasses import dataclass, field

from ppor.ur5.link import rtde
from ppor.ur5.link.rtde import INPUTS, OUTPUTS, Recipe, RtdeError, RtdeFramer, message
from ppor.ur5.link.versions import Version

__all__ = ["RtdeServer"]

log = logging.getLogger(__name__)


@dataclass
class _Client:
    sock: socket.socket
    protocol: int = 1
    outputs: dict[int, tuple[Recipe, int]] = field(default_factory=dict)  # rid -> (, every)
    inputs: dict[int, Recipe] = field(default_factory=dict)
    started: bool = False
    alive: bool = True
    lock: threading.Lock = field(default_factory=threading.Lock)


class RtdeServer:
    """RTDE on ``host:port`` (0: a free port) for a controller of ``version`` streaming at
    ``rate_hz``."""

    def __init__(self, host: str, port: int, version: Version, rate_hz: float) -> None:
        self.version = version
        self.rate_hz = rate_hz
        self._listener = socket.create_server((host, port))
        self._listener.settimeout(0.2)
        self.port: int = self._listener.getsockname()[1]
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._claimed: dict[str, _Client] = {}
        self._stop = threading.Event()
        self._tick = 0
        self.texts: list[str] = []  # text messages received from clients
        self._thread = threading.Thread(target=self._accept_loop, name="emu-rtde", daemon=True)

    def start(self) -> RtdeServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self._listener.close()
        self.drop()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    @property
    def streaming(self) -> bool:
        """Whether any client has started a recipe (the tick thread builds values only then)."""
        return any(c.started for c in self._clients)

    def drop(self) -> None:
        """Close every RTDE connection (a cable pull, a reboot)."""
        with self._lock:
            clients, self._clients = self._clients, []
            self._claimed.clear()
        for client in clients:
            client.alive = False
            with contextlib.suppress(OSError):
                client.sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                client.sock.close()

    def text(self, text: str, level: int = 2) -> None:
        """Send a text message to every client (a controller's popups and warnings)."""
        self._broadcast(rtde.text_message(text, "ur5-emulator", level))

    # ------------------------------------------------------------------ streaming
    def publish(self, values: dict[str, object], prefix: bytes = b"") -> None:
        """One stream period: a data package to each started client whose recipe is due.
        ``prefix`` (injected garbage) goes before it."""
        self._tick += 1
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            if not client.started:
                continue
            for rid, (recipe, every) in list(client.outputs.items()):
                if self._tick % every:
                    continue
                head = bytes([rid]) if client.protocol >= 2 else b""
                data = prefix + message(rtde.DATA_PACKAGE, head + recipe.pack(values))
                self._send(client, data)

    def _broadcast(self, data: bytes) -> None:
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            self._send(client, data)

    def _send(self, client: _Client, data: bytes) -> None:
        if not client.alive:
            return
        try:
            with client.lock:
                client.sock.sendall(data)
        except OSError:
            client.alive = False

    # ------------------------------------------------------------------ requests
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(0.5)
            client = _Client(sock)
            with self._lock:
                self._clients.append(client)
            log.info("ur5 emulator: RTDE client %s:%d connected", *addr)
            threading.Thread(
                target=self._serve, args=(client,), name="emu-rtde-client", daemon=True
            ).start()

    def _serve(self, client: _Client) -> None:
        framer = RtdeFramer()
        while client.alive and not self._stop.is_set():
            try:
                data = client.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            try:
                for kind, payload in framer.feed(data):
                    reply = self._answer(client, kind, payload)
                    if reply is not None:
                        self._send(client, message(kind, reply))
            except (RtdeError, struct.error, UnicodeError) as exc:
                log.warning("ur5 emulator: RTDE client sent nonsense (%s); closing it", exc)
                break
        client.alive = False
        with self._lock:
            if client in self._clients:
                self._clients.remove(client)
            for name in [n for n, c in self._claimed.items() if c is client]:
                del self._claimed[name]
        with contextlib.suppress(OSError):
            client.sock.close()

    def _answer(self, client: _Client, kind: int, payload: bytes) -> bytes | None:
        if kind == rtde.REQUEST_PROTOCOL_VERSION:
            (wanted,) = struct.unpack(">H", payload[:2])
            ok = wanted in (1, 2)
            if ok:
                client.protocol = wanted
            return bytes([ok])
        if kind == rtde.GET_URCONTROL_VERSION:
            major, minor, bugfix, build = (*self.version, 0, 0, 0)[:4]
            return struct.pack(">IIII", major, minor, bugfix, build)
        if kind == rtde.SETUP_OUTPUTS:
            return self._setup_outputs(client, payload)
        if kind == rtde.SETUP_INPUTS:
            return self._setup_inputs(client, payload)
        if kind == rtde.START:
            client.started = bool(client.outputs) or bool(client.inputs)
            return bytes([client.started])
        if kind == rtde.PAUSE:
            client.started = False
            return bytes([1])
        if kind == rtde.TEXT_MESSAGE:
            self.texts.append(payload.decode("utf-8", "replace"))
            return None
        if kind == rtde.DATA_PACKAGE:  # input values: taken, and ignored by this arm
            return None
        raise RtdeError(f"unexpected RTDE message type {kind}")

    def _setup_outputs(self, client: _Client, payload: bytes) -> bytes:
        frequency = self.rate_hz
        if client.protocol >= 2:
            (frequency,) = struct.unpack(">d", payload[:8])
            payload = payload[8:]
        names = rtde.split_names(payload)
        types = [OUTPUTS.get(n, "NOT_FOUND") for n in names]
        ok = bool(names) and "NOT_FOUND" not in types and 0 < frequency <= self.rate_hz
        rid = 0
        if ok:
            rid = len(client.outputs) + 1
            every = max(1, round(self.rate_hz / frequency))
            client.outputs[rid] = (Recipe(rid, tuple(names), tuple(types)), every)
        text = ",".join(types).encode()
        return (bytes([rid]) + text) if client.protocol >= 2 else text

    def _setup_inputs(self, client: _Client, payload: bytes) -> bytes:
        names = rtde.split_names(payload)
        with self._lock:
            types = [
                "IN_USE"
                if self._claimed.get(n, client) is not client
                else INPUTS.get(n, "NOT_FOUND")
                for n in names
            ]
            ok = bool(names) and not {"IN_USE", "NOT_FOUND"} & set(types)
            rid = 0
            if ok:
                rid = 100 + len(client.inputs) + 1
                client.inputs[rid] = Recipe(rid, tuple(names), tuple(types))
                for n in names:
                    self._claimed[n] = client
        text = ",".join(types).encode()
        return (bytes([rid]) + text) if client.protocol >= 2 else text
