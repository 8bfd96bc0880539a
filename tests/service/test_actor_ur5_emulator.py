"""`ppor actor --robot ur5` against `ppor ur5-emulator`: the real communicator, over TCP, as it
would drive a robot, with rollouts going out over a real Zenoh hub."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from ppor.policy.networks import Agent
from ppor.policy.weights import agent_to_weights
from ppor.protocol import keys
from ppor.protocol.messages import Encoder, Receiver, RolloutAck, RolloutChunk
from ppor.protocol.transport import ZenohTransport, free_port, loopback_endpoint

RUN = "ur5link"


def test_actor_drives_the_emulator_end_to_end(tmp_path) -> None:
    emu = subprocess.Popen(
        [sys.executable, "-m", "ppor.cli", "ur5-emulator", "--port", "0",
         "--dashboard-port", "0", "--duration", "150"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    hub = None
    actor = None
    try:
        ports = json.loads(emu.stdout.readline())
        endpoint = loopback_endpoint(free_port())
        hub = ZenohTransport.open(listen=[endpoint])
        enc = Encoder(RUN, "learner/test")
        weights = enc.encode(agent_to_weights(Agent(8, 2), 0, iteration=0))
        hub.queryable(keys.weights_latest(RUN), lambda _p: weights)
        rx = Receiver(RolloutChunk, run=RUN)
        chunks: list[RolloutChunk] = []
        ack_enc = Encoder(RUN, "replay/test")

        def on_chunk(key: str, payload: bytes) -> None:
            got = rx.receive(payload, key)
            if got is None:
                return
            chunks.append(got.msg)
            ack = RolloutAck(actor_id=got.msg.actor_id, seqs=np.array([got.msg.chunk_seq]))
            hub.publish(keys.acks(RUN, got.msg.actor_id), ack_enc.encode(ack))

        hub.subscribe(keys.rollouts(RUN), on_chunk)
        actor = subprocess.Popen(
            [sys.executable, "-m", "ppor.cli", "actor", "--robot", "ur5", "--host", "127.0.0.1",
             "--port", str(ports["realtime_port"]),
             "--dashboard-port", str(ports["dashboard_port"]), "--run", RUN,
             "--actor-id", "arm0", "--connect", endpoint, "--max-steps", "150",
             "--run-dir", str(tmp_path)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        out, _ = actor.communicate(timeout=120)
        assert actor.returncode == 0, out
    finally:
        if actor is not None and actor.poll() is None:
            actor.kill()
        emu.terminate()
        emu.wait(10)
        if hub is not None:
            hub.close()
    unique = {c.chunk_seq: c for c in chunks}  # a resend repeats a seq; count it once
    assert all(c.actor_id == "arm0" for c in chunks)
    assert sum(len(c) for c in unique.values()) == 150
    for c in chunks:
        assert c.obs.shape[1] == 8 and np.isfinite(c.obs).all()
        assert np.all(np.abs(c.obs[:, 6:]) <= 1.0 + 1e-6)  # previous action, normalised
    stats = json.loads((tmp_path / "actor-arm0.json").read_text())["stats"]
    assert stats["unacked"] == 0 and stats["steps"] == 150
