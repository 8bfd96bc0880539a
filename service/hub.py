"""``ppor hub``: the Zenoh router of a run, which every other process joins as a client.

Contract: the hub is Zenoh's own router (a session in ``router`` mode), not a relay of
ours. It forwards puts, queries and liveliness between its clients, so the replay server,
the learner, ``ppor status`` and any number of actors start, stop and restart in any
order: a client waits for the router, and one that lost it reconnects by itself. The hub
holds no state of the run; restarting it costs the clients a reconnect, not data (actors
resend unacknowledged chunks).

Without ``--zenoh-config`` it listens on ``tcp/127.0.0.1:7447`` (or the ``--listen``
endpoints) with multicast and gossip scouting off. With a file, the file is used as
written except the mode, which is always ``router``, ``listen.endpoints``, which
``--listen`` replaces, and scouting the file leaves unset, which is off. A router that
would listen on zenoh's default (every interface), ``0.0.0.0`` or ``[::]`` is refused. It
runs until SIGINT or SIGTERM and exits 0.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Sequence

from ppor.protocol.node import open_transport
from ppor.protocol.transport import DEFAULT_ENDPOINT, Transport, listen_endpoints, make_config


def open_hub(listen: Sequence[str], config_file: str | None) -> Transport:
    """The router session; PporError (one line) if a port is busy or the config is bad."""
    return open_transport(listen, None, config_file, retry_s=0.0, what="hub", router=True)


def hub_endpoints(listen: Sequence[str], config_file: str | None) -> list[str]:
    """The endpoints the router listens on: ``--listen``, else the file's, else loopback."""
    if listen:
        return list(listen)
    if config_file:
        return listen_endpoints(make_config(None, None, config_file, mode="router"))
    return [DEFAULT_ENDPOINT]


def run_hub(
    listen: Sequence[str], config_file: str | None, stop: threading.Event | None = None
) -> int:
    """Open the router, say so in one line, serve until ``stop`` or SIGINT/SIGTERM."""
    stop = stop or threading.Event()
    hub = open_hub(listen, config_file)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, frame: stop.set())  # noqa: ARG005
    try:
        eps = ", ".join(hub_endpoints(listen, config_file))
        print(f"ppor hub up: zenoh router listening on {eps}; Ctrl-C stops it", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        hub.close()
    return 0
