"""What every service process shares: opening its Zenoh session, liveliness, periodic Stats.

The service is a star: one hub session listens, every other process connects to it in
client mode. The hub is a Zenoh router (``ppor hub``, or ``ppor run``'s parent), which
relays between its clients so that any of them can start, stop and restart in any order;
a process given ``--listen`` instead is a peer hub (the older set-up, still accepted).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

from ppor.errors import PporError
from ppor.protocol import keys
from ppor.protocol.messages import Encoder, Message, Stats
from ppor.protocol.transport import DEFAULT_ENDPOINT, Transport, TransportError, ZenohTransport

log = logging.getLogger("ppor.service")


def open_transport(
    listen: Sequence[str] | None,
    connect: Sequence[str] | None,
    config_file: str | None,
    retry_s: float | None = 30.0,
    *,
    every_s: float = 0.5,
    stop: threading.Event | None = None,
    what: str = "process",
    router: bool = False,
) -> Transport:
    """A client of the hub (default tcp/127.0.0.1:7447), or the hub itself with ``listen``.

    While the hub is not up, a client retries every ``every_s`` for at most ``retry_s``
    seconds (None: until ``stop`` is set). A config file zenoh refuses fails at once.
    ``router`` opens the hub itself in router mode (default listen: tcp/127.0.0.1:7447),
    with a config file too, whose other settings stay as written (scouting it leaves unset
    is off, see `make_config`).
    """
    listen = list(listen or [])
    connect = list(connect or [])
    mode: str | None
    if router:
        mode = "router"
        lst = listen or (None if config_file else [DEFAULT_ENDPOINT])
        con = connect or (None if config_file else [])
    elif config_file:
        mode, lst, con = None, listen or None, connect or None
    elif listen:
        mode, lst, con = "peer", listen, connect
    else:
        mode, lst, con = "client", [], connect or [DEFAULT_ENDPOINT]
    deadline = None if retry_s is None else time.monotonic() + retry_s
    first = True
    while True:
        try:
            return ZenohTransport.open(lst, con, config_file, mode=mode)
        except TransportError as exc:
            if "bad zenoh config" in str(exc):
                raise PporError(str(exc)) from None
            if "listener" in str(exc).lower():
                # Our own endpoint cannot be bound (or its TLS set-up fails): waiting will
                # not help.
                if "in use" in str(exc):
                    why = "address in use (another ppor or zenoh process on that port?)"
                else:
                    why = str(exc).split(" at ")[0].removeprefix("cannot open zenoh session: ")
                raise PporError(
                    f"{what}: cannot listen on {', '.join(lst or ['the config file endpoints'])}:"
                    f" {why}"
                ) from None
            hub = con or f"the endpoints of {config_file}"
            if deadline is not None and time.monotonic() > deadline:
                raise PporError(f"{what}: cannot reach the zenoh hub at {hub}: {exc}") from None
            if first:
                # zenoh tells no refused certificate or password from a hub not up yet
                maybe = " (or it refuses our certificate, user or password)"
                hint = maybe if "refused this config" in str(exc) else ""
                log.info("%s: waiting for the zenoh hub at %s%s ...", what, hub, hint)
                first = False
            if stop is not None:
                if stop.wait(every_s):
                    raise PporError(f"{what}: stopped before the zenoh hub was reachable") from None
            else:
                time.sleep(every_s)


class Node:
    """One process on the bus: its encoder, liveliness token and a 1 Hz Stats thread."""

    def __init__(
        self,
        transport: Transport,
        run: str,
        role: str,
        process_id: str,
        stats_fn: Callable[[], tuple[int, dict]],
        period_s: float = 1.0,
        on_thread_start: Callable[[], object] | None = None,
    ) -> None:
        keys.check_id(process_id, "process id")
        self.transport = transport
        self.run = run
        self.role = role
        self.process_id = process_id
        self.encoder = Encoder(run, f"{role}/{process_id}")
        self._stats_fn = stats_fn
        self._period = period_s
        self._on_thread_start = on_thread_start
        self._stop = threading.Event()
        self._token = transport.declare_token(keys.alive(run, role, process_id))
        self._thread = threading.Thread(target=self._loop, name=f"{role}-stats", daemon=True)
        self._thread.start()

    def publish(self, key: str, msg: Message, block: bool = False) -> None:
        self.transport.publish(key, self.encoder.encode(msg), block=block)

    def publish_stats(self) -> None:
        """Publish one Stats now; a failure is logged, never raised (stats are best effort)."""
        if self.transport.closed:
            return
        try:
            version, values = self._stats_fn()
            flat = {k: v for k, v in values.items() if isinstance(v, (bool, int, float, str))}
            flat = {k: v for k, v in flat.items() if not (isinstance(v, float) and v != v)}
            msg = Stats(
                role=self.role, process_id=self.process_id, weights_version=version, values=flat
            )
            self.publish(keys.stats(self.run, self.role, self.process_id), msg)
        except Exception as exc:  # stats must never take the process down
            log.warning("%s stats not published: %s", self.role, exc)

    def _loop(self) -> None:
        if self._on_thread_start is not None:
            self._on_thread_start()
        while not self._stop.wait(self._period):
            self.publish_stats()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._token.close()
