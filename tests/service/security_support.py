"""Helpers of the security tests: a process's sockets as the kernel lists them, throwaway
certificates from ``config/make-tls-certs.sh``, and the TLS example configs filled in."""

from __future__ import annotations

import ipaddress
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from ppor.protocol import keys
from ppor.protocol.messages import Receiver, Stats
from ppor.protocol.transport import Transport

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "config"
TLS_ROUTER = CONFIG / "zenoh-tls-router.json5"
TLS_CLIENT = CONFIG / "zenoh-tls-client.json5"
CERTS_SCRIPT = CONFIG / "make-tls-certs.sh"
PLACEHOLDER_DIR = "/etc/ppor/zenoh/"
PLACEHOLDER_PASSWORD = "CHANGE-ME"

TCP_LISTEN, TCP_ESTABLISHED = "0A", "01"


def _address(hex_addr: str) -> str:
    """`0100007F:1D17` (or the IPv6 form) of /proc/net/tcp* as `127.0.0.1:7447`."""
    host, port = hex_addr.split(":")
    raw = bytes.fromhex(host)
    # the kernel prints each 32-bit word in host (little-endian) order
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    ip = ipaddress.ip_address(words)
    return f"[{ip}]:{int(port, 16)}" if ip.version == 6 else f"{ip}:{int(port, 16)}"


def process_sockets(pid: int | str = "self") -> dict[str, list[str]]:
    """What `pid` has open, from /proc (read in the caller's network namespace, which must
    be the process's): the TCP addresses it listens on, the remote ends of its established
    TCP connections, and every UDP socket's local address."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out: dict[str, list[str]] = {"tcp_listen": [], "tcp_peers": [], "udp": []}
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            cols = line.split()
            if cols[9] not in inodes:
                continue
            if table.startswith("udp"):
                out["udp"].append(_address(cols[1]))
            elif cols[3] == TCP_LISTEN:
                out["tcp_listen"].append(_address(cols[1]))
            elif cols[3] == TCP_ESTABLISHED:
                out["tcp_peers"].append(_address(cols[2]))
    return {k: sorted(v) for k, v in out.items()}


def make_certs(folder: Path, *addresses: str) -> str:
    """CA, hub and client certificates and users.txt in `folder`, made by the script the
    docs tell users to run; the password it chose."""
    subprocess.run(
        ["sh", str(CERTS_SCRIPT), str(folder), *addresses],
        check=True,
        capture_output=True,
        timeout=60,
    )
    user, password = (folder / "users.txt").read_text().strip().split(":", 1)
    assert user == "ppor"
    return password


def filled_in(example: Path, out: Path, certs: Path, password: str) -> Path:
    """`example` with its placeholder folder and password replaced, written to `out`."""
    text = example.read_text()
    assert PLACEHOLDER_DIR in text, example
    text = text.replace(PLACEHOLDER_DIR, f"{certs}/").replace(PLACEHOLDER_PASSWORD, password)
    out.write_text(text)
    return out


def write_config(path: Path, **sections: object) -> Path:
    """A zenoh config file from JSON sections (json is json5), scouting always off."""
    cfg = {"scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    cfg.update(sections)
    path.write_text(json.dumps(cfg, indent=1))
    return path


class Procs:
    """Real ``ppor`` processes of one test, each logging to ``logs/<name>.out``."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        with open(self.logs / f"{name}.out", "wb") as out:
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", "ppor.cli", *args],
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=self.env,
            )
        return self.procs[name]

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.out"
        return path.read_text(errors="replace") if path.exists() else ""

    def tails(self) -> str:
        return "\n".join(f"--- {n}\n{self.log(n)[-1500:]}" for n in self.procs)

    def wait_line(self, name: str, text: str, timeout: float) -> None:
        """Until `name`'s log shows `text`; AssertionError (with the logs) if it exits first."""
        deadline = time.monotonic() + timeout
        while text not in self.log(name):
            if self.procs[name].poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"{name} never said {text!r}\n{self.tails()}")
            time.sleep(0.1)

    def wait_exit(self, name: str, timeout: float) -> int:
        try:
            return self.procs[name].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} did not exit in {timeout} s\n{self.tails()}") from None

    def stop(self, name: str, timeout: float = 30.0) -> int:
        """SIGINT (a clean stop) and its exit status."""
        self.procs[name].send_signal(signal.SIGINT)
        return self.wait_exit(name, timeout)

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)


class RunWatch:
    """A session's view of one run: each process's newest Stats (and when it came), the
    weights published, and the acks to one actor id."""

    def __init__(self, transport: Transport, run: str, acks_for: str = "intruder") -> None:
        self.run = run
        self.stats: dict[tuple[str, str], tuple[float, dict]] = {}
        self.weights: list[bytes] = []
        self.acks: list[float] = []
        self._rx = Receiver(Stats, run=run)
        self._decls = [
            transport.subscribe(keys.stats(run), self._on_stats),
            transport.subscribe(keys.weights(run), lambda _k, p: self.weights.append(p)),
            transport.subscribe(
                keys.acks(run, acks_for), lambda _k, _p: self.acks.append(time.monotonic())
            ),
        ]

    def _on_stats(self, key: str, payload: bytes) -> None:
        got = self._rx.receive(payload, key)
        if got is not None:
            m = got.msg
            values = {**m.values, "_version": m.weights_version}
            self.stats[(m.role, m.process_id)] = (time.monotonic(), values)

    def value(self, role: str, pid: str, key: str, since: float = 0.0) -> object:
        """A stat of one process, from a Stats that arrived after `since` (else None)."""
        t, values = self.stats.get((role, pid), (0.0, {}))
        return values.get(key) if t > since else None

    def wait(self, cond: Callable[[], object], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}: {self.stats}")
            time.sleep(0.1)

    def close(self) -> None:
        for d in self._decls:
            d.close()
