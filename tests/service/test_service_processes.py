"""The three real processes on a loopback Zenoh hub: learning, and surviving crashes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_support import SMALL, StatsWatch, learner_rows, plan

from ppor.errors import PporError
from ppor.learner.checkpoint import load_checkpoint
from ppor.learner.serial import greedy_policy_return, random_policy_return
from ppor.policy.networks import Agent
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.transport import free_port
from ppor.service.run import Service, ServicePlan, resolve_loop_core


def test_three_processes_learn_in_lockstep(tmp_path) -> None:
    """Replay server, learner and actor as processes on FetchReachDense with the default
    replay, where learning shows within a test's budget: the learned policy beats random
    actions clearly."""
    from ppor.learner.families import build_train_config

    batch = build_train_config("fetchreach-dense", "replay", None, None)[2].batch_size
    steps = 12 * batch
    p = ServicePlan(
        env="fetchreach-dense", clock="fast", lockstep=True, steps=steps,
        out=tmp_path / "run", port=free_port(),
    )  # fmt: skip
    svc = Service(p, batch)
    try:
        deadline = time.monotonic() + 400
        while svc.procs["learner"].poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
        assert svc.procs["learner"].returncode == 0, "learner did not finish"
    finally:
        codes = svc.stop_all()
    assert codes == {"actor": 0, "learner": 0, "replay": 0}
    rows = learner_rows(p.out)
    assert [int(r["steps"]) for r in rows] == [batch * (i + 1) for i in range(12)]
    # lockstep: every batch was acted by the final weights of the iteration before it
    assert all(int(r["policy_lag"]) == 0 for r in rows)
    assert all(0.0 < float(r["ess_frac_policy"]) <= 1.0 for r in rows)
    # the service logs like the serial trainer: episodes and returns from the batches,
    # wall time, config.json (env and hyper-parameters) and TensorBoard events
    assert int(rows[-1]["episodes"]) == steps // 50 and float(rows[-1]["mean_return_100"]) < 0
    assert float(rows[-1]["wall_s"]) > float(rows[0]["wall_s"]) > 0
    saved = json.loads((p.out / "config.json").read_text())
    assert saved["env"] == "fetchreach-dense" and saved["config"]["batch_size"] == batch
    assert any((p.out / "tb").iterdir())
    assert json.loads((p.out / "run.json").read_text()) == {"run": p.run}
    agent = Agent(13, 4)
    agent.load_state_dict(load_checkpoint(p.out / "learner.pt")["agent"])
    learned = greedy_policy_return("fetchreach-dense", agent, 20, seed=321)
    random_ret = random_policy_return("fetchreach-dense", 20, seed=321)
    assert learned > random_ret + 3.0, (learned, random_ret)


def test_killed_learner_does_not_stall_the_actor_and_resumes(tmp_path) -> None:
    p = plan(tmp_path, clock="realtime", steps=10**6, batch_size=100, extra_learner=SMALL)
    svc = Service(p, 100)
    watch = StatsWatch(svc)
    try:
        watch.wait(lambda: len(learner_rows(p.out)) >= 1, 90, "a first learner iteration")
        watch.wait(lambda: watch.get("actor", "policy_version", 0) >= 2, 30, "new weights")
        svc.kill("learner")
        time.sleep(1.5)  # weights already in flight land, and a fresh actor report comes in
        version = watch.get("actor", "policy_version")
        steps = watch.get("actor", "steps")
        time.sleep(4.0)
        # the actor kept acting at its period with the weights it had
        assert watch.get("actor", "steps") > steps
        assert watch.get("actor", "policy_version") == version
        assert svc.procs["actor"].poll() is None
        svc.start("learner")  # resumes from learner.pt
        watch.wait(lambda: watch.get("actor", "policy_version", 0) > version, 90, "resumed learner")
        assert watch.get("learner", "iteration") >= 2
    finally:
        watch.close()
        codes = svc.stop_all()
    assert codes["actor"] == 0


def test_killed_replay_server_loses_no_acknowledged_transition(tmp_path) -> None:
    p = plan(tmp_path, clock="fast", steps=10**6, batch_size=500, extra_learner=SMALL)
    svc = Service(p, 500)
    watch = StatsWatch(svc)
    try:
        watch.wait(lambda: (watch.get("replay", "chunks_accepted", 0) or 0) >= 10, 60, "chunks")
        watch.wait(lambda: (watch.get("actor", "acked", 0) or 0) > 0, 30, "acks at the actor")
        svc.kill("replay")
        log_path = p.out / "replay" / "chunks.log"
        stored = ChunkLog(log_path, fsync=False).records
        acked_then = watch.get("actor", "acked", 0)
        assert stored >= acked_then > 0  # every ack was given after its record was on disk
        time.sleep(2.0)
        assert svc.procs["actor"].poll() is None  # the actor goes on, holding unacked chunks
        svc.start("replay")
        watch.wait(
            lambda: (watch.get("replay", "restored_chunks", 0) or 0) >= stored, 60, "restore"
        )
        watch.wait(lambda: watch.get("actor", "unacked", 1) == 0, 60, "resends to be acked")
    finally:
        watch.close()
        codes = svc.stop_all()
    assert codes["actor"] == 0 and codes["replay"] == 0
    log = ChunkLog(p.out / "replay" / "chunks.log", fsync=False)
    final = json.loads((p.out / "actor-a0.json").read_text())["stats"]
    # every chunk the actor made is stored exactly once: resends were deduplicated
    assert final["unacked"] == 0
    assert log.records == final["acked"]


def test_ppor_run_exits_nonzero_and_shows_the_failing_childs_error(tmp_path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "learner.pt").write_bytes(b"not a checkpoint")
    cmd = [
        sys.executable, "-m", "ppor.cli", "run", "--clock", "fast", "--no-status",
        "--steps", "1000", "--out", str(out), "--port", str(free_port()),
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stderr[-2000:]
    text = " ".join(done.stderr.split())
    assert "learner exited with code 2" in text
    assert "cannot read checkpoint" in text and "Traceback" not in done.stderr
    assert json.loads((out / "run.json").read_text()) == {"run": "run"}


def _cores(pid: int) -> set[frozenset[int]]:
    """The distinct core sets of every thread of process `pid`."""
    return set(_thread_cores(pid).values())


def _thread_cores(pid: int) -> dict[str, frozenset[int]]:
    """Each thread of process `pid`, by ``comm:tid`` (the main thread: ``main``)."""
    out = {}
    for t in os.listdir(f"/proc/{pid}/task"):
        tid = int(t)
        with open(f"/proc/{pid}/task/{t}/comm") as fh:
            name = "main" if tid == pid else f"{fh.read().strip()}:{tid}"
        out[name] = frozenset(os.sched_getaffinity(tid))
    return out


@pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs two cores to keep apart",
)
def test_the_loop_core_holds_the_actor_alone(tmp_path) -> None:
    """With a loop core, the actor's loop keeps to it, and every thread of every other
    process of the run (learner, replay server, the actor's bus, the hub's) keeps off it,
    from its first thread on; so do the actor's own helper threads (stats pump, bus log
    forwarder): nothing else's kernel work delays the loop's wake-ups."""
    own = os.sched_getaffinity(0)
    loop = max(own)
    rest = frozenset(own - {loop})
    p = plan(tmp_path, clock="realtime", steps=10**6, batch_size=100, extra_learner=SMALL,
             loop_cpu=loop)  # fmt: skip
    svc = Service(p, 100)
    watch = StatsWatch(svc)
    try:
        watch.wait(lambda: watch.get("actor", "steps", 0) > 0, 90, "the actor acting")
        bus = int(watch.get("actor", "bus_pid"))
        actor = _thread_cores(svc.procs["actor"].pid)
        assert actor["main"] == {loop}  # the loop
        assert set(actor.values()) <= {frozenset({loop}), rest}, actor
        # the stats pump and the bus log forwarder (Python does not name OS threads here)
        assert sum(c == rest for c in actor.values()) >= 2, actor
        for pid in (svc.procs["learner"].pid, svc.procs["replay"].pid, bus):
            assert _cores(pid) == {rest}
        assert frozenset(os.sched_getaffinity(0)) == rest  # the hub's threads start here
    finally:
        watch.close()
        codes = svc.stop_all()
    assert codes == {"actor": 0, "learner": 0, "replay": 0}
    assert os.sched_getaffinity(0) == own


def test_loop_core_choices() -> None:
    cores = sorted(os.sched_getaffinity(0))
    assert resolve_loop_core("auto", "realtime") == (cores[-1] if len(cores) > 1 else None)
    assert resolve_loop_core("auto", "fast") is None  # busy loops: the scheduler's
    assert resolve_loop_core("auto", "realtime", actors=3) is None
    assert resolve_loop_core("off", "realtime") is None
    assert resolve_loop_core(str(cores[0]), "fast") == cores[0]
    for bad in ("moon", "-1", str(os.cpu_count())):
        with pytest.raises(PporError, match="--loop-core"):
            resolve_loop_core(bad, "realtime")


def _loopback_configs(tmp_path, port: int) -> tuple[str, str]:
    """A hub config and a client config of our own (never zenoh's default): loopback only."""
    quiet = '"scouting": {"multicast": {"enabled": false}, "gossip": {"enabled": false}}'
    ep = f'"tcp/127.0.0.1:{port}"'
    hub, client = tmp_path / "hub.json5", tmp_path / "client.json5"
    hub.write_text(f'{{"mode": "router", "listen": {{"endpoints": [{ep}]}}, {quiet}}}')
    client.write_text(f'{{"mode": "client", "connect": {{"endpoints": [{ep}]}}, {quiet}}}')
    return str(hub), str(client)


def test_ppor_run_forwards_every_learner_flag_and_the_zenoh_configs(tmp_path) -> None:
    """The main job is tuned like ``ppor train``: the flags reach the learner (config.json)
    and, where the recompute needs them, the replay server; every process takes the
    zenoh configs (the hub its own), none the default endpoint."""
    out, port = tmp_path / "run", free_port()
    hub_cfg, client_cfg = _loopback_configs(tmp_path, port)
    cmd = [
        sys.executable, "-m", "ppor.cli", "run", "--clock", "fast", "--no-status",
        "--steps", "1000", "--out", str(out), "--port", str(free_port()),
        "--batch-size", "500", "--minibatch-size", "50", "--epochs", "1", "--off-epochs", "1",
        "--off-minibatches", "4", "--lr", "1e-4", "--lam", "0.9", "--no-lambda-decay",
        "--zenoh-config", client_cfg, "--hub-config", hub_cfg,
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"hub=tcp/127.0.0.1:{port}" in done.stderr
    saved = json.loads((out / "config.json").read_text())["config"]
    assert saved["off_minibatches"] == 4 and saved["lr"] == 1e-4 and saved["batch_size"] == 500
    assert saved["recompute"]["lam"] == 0.9 and saved["recompute"]["lambda_decay"] is False
    replay_log = (out / "replay.log").read_text()
    assert "lam=0.9 lambda_decay=False" in replay_log and "batch 500" in replay_log
    assert [int(r["steps"]) for r in learner_rows(out)] == [500, 1000]


def test_child_commands_carry_the_flags_each_process_needs() -> None:
    from ppor.learner.knobs import is_replay_knob, knob_args
    from ppor.service.run import child_commands

    knobs = {"lr": 1e-4, "lam": 0.9, "obs_norm": False, "vf_clip": "off", "ent_coef": None}
    p = ServicePlan(
        out=Path("runs/x"), extra_learner=knob_args(knobs),
        extra_replay=knob_args(knobs, is_replay_knob), zenoh_config="c.json5",
    )  # fmt: skip
    cmds = child_commands(p, 2000)
    learner, replay, actor = (" ".join(cmds[k]) for k in ("learner", "replay", "actor"))
    assert "--lr 0.0001 --lam 0.9 --no-obs-norm --vf-clip off" in learner
    assert "--lam 0.9" in replay and "--lr" not in replay and "--obs-norm" not in replay
    assert "--ent-coef" not in learner
    for cmd in (learner, replay, actor):
        assert "--zenoh-config c.json5" in cmd and "--connect" not in cmd


def test_ppor_run_forwards_the_actors_flags_to_the_actor(tmp_path) -> None:
    """The actor's flags reach every actor of the main job: it stops itself after
    ``--max-steps`` (which ends the run), keeps ``--chunk-max`` rows per chunk in the replay
    log (10 chunks or more for 300 rows), and records them all in its actor-<id>.json,
    beside the ones ppor run set for it."""
    out = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "ppor.cli", "run", "--clock", "fast", "--no-status",
        "--steps", "100000", "--out", str(out), "--port", str(free_port()),
        "--batch-size", "200", "--minibatch-size", "50", "--epochs", "1", "--off-epochs", "1",
        "--max-steps", "300", "--chunk-max", "32", "--rt-priority", "3", "--resend", "0.5",
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    doc = json.loads((out / "actor-a0.json").read_text())
    opts = doc["options"]
    assert (opts["max_steps"], opts["chunk_max"], opts["rt_priority"]) == (300, 32, 3)
    assert opts["resend_s"] == 0.5 and opts["actor_id"] == "a0" and opts["seed"] == 0
    assert doc["stats"]["steps"] == 300
    chunks = ChunkLog(out / "replay" / "chunks.log", fsync=False).records
    assert chunks >= 10  # 300 rows at 32 a chunk (256 would have made a few)


def test_child_commands_give_each_actor_the_flags_and_its_own_settings() -> None:
    from ppor.service.run import child_commands

    p = ServicePlan(out=Path("runs/x"), actors=2, seed=5, actor_flags={"chunk_max": 32})
    cmds = child_commands(p, 2000)
    for i, name in enumerate(("actor-a0", "actor-a1")):
        actor = " ".join(cmds[name])
        assert f"--actor-id a{i} " in actor and f"--seed {5 + i}" in actor
        assert "--chunk-max 32" in actor and "--run-dir runs/x" in actor
    owned = ServicePlan(out=Path("runs/x"), actor_flags={"seed": 3})
    with pytest.raises(PporError, match="sets the actor's seed itself"):
        child_commands(owned, 2000)
