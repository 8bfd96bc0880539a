"""The two-machine Zenoh configs in `config/`: they keep the house rules, and the three real
processes, each opened with its machine's file (endpoints overridden to loopback), learn.

Learner host: `ppor replay` (the hub, `zenoh-hub.json5`) and `ppor learner`
(`zenoh-learner-host.json5`); robot host: `ppor actor` (`zenoh-robot-host.json5`, here on
the simulated reacher). `docs/two-machines.md` describes the same set-up.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from ppor.learner.checkpoint import load_checkpoint
from ppor.protocol.node import open_transport
from ppor.protocol.transport import free_port, loopback_endpoint
from ppor.service.status import LIVE, attach

CONFIG = Path(__file__).resolve().parents[2] / "config"
HUB = CONFIG / "zenoh-hub.json5"
LEARNER_HOST = CONFIG / "zenoh-learner-host.json5"
ROBOT_HOST = CONFIG / "zenoh-robot-host.json5"
FLEET_ROUTER = CONFIG / "zenoh-fleet-router.json5"
SMALL = ["--batch-size", "400", "--minibatch-size", "50", "--epochs", "2", "--off-epochs", "1"]


def config(path: Path) -> dict:
    cfg = zenoh.Config.from_file(str(path))
    return {k: json.loads(cfg.get_json(k)) for k in ("mode", "listen", "connect", "scouting")}


@pytest.mark.parametrize(
    "path", [HUB, LEARNER_HOST, ROBOT_HOST, FLEET_ROUTER], ids=lambda p: p.stem
)
def test_config_keeps_the_house_rules(path: Path) -> None:
    c = config(path)
    assert c["scouting"]["multicast"]["enabled"] is False
    assert c["scouting"]["gossip"]["enabled"] is False
    endpoints = c["listen"]["endpoints"] + c["connect"]["endpoints"]
    assert endpoints, "explicit endpoints only, never zenoh's defaults"
    for ep in endpoints:
        assert re.fullmatch(r"tcp/\d+\.\d+\.\d+\.\d+:\d+", ep), ep
        assert "0.0.0.0" not in ep, ep
    if path in (HUB, FLEET_ROUTER):
        assert c["mode"] == ("peer" if path == HUB else "router")
        assert c["connect"]["endpoints"] == []
        assert "tcp/127.0.0.1:7447" in c["listen"]["endpoints"]
    else:
        assert c["mode"] == "client" and c["listen"]["endpoints"] == []
        assert len(c["connect"]["endpoints"]) == 1


@pytest.mark.parametrize("hub_file", [HUB, FLEET_ROUTER], ids=lambda p: p.stem)
def test_clients_connect_to_endpoints_the_hub_listens_on(hub_file: Path) -> None:
    hub = config(hub_file)["listen"]["endpoints"]
    assert config(LEARNER_HOST)["connect"]["endpoints"][0] in hub
    assert config(ROBOT_HOST)["connect"]["endpoints"][0] in hub
    assert config(ROBOT_HOST)["connect"]["endpoints"][0] != "tcp/127.0.0.1:7447"


def wait_for(cond: Callable[[], object], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.1)
    return bool(cond())


def learner_rows(run_dir: Path) -> list[dict]:
    """The learner's per-iteration rows (progress.csv; learner.csv in older versions)."""
    for name in ("progress.csv", "learner.csv"):
        if (run_dir / name).exists():
            with open(run_dir / name) as fh:
                return list(csv.DictReader(fh))
    return []


def test_three_processes_learn_with_the_config_files(tmp_path: Path) -> None:
    run = f"two-{uuid.uuid4().hex[:8]}"
    run_dir = tmp_path / "run"
    logs = tmp_path / "logs"
    logs.mkdir()
    ep = loopback_endpoint(free_port())
    bus = ["--run", run, "--run-dir", str(run_dir)]
    cmds = {
        "replay": ["replay", "--zenoh-config", str(HUB), "--listen", ep, *bus,
                   "--batch-size", "400", "--no-fsync"],
        "learner": ["learner", "--zenoh-config", str(LEARNER_HOST), "--connect", ep, *bus,
                    *SMALL, "--steps", "800"],
        "actor": ["actor", "--robot", "sim", "--env", "ur5-sim", "--clock", "fast",
                  "--zenoh-config", str(ROBOT_HOST), "--connect", ep, *bus, "--actor-id", "a0"],
    }  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    procs: dict[str, subprocess.Popen] = {}
    board_t = None

    def logs_tail() -> str:
        return "\n".join(f"--- {r}\n" + (logs / f"{r}.out").read_text()[-1500:] for r in procs)

    def start(role: str) -> None:
        with open(logs / f"{role}.out", "wb") as out:
            procs[role] = subprocess.Popen(
                [sys.executable, "-m", "ppor.cli", *cmds[role]],
                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
            )  # fmt: skip

    try:
        # The hub first, as the guide says: it also claims the shared run folder (run.json)
        # before the learner does. The clients would wait for the hub in any case.
        start("replay")
        up = wait_for(lambda: "replay server up" in (logs / "replay.out").read_text(), 60)
        assert up and procs["replay"].poll() is None, logs_tail()
        start("learner")
        start("actor")
        # a status board on the learner host's client config (as `ppor status` opens it)
        board_t = open_transport(None, [ep], str(LEARNER_HOST), retry_s=30.0)
        board = attach(board_t, run)

        # learning flows: the learner completes its iterations (800 transitions) and exits
        try:
            procs["learner"].wait(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the learner did not finish\n{logs_tail()}")
        assert procs["learner"].returncode == 0, logs_tail()
        rows = learner_rows(run_dir)
        n = len(rows)
        assert n >= 1 and [int(r["iteration"]) for r in rows] == list(range(1, n + 1)), rows
        steps = [int(r["steps"]) for r in rows]
        assert steps == sorted(steps) and all(s % 400 == 0 for s in steps) and steps[-1] >= 800
        assert load_checkpoint(run_dir / "learner.pt")["iteration"] == n

        # ... and its weights reached the actor over the robot host's config
        def actor_version() -> int:
            row = board.snapshot().row("actor", "a0")
            return -1 if row is None else int(row.values.get("policy_version", -1))

        assert wait_for(lambda: actor_version() >= 2, 30), (actor_version(), logs_tail())
        snap = board.snapshot()
        for role, pid in (("actor", "a0"), ("replay", "replay"), ("learner", "learner")):
            row = snap.row(role, pid)
            assert row is not None and row.age_s is not None, (role, snap)
        assert snap.row("actor", "a0").state == LIVE

        # the server's status row is periodic, so it may still show the first batch only
        def served() -> int:
            row = board.snapshot().row("replay", "replay")
            return 0 if row is None else int(row.values.get("batches", 0))

        assert wait_for(lambda: served() >= 2, 10), (served(), logs_tail())

        # `ppor status` from the robot host's config sees the live processes
        status = subprocess.run(
            [sys.executable, "-m", "ppor.cli", "status", "--zenoh-config", str(ROBOT_HOST),
             "--connect", ep, "--run", run, "--once", "2"],
            capture_output=True, text=True, timeout=60, env={**env, "COLUMNS": "200"},
        )  # fmt: skip
        assert status.returncode == 0, status.stdout + status.stderr
        live = re.search(r"(\d+) live", status.stdout)
        assert live and int(live.group(1)) >= 2, status.stdout
        assert "a0" in status.stdout

        # a clean stop: the actor flushes (every chunk acked), then the replay server closes
        for role in ("actor", "replay"):
            procs[role].send_signal(signal.SIGINT)
            try:
                procs[role].wait(timeout=30)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{role} did not stop on SIGINT\n{logs_tail()}")
            assert procs[role].returncode == 0, logs_tail()
        stats = json.loads((run_dir / "actor-a0.json").read_text())["stats"]
        assert stats["unacked"] == 0 and stats["steps"] >= 800
        assert stats["policy_version"] >= 2
    finally:
        if board_t is not None:
            board_t.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)
