"""The UR dashboard server protocol (port 29999): a client, the unlock policy, and a server.

The communicator's client unlocks protective stops. SenseAct's policy is kept: wait 2 s
after the stop, and give up once more than 10 stops happened within 600 s, because a robot
that keeps stopping needs a person. The server half is what the emulator answers with.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from collections import deque
from collections.abc import Callable

from ppor.errors import PporError

__all__ = [
    "WELCOME",
    "DashboardClient",
    "DashboardError",
    "DashboardServer",
    "ProtectiveStopPolicy",
]

log = logging.getLogger(__name__)

WELCOME = "Connected: Universal Robots Dashboard Server"


class DashboardError(PporError):
    """The dashboard server could not be reached or did not answer."""


class ProtectiveStopPolicy:
    """When to unlock a protective stop: ``unlock_delay_s`` after it, at most ``max_stops``
    times within a sliding ``window_s``."""

    def __init__(
        self, unlock_delay_s: float = 2.0, max_stops: int = 10, window_s: float = 600.0
    ) -> None:
        self.unlock_delay_s = unlock_delay_s
        self.max_stops = max_stops
        self.window_s = window_s
        self._stops: deque[float] = deque()

    def record_stop(self, now: float) -> bool:
        """Count a stop at ``now`` (monotonic s); False means give up, a human must look."""
        self._stops.append(now)
        while self._stops and now - self._stops[0] > self.window_s:
            self._stops.popleft()
        return len(self._stops) <= self.max_stops

    @property
    def recent_stops(self) -> int:
        return len(self._stops)


class DashboardClient:
    """A line-based dashboard connection, reconnecting once per command if it dropped."""

    def __init__(self, host: str, port: int = 29999, timeout: float = 2.0) -> None:
        self.host = host
        self.port = port
        self.timeout = timeout
        self._sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()

    def _connect(self) -> None:
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError as exc:
            raise DashboardError(
                f"cannot reach the dashboard server at {self.host}:{self.port}: {exc}"
            ) from exc
        sock.settimeout(self.timeout)
        self._sock = sock
        self._buf = b""
        self._readline()  # the welcome banner

    def _readline(self) -> str:
        assert self._sock is not None
        while b"\n" not in self._buf:
            chunk = self._sock.recv(4096)
            if not chunk:
                raise OSError("dashboard server closed the connection")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode("utf-8", "replace").strip()

    def command(self, text: str) -> str:
        """Send one dashboard command and return its one-line reply."""
        with self._lock:
            for attempt in (0, 1):
                try:
                    if self._sock is None:
                        self._connect()
                    assert self._sock is not None
                    self._sock.sendall(text.strip().encode() + b"\n")
                    return self._readline()
                except OSError as exc:
                    self._close_locked()
                    if attempt == 1:
                        raise DashboardError(f"dashboard command {text!r} failed: {exc}") from exc
            raise AssertionError("unreachable")

    def unlock_protective_stop(self) -> str:
        """Release a protective stop (the arm must be at rest)."""
        return self.command("unlock protective stop")

    def close_safety_popup(self) -> str:
        return self.command("close safety popup")

    def polyscope_version(self) -> str:
        """The controller's software, as the dashboard prints it ("URSoftware 3.15.7...")."""
        return self.command("PolyscopeVersion")

    def robotmode(self) -> str:
        return self.command("robotmode")

    def safetymode(self) -> str:
        return self.command("safetymode")

    def _close_locked(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        self._sock = None

    def close(self) -> None:
        with self._lock:
            self._close_locked()


class DashboardServer:
    """A threaded line server: each received line goes to ``handler``; its reply goes back."""

    def __init__(
        self, handler: Callable[[str], str], host: str = "127.0.0.1", port: int = 29999
    ) -> None:
        self._handler = handler
        self._listener = socket.create_server((host, port), reuse_port=False)
        self._listener.settimeout(0.2)
        self.host = host
        self.port: int = self._listener.getsockname()[1]
        self._stop = threading.Event()
        self._clients: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._serve, name="dashboard-server", daemon=True)

    def start(self) -> DashboardServer:
        self._thread.start()
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            with self._lock:
                self._clients.add(conn)
            threading.Thread(
                target=self._client, args=(conn,), name="dashboard-client", daemon=True
            ).start()

    def _client(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(None)
            conn.sendall(WELCOME.encode() + b"\n")
            buf = b""
            while not self._stop.is_set():
                chunk = conn.recv(4096)
                if not chunk:
                    break
                buf += chunk
                while b"\n" in buf:
                    line, _, buf = buf.partition(b"\n")
                    text = line.decode("utf-8", "replace").strip()
                    if not text:
                        continue
                    try:
                        reply = self._handler(text)
                    except Exception as exc:  # a handler bug must not kill the server
                        log.exception("dashboard handler failed on %r", text)
                        reply = f"error: {exc}"
                    conn.sendall(reply.encode() + b"\n")
        except OSError:
            pass
        finally:
            with self._lock:
                self._clients.discard(conn)
            with contextlib.suppress(OSError):
                conn.close()

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self._listener.close()
        with self._lock:
            clients = list(self._clients)
        for conn in clients:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                conn.close()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
