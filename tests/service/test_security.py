"""Security promises, checked on real sockets, real zenoh sessions and real ppor processes:

- nothing listens beyond loopback and nothing scouts unless a config file says so.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

PROBE = Path(__file__).with_name("exposure_probe.py")


def _netns_ok() -> bool:
    try:
        return subprocess.run(["unshare", "-rn", "true"], timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.skipif(not _netns_ok(), reason="needs a private network namespace (unshare -rn)")
def test_every_process_kind_listens_on_loopback_only_and_never_scouts(tmp_path: Path) -> None:
    """In a network namespace of its own (so the default port 7447 is free), each way the CLI
    opens a session without a config file, measured from the kernel's socket tables and from
    zenoh's gossip behaviour (see exposure_probe.py)."""
    done = subprocess.run(
        ["unshare", "-rn", sys.executable, str(PROBE), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=PROBE.parent,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])

    # the probe sees exposure where there is some: zenoh's own default listens on every
    # interface and scouts by multicast, and a gossiping hub links the peers that join it
    default = report.pop("control: zenoh default")
    assert any(a.startswith(("[::]", "0.0.0.0")) for a in default["tcp_listen"]), default
    assert "224.0.0.224:7446" in default["udp"], default
    assert report.pop("control: router with gossip")["gossip_links"] is True

    hubs = ["ppor hub", "ppor run router", "peer hub (--listen)"]
    clients = ["ppor status", "client (replay, learner, actor)"]
    assert sorted(report) == sorted(hubs + clients), report
    for kind in hubs:
        assert report[kind]["tcp_listen"] == ["127.0.0.1:7447"], (kind, report[kind])
        assert report[kind]["udp"] == [], (kind, report[kind])  # no scouting socket
        assert report[kind]["gossip_links"] is False, (kind, report[kind])
    for kind in clients:
        assert report[kind] == {"tcp_listen": [], "tcp_peers": ["127.0.0.1:7447"], "udp": []}, (
            kind,
            report[kind],
        )
