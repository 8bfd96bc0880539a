"""``ppor bench partition``: cut the actor off its hub for a while, heal, and watch.

Contract: the actor of a UR5-sim run (realtime clock, ``--audit``) reaches the hub through
``TcpCut``, a TCP forwarder on loopback; a cut closes every connection through it and
refuses new ones, as a pulled cable or a blocked port does, and a heal lets them through
again. For each ``--cuts`` duration it reports, from the processes themselves:

- the steps the actor made over the cut (its first Stats after the heal against its last
  before) against the steps its rate predicts: the loop keeps acting with its last weights;
- how long ``ppor status`` (a board on the hub) showed the actor DEAD, against the cut;
- after the heal: the seconds until its Stats, its weights (a newer version acted) and its
  rollouts (unacknowledged back to 0) came back;
- the actor's overruns and held time over the cut (the design holds the loop only for a
  full outbox, 4096 chunks: hours at 25 Hz);

and at the end, the audit of ``bench chaos`` over the whole run: acknowledged rows lost,
rows stored twice.
"""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import typer

from ppor.bench.chaos import HELD, audit_rows, delta
from ppor.bench.common import report
from ppor.errors import PporError
from ppor.protocol import keys
from ppor.protocol.messages import Receiver, Stats
from ppor.protocol.transport import free_port


class TcpCut:
    """A loopback TCP forwarder to ``target_port`` that can be cut and healed."""

    def __init__(self, target_port: int) -> None:
        self.target = target_port
        self._ls = socket.socket()
        self._ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._ls.bind(("127.0.0.1", 0))
        self._ls.listen(16)
        self.port = self._ls.getsockname()[1]
        self._cut = False
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, name="tcp-cut", daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self._ls.accept()
            except OSError:
                return
            if self._cut:
                c.close()
                continue
            try:
                u = socket.create_connection(("127.0.0.1", self.target), timeout=2.0)
            except OSError:
                c.close()
                continue
            with self._lock:
                self._socks += [c, u]
            for a, b in ((c, u), (u, c)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(a: socket.socket, b: socket.socket) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        for s in (a, b):
            try:
                s.close()
            except OSError:
                pass

    def cut(self) -> None:
        """Drop every connection and refuse new ones."""
        self._cut = True
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
                s.close()
            except OSError:
                pass

    def heal(self) -> None:
        self._cut = False

    def close(self) -> None:
        self.cut()
        self._ls.close()


def command(
    cuts: str = typer.Option("5,30,120", help="comma list of partition lengths, seconds"),
    out: Path | None = typer.Option(None, help="run folder (default: a temporary one)"),
    json_out: bool = typer.Option(False, "--json", help="one JSON line"),
) -> None:
    """Partition the actor from the hub for each length, heal, and report what it cost."""
    try:
        lengths = [float(x) for x in cuts.split(",") if x.strip()]
    except ValueError:
        raise PporError(f"--cuts takes seconds like 5,30,120, not {cuts!r}") from None
    if not lengths or min(lengths) <= 0:
        raise PporError(f"--cuts takes positive seconds like 5,30,120, not {cuts!r}")
    payload = run_partitions(lengths, out)
    rows = [(k, str(v)) for k, v in payload.items() if k not in ("bench", "cuts")]
    rows += [
        (f"cut {c['cut_s']:.0f} s", str({k: v for k, v in c.items()})) for c in payload["cuts"]
    ]
    report("partition", rows, payload, json_out)


def steps_per_s(stats: list[tuple[float, dict[str, Any]]], span_s: float = 20.0) -> float:
    """The actor's rate over its last ``span_s`` of Stats (episodes and resets included)."""
    recent = [(t, v) for t, v in stats if t >= stats[-1][0] - span_s] if stats else []
    if len(recent) < 2:
        return float("nan")
    (t0, a), (t1, b) = recent[0], recent[-1]
    return float(b.get("steps", 0) - a.get("steps", 0)) / max(t1 - t0, 1e-9)


def run_partitions(lengths: list[float], out: Path | None) -> dict[str, Any]:
    from ppor.service.run import Service, ServicePlan
    from ppor.service.status import DEAD, attach

    folder = out or Path(tempfile.mkdtemp(prefix="ppor-bench-partition-"))
    port = free_port()
    proxy = TcpCut(port)
    plan = ServicePlan(
        env="ur5-sim", variant="replay", steps=10**9, clock="realtime", out=folder, port=port,
        batch_size=100, actor_connect=proxy.endpoint, extra_actor=["--audit"],
        extra_learner=["--epochs", "2", "--off-epochs", "2", "--minibatch-size", "50"],
    )  # fmt: skip
    stats: list[tuple[float, dict[str, Any]]] = []
    rx = Receiver(Stats, run=plan.run)

    def on_stats(key: str, payload: bytes) -> None:
        got = rx.receive(payload, key)
        if got is not None and got.msg.role == "actor":
            stats.append((time.monotonic(), dict(got.msg.values)))

    def last() -> dict[str, Any]:
        return stats[-1][1] if stats else {}

    def wait(cond, timeout: float) -> float:
        t0 = time.monotonic()
        while not cond():
            if time.monotonic() - t0 > timeout:
                return float("nan")
            time.sleep(0.1)
        return time.monotonic() - t0

    svc = Service(plan, 100)
    board = attach(svc.hub, plan.run)
    sub = svc.hub.subscribe(keys.stats(plan.run), on_stats)
    results = []
    try:
        wait(lambda: (last().get("policy_version") or -1) >= 2 and (last().get("acked") or 0), 180)
        for length in lengths:
            time.sleep(3.0)
            before = last()
            rate = steps_per_s(stats)
            proxy.cut()
            t_cut = time.monotonic()
            dead_s = 0.0
            while time.monotonic() - t_cut < length:
                row = board.snapshot().row("actor", "a0")
                if row is not None and row.state == DEAD:
                    dead_s += 0.1
                time.sleep(0.1)
            n_before = len(stats)
            proxy.heal()
            t_heal = time.monotonic()
            back = wait(lambda n=n_before: len(stats) > n, 60)
            after = last()
            w_back = wait(
                lambda v=after.get("policy_version", 0): (last().get("policy_version") or 0) > v, 60
            )
            rows_back = wait(lambda: last().get("unacked") == 0, 60)
            during = float(after.get("steps", 0) - before.get("steps", 0))
            gap = t_heal + back - t_cut + 1.0  # the actor's Stats cover up to ~1 s more
            results.append({
                "cut_s": length,
                "actor_steps_over_cut": during,
                "actor_steps_expected": round(gap * rate),
                "actor_overruns_over_cut": delta(before, after, ("overruns",)),
                "actor_held_s_over_cut": delta(before, after, HELD),
                "status_dead_s": round(dead_s, 1),
                "stats_back_after_s": back,
                "weights_back_after_s": w_back,
                "rollouts_delivered_after_s": rows_back,
                "unacked_at_heal": after.get("unacked"),
                # chunks made in the cut cannot be acked, so they are resent: the actor kept them
                "actor_resent_over_cut": delta(before, after, ("resent",)),
            })  # fmt: skip
    finally:
        sub.close()
        for d in board.declarations:
            d.close()
        codes = svc.stop_all()
        proxy.close()
    rows = audit_rows(folder, plan.run)
    return {
        "bench": "partition",
        "acked_rows_lost": rows["acked_rows_lost"],
        "rows_stored_twice": rows["rows_stored_twice"],
        "rows_acked": rows["rows_acked"],
        "rows_never_acked_lost": rows["rows_never_acked_lost"],
        "exit_codes_at_stop": codes,
        "folder": str(folder),
        "cuts": results,
    }
