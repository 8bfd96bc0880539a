"""The actor and its bus process: either one dying, and where the networking work runs.

This test is the hub, the learner (it publishes weights) and the replay server (it acks).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from test_actor_process import RUN, Hub, Output, start_actor, wait_for

from ppor.policy.networks import Agent
from ppor.policy.weights import agent_to_weights
from ppor.protocol import keys
from ppor.protocol.messages import Control, Encoder
from ppor.service.status import DEAD


def exited(pid: int) -> bool:
    """Whether `pid` is gone (a zombie nobody reaped counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            return fh.read().rpartition(b")")[2].split()[0] in (b"Z", b"X")
    except (FileNotFoundError, ProcessLookupError):
        return True


def bus_pid_of(hub: Hub, timeout: float = 60.0) -> int:
    def known() -> bool:
        hub.poll()
        return hub.last_stats is not None and "bus_pid" in hub.last_stats.values

    assert wait_for(known, timeout), "no stats from the actor"
    assert hub.last_stats is not None
    return int(hub.last_stats.values["bus_pid"])


def test_actor_keeps_stepping_with_its_weights_when_its_bus_is_killed(
    endpoint: str, procs: list[subprocess.Popen[str]], tmp_path: Path
) -> None:
    hub = Hub(endpoint, "k1")
    try:
        served = hub.weights(1, 1)
        hub.t.queryable(keys.weights_latest(RUN), lambda _: served)
        p = start_actor(endpoint, "k1", "--clock", "realtime", "--max-steps", "150",
                        "--chunk-max", "10", "--flush", "1",
                        "--run-dir", str(tmp_path))  # fmt: skip
        procs.append(p)
        output = Output(p)
        pid = bus_pid_of(hub)

        def acting() -> bool:
            hub.poll()
            v = hub.last_stats.values if hub.last_stats is not None else {}
            return v.get("policy_version") == 1 and v.get("steps", 0) >= 10

        assert wait_for(acting, 60), hub.last_stats
        assert hub.last_stats is not None
        steps_then = int(hub.last_stats.values["steps"])
        assert steps_then < 120, "the actor was too far along to show it goes on"
        os.kill(pid, signal.SIGKILL)
        p.wait(timeout=60)
        out = output.text(join=True)
        assert p.returncode == 0, out
        assert "the bus process" in out and "acting on with the weights it has" in out
        stats = json.loads((tmp_path / "actor-k1.json").read_text())["stats"]
        assert stats["steps"] == 150 and stats["policy_version"] == 1  # it went on, with v1
        assert stats["bus"].startswith("died")
    finally:
        hub.close()


def test_the_bus_exits_when_its_actor_dies(
    endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    hub = Hub(endpoint, "k2")
    try:
        served = hub.weights(0, 0)
        hub.t.queryable(keys.weights_latest(RUN), lambda _: served)
        p = start_actor(endpoint, "k2", "--flush", "1")
        procs.append(p)
        pid = bus_pid_of(hub)
        assert hub.board.snapshot().row("actor", "k2").state != DEAD
        p.kill()
        p.wait()
        assert wait_for(lambda: exited(pid), 30), "the bus outlived its actor"
        assert wait_for(lambda: hub.board.snapshot().row("actor", "k2").state == DEAD, 10)
    finally:
        hub.close()


DRIVER = """
import json, logging, sys
from pathlib import Path
import ppor.protocol.messages as messages

logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
decodes = []
real = messages.decode

def counting(payload, *args, **kw):
    got = real(payload, *args, **kw)
    decodes.append(got.env.schema)
    return got

messages.decode = counting  # what every Receiver in this process calls
from ppor.actor.loop_side.process import ActorOptions, ActorProcess

opts = ActorOptions(clock="realtime", run=sys.argv[1], actor_id="d1", connect=[sys.argv[2]],
                    max_steps=int(sys.argv[3]), run_dir=Path(sys.argv[4]), flush_s=2.0)
code = ActorProcess(opts).run()
print("RESULT " + json.dumps({"code": code, "decodes": decodes,
      "zenoh": "zenoh" in sys.modules, "transport": "ppor.protocol.transport" in sys.modules}))
"""


def test_weights_are_decoded_in_the_bus_process_not_the_loops(
    endpoint: str, procs: list[subprocess.Popen[str]], tmp_path: Path
) -> None:
    """A 400 KB weights message is decoded and validated while the loop runs: in the bus.

    Asserted on facts that no load can change (no timing): the loop's process decoded
    nothing (every decode of the protocol, counted there) and has no Zenoh at all, so it
    cannot have received a message; and it acted with the big weights, which the bus
    decoded (its count) and handed over through shared memory.
    """
    hub = Hub(endpoint, "d1")
    try:
        torch.manual_seed(0)
        agent = Agent(8, 2, (224, 224))
        big = [hub.learner.encode(agent_to_weights(agent, v, iteration=v)) for v in range(30)]
        assert min(len(b) for b in big) >= 400_000
        hub.t.queryable(keys.weights_latest(RUN), lambda _: big[0])
        cmd = [sys.executable, "-c", DRIVER, RUN, endpoint, "150", str(tmp_path)]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env=env)  # fmt: skip
        procs.append(p)
        output = Output(p)
        version = 0
        deadline = time.monotonic() + 90
        while p.poll() is None and time.monotonic() < deadline:
            # one every half second while the loop cycles, however long the actor takes to
            # start (on a loaded machine, longer than the first 30 versions take)
            payload = (
                big[version]
                if version < len(big)
                else hub.learner.encode(agent_to_weights(agent, version, iteration=version))
            )
            hub.t.publish(keys.weights(RUN), payload, block=True)
            version += 1
            hub.poll()
            for c in hub.received:
                hub.ack(seqs=[c.chunk_seq])
            hub.received.clear()
            time.sleep(0.5)
        p.wait(timeout=30)
        out = output.text(join=True)
        assert p.returncode == 0, out
        assert "RESULT " in out, out
        result = json.loads(out.split("RESULT ", 1)[1].splitlines()[0])
        assert result["code"] == 0
        assert result["decodes"] == [], "the loop's process decoded messages"
        assert not result["zenoh"] and not result["transport"]
        stats = json.loads((tmp_path / "actor-d1.json").read_text())["stats"]
        assert stats["weights_received"] >= 2 and stats["refused"] == 0
        assert stats["policy_version"] >= 1 and stats["weights_copies"] >= 2
        assert stats["steps"] == 150
    finally:
        hub.close()


def test_pause_resume_and_stop_reach_the_loop_through_the_bus(
    endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    hub = Hub(endpoint, "p1")
    control = Encoder(RUN, "learner/run")

    def command(cmd: str) -> None:
        payload = control.encode(Control(command=cmd))
        hub.t.publish(keys.control(RUN, "actor", "p1"), payload, block=True)

    def value(key: str) -> float:
        hub.poll()
        for c in hub.received:
            hub.ack(seqs=[c.chunk_seq])
        hub.received.clear()
        v = hub.last_stats.values if hub.last_stats is not None else {}
        return float(v.get(key, 0))

    try:
        served = hub.weights(2, 2)
        hub.t.queryable(keys.weights_latest(RUN), lambda _: served)
        p = start_actor(endpoint, "p1", "--flush", "2")
        procs.append(p)
        assert wait_for(lambda: value("steps") > 200, 60)
        command("pause")
        assert wait_for(lambda: value("pause_wait_s") > 1.5, 30)  # held at an episode end
        paused_at = value("steps")
        assert paused_at % 100 == 0  # ur5-sim episodes are 100 steps
        time.sleep(1.2)
        assert value("steps") == paused_at
        command("resume")
        assert wait_for(lambda: value("steps") > paused_at + 100, 30)
        command("stop")
        deadline = time.monotonic() + 30
        while p.poll() is None and time.monotonic() < deadline:
            value("steps")  # keep acking
            time.sleep(0.05)
        out = p.communicate(timeout=5)[0]
        assert p.returncode == 0, out
        assert "every chunk acknowledged" in out
    finally:
        hub.close()
