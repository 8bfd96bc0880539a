"""Helpers of the service tests that start real processes (``Service``) on a loopback router."""

from __future__ import annotations

import csv
import time
from pathlib import Path

from ppor.protocol import keys
from ppor.protocol.messages import Receiver, Stats
from ppor.protocol.transport import free_port
from ppor.service.run import Service, ServicePlan

SMALL = ["--epochs", "3", "--off-epochs", "3", "--minibatch-size", "50"]


class StatsWatch:
    """The newest Stats of each role and of each process, as the status console sees them."""

    def __init__(self, svc: Service) -> None:
        self.latest: dict[str, dict] = {}
        self.by_pid: dict[tuple[str, str], dict] = {}
        self._rx = Receiver(Stats, run=svc.plan.run)
        self._sub = svc.hub.subscribe(keys.stats(svc.plan.run), self._on)

    def _on(self, key: str, payload: bytes) -> None:
        got = self._rx.receive(payload, key)
        if got is not None:
            m = got.msg
            values = {**m.values, "_version": m.weights_version}
            self.latest[m.role] = self.by_pid[(m.role, m.process_id)] = values

    def get(self, role: str, key: str, default=None, pid: str | None = None):
        """A stat of the role's last reporter, or of process ``pid``."""
        got = self.latest.get(role, {}) if pid is None else self.by_pid.get((role, pid), {})
        return got.get(key, default)

    def wait(self, cond, timeout: float, what: str) -> None:
        t0 = time.monotonic()
        while not cond():
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"timed out waiting for {what}: {self.latest}")
            time.sleep(0.2)

    def close(self) -> None:
        self._sub.close()


def learner_rows(out: Path) -> list[dict]:
    path = out / "progress.csv"
    if not path.exists():
        return []
    with open(path) as fh:
        return list(csv.DictReader(fh))


def plan(tmp_path: Path, **kw) -> ServicePlan:
    return ServicePlan(env="ur5-sim", out=tmp_path / "run", port=free_port(), **kw)
