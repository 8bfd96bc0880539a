"""What each kind of ppor process exposes, measured from the kernel and from zenoh's
behaviour, not from our config: run inside a private network namespace (``unshare -rn``,
see test_security.py), where the default port 7447 is ours and only ``lo`` exists.

For every way the CLI opens a session with no config file (``ppor hub``; ``ppor status``
and the replay server, learner and actor bus, which open alike; ``ppor run``'s router;
``ppor replay --listen``): the TCP sockets it listens on and its UDP sockets (multicast
scouting is UDP, and nothing else of ours is), and, for the hubs, whether two peers that
join it get linked to each other (what gossip does). The same measures of zenoh's own
default session, and of a router with gossip on, show that the probe sees both. Prints one
JSON line: ``{kind: {"tcp_listen": [...], "udp": [...], "gossip_links": bool}}``.
"""

from __future__ import annotations

import fcntl
import json
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import zenoh
from security_support import process_sockets

from ppor.protocol.node import open_transport
from ppor.protocol.transport import DEFAULT_ENDPOINT, ZenohTransport, make_config
from ppor.service.run import Service, ServicePlan

SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1
PEER_PORT = 7448  # where the first gossip probe listens
GOSSIP_WAIT_S = 3.0  # linked in ~0.1 s when gossip is on


def loopback_up() -> None:
    """A new network namespace starts with `lo` down."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        req = struct.pack("16sH14x", b"lo", 0)
        flags = struct.unpack("16sH14x", fcntl.ioctl(s, SIOCGIFFLAGS, req))[1]
        fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sH14x", b"lo", flags | IFF_UP))


def own_sockets(before: dict[str, list[str]]) -> dict[str, list[str]]:
    """This process's sockets that were not there in `before`."""
    now = process_sockets()
    return {k: sorted(set(v) - set(before[k])) for k, v in now.items()}


def gossip_links(hub: str = DEFAULT_ENDPOINT) -> bool:
    """Whether two gossiping peers that both connect to `hub` end up linked to each other
    (the hub told one about the other), within GOSSIP_WAIT_S."""

    def peer(listen: list[str]) -> zenoh.Session:
        cfg = zenoh.Config()  # zenoh's defaults (gossip on) except multicast and endpoints
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
        cfg.insert_json5("connect/endpoints", json.dumps([hub]))
        return zenoh.open(cfg)

    first = peer([f"tcp/127.0.0.1:{PEER_PORT}"])
    time.sleep(0.3)
    second = peer([])
    try:
        deadline = time.monotonic() + GOSSIP_WAIT_S
        while time.monotonic() < deadline:
            if str(first.zid()) in {str(z) for z in second.info.peers_zid()}:
                return True
            time.sleep(0.05)
        return False
    finally:
        second.close()
        first.close()


def measure(open_session, *, hub: bool) -> dict[str, object]:
    before = process_sockets()
    t = open_session()
    try:
        time.sleep(0.3)
        found: dict[str, object] = dict(own_sockets(before))
        if hub:
            found["gossip_links"] = gossip_links()
    finally:
        t.close()
    return found


def main(tmp: Path) -> None:
    loopback_up()
    report: dict[str, dict[str, object]] = {}

    # controls: what the probe sees when something is exposed
    report["control: zenoh default"] = measure(lambda: zenoh.open(zenoh.Config()), hub=False)

    def gossiping_router() -> ZenohTransport:
        cfg = make_config(mode="router")
        cfg.insert_json5("scouting/gossip/enabled", "true")
        return ZenohTransport(zenoh.open(cfg))

    report["control: router with gossip"] = measure(gossiping_router, hub=True)

    # `ppor hub`, a real process, and `ppor status`, a real client of it (started together:
    # the client waits for the hub)
    cli = [sys.executable, "-m", "ppor.cli"]
    hub = subprocess.Popen([*cli, "hub"], stdout=subprocess.PIPE, text=True)
    status = subprocess.Popen([*cli, "status", "--once", "8"], stdout=subprocess.DEVNULL)
    try:
        line = hub.stdout.readline() if hub.stdout else ""
        assert "ppor hub up" in line, line
        found: dict[str, object] = dict(process_sockets(hub.pid))
        found["gossip_links"] = gossip_links()
        report["ppor hub"] = found
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and status.poll() is None:
            if process_sockets(status.pid)["tcp_peers"]:  # its session is open
                break
            time.sleep(0.2)
        time.sleep(0.3)
        report["ppor status"] = process_sockets(status.pid)
        # the replay server, the learner and the actor's bus open their session like this
        report["client (replay, learner, actor)"] = measure(
            lambda: open_transport(None, None, None, retry_s=10.0), hub=False
        )
    finally:
        status.terminate()
        status.wait(timeout=30)
        hub.send_signal(signal.SIGINT)
        hub.wait(timeout=30)

    # `ppor run`'s router, as the service opens it
    svc_holder: list[Service] = []

    def service_router():
        svc_holder.append(Service(ServicePlan(out=tmp / "run"), batch_size=2000, start=False))
        return svc_holder[0].hub

    report["ppor run router"] = measure(service_router, hub=True)
    # `ppor replay --listen tcp/127.0.0.1:7447`: the older peer hub
    report["peer hub (--listen)"] = measure(
        lambda: open_transport([DEFAULT_ENDPOINT], None, None, retry_s=0.0), hub=True
    )
    print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
