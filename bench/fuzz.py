"""``ppor bench fuzz``: bad input on every key the service's processes listen on, live.

Contract: with the three processes of a UR5-sim run up (realtime clock), a client of its hub
sends, on every key a process subscribes to (rollouts, weights, acks, each process's
control) or answers (sample, transitions, batch, weights/latest), the corpus of
``corpus``: garbage, empty, truncated, trailing bytes, oversized (> the payload limit),
another schema, another protocol version, another run id, NaN and Inf in arrays, wrong
shapes, wrong dtypes, a replayed command, and weights whose finite parameters make the
policy overflow. Then it reads the outcome off the processes themselves:

- crashes: processes that exited with an error (0);
- applied, each measured as the state change the message would cause (0 each): the
  actor's policy version and the replay server's buffer version never reach the fuzz
  weights' (10^9 and up); no chunk of the fuzz actor is in the replay log; every control
  key gets spoiled ``stop`` commands, and no process stopped; the ack key gets spoiled
  acks of every chunk (``through`` 2^62) while the replay server is held (SIGSTOP), so
  the actor has chunks in flight, and its unacknowledged count did not fall; the replayed
  command was refused; the learner kept iterating;
- counted: the refusals each process reports by reason (``refused.<what>.<reason>``, what
  ``ppor status`` shows), against the messages sent to it, unclamped: a process that
  counted more or fewer than it was sent shows as non-zero.
"""

from __future__ import annotations

import os
import signal
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import typer

from ppor.bench.common import report
from ppor.protocol import keys
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.codec import DEFAULT_LIMITS
from ppor.protocol.messages import (
    Control,
    Encoder,
    Receiver,
    RolloutAck,
    RolloutChunk,
    Stats,
    decode,
)
from ppor.protocol.transport import ZenohTransport, free_port

FUZZ_VERSION = 10**9  # the fuzz weights' versions: an actor that shows one applied them
FUZZ_ACTOR = "fz"


def _tamper(payload: bytes, edit: Callable[[dict[str, Any]], None]) -> bytes:
    wire = msgpack.unpackb(payload, raw=False)
    edit(wire)
    return msgpack.packb(wire, use_bin_type=True)


def _set_array(name: str, arr: np.ndarray) -> Callable[[dict[str, Any]], None]:
    def edit(w: dict[str, Any]) -> None:
        w["body"][name] = {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}

    return edit


def _array(w: dict[str, Any], name: str) -> np.ndarray:
    a = w["body"][name]
    return np.frombuffer(a["data"], a["dtype"]).reshape(a["shape"]).copy()


def other_dtype(a: np.ndarray) -> type:
    """A float dtype that is not the array's own (the spoiled copy must differ)."""
    return np.float32 if a.dtype == np.float64 else np.float64


def corpus(
    valid: bytes, run: str, array: str | None, other: bytes, rng: np.random.Generator
) -> list[tuple[str, bytes]]:
    """(name, payload) of every bad variant of one valid message; ``array`` names a float
    array to spoil (NaN, Inf, shape, dtype), ``other`` is a valid message of another kind."""
    out = [
        ("garbage", rng.bytes(64)),
        ("empty", b""),
        ("truncated", valid[: len(valid) // 2]),
        ("trailing", valid + b"\x00"),
        ("oversized", b"\x00" * (DEFAULT_LIMITS.max_payload_bytes + 1)),
        ("wrong_schema", other),
        ("wrong_version", _tamper(valid, lambda w: w.update(v=99))),
        ("wrong_run", _tamper(valid, lambda w: w.update(run=run + "-other"))),
        ("not_a_map", msgpack.packb([1, 2, 3])),
    ]
    if array is not None:
        a = _array(msgpack.unpackb(valid, raw=False), array)
        nan, inf = a.copy(), a.copy()
        nan.flat[0], inf.flat[-1] = np.nan, np.inf
        out += [
            ("nan", _tamper(valid, _set_array(array, nan))),
            ("inf", _tamper(valid, _set_array(array, inf))),
            ("wrong_shape", _tamper(valid, _set_array(array, a.reshape(-1)[:-1].copy()))),
            ("wrong_dtype", _tamper(valid, _set_array(array, a.astype(other_dtype(a))))),
        ]
    return out


def _templates(run: str, obs_dim: int, act_dim: int) -> dict[str, bytes]:
    """One valid message of each kind the fuzz spoils (never sent unspoiled)."""
    import torch

    from ppor.policy.networks import Agent
    from ppor.policy.weights import agent_to_weights

    enc = Encoder(run, "learner/fuzz")
    t = 3
    chunk = RolloutChunk(
        actor_id=FUZZ_ACTOR, chunk_seq=0, obs=np.zeros((t, obs_dim), np.float32),
        next_obs=np.zeros((t, obs_dim), np.float32), action=np.zeros((t, act_dim), np.float32),
        reward=np.zeros(t, np.float32), terminated=np.zeros(t, bool),
        truncated=np.zeros(t, bool), logp_mu=np.zeros(t, np.float32),
        policy_version=np.zeros(t, np.int64), episode_id=np.zeros(t, np.int64),
    )  # fmt: skip
    torch.manual_seed(0)
    agent = Agent(obs_dim, act_dim)
    weights = agent_to_weights(agent, FUZZ_VERSION)
    with torch.no_grad():
        agent.pi.log_std.fill_(800.0)  # finite, but exp() overflows: the policy is not
    overflow = agent_to_weights(agent, FUZZ_VERSION + 1)
    return {
        "chunk": enc.encode(chunk),
        "weights": enc.encode(weights),
        "weights_overflow": enc.encode(overflow),
        # every chunk stored (chunk numbers start high: µs since the epoch): applied, it
        # would empty the actor's resend queue
        "ack": enc.encode(RolloutAck(actor_id="a0", seqs=np.zeros(0, np.int64), through=2**62)),
        "control": enc.encode(Control(command="checkpoint")),
        "stop": enc.encode(Control(command="stop")),
        "stats": enc.encode(Stats(role="learner", process_id="fuzz", weights_version=-1)),
    }


def command(
    seed: int = typer.Option(0, min=0, help="seed of the garbage"),
    out: Path | None = typer.Option(None, help="run folder (default: a temporary one)"),
    json_out: bool = typer.Option(False, "--json", help="one JSON line"),
) -> None:
    """Send malformed, truncated, oversized, wrong-schema, wrong-version, other-run, NaN,
    wrong-shape and wrong-dtype messages, a replayed command and overflowing weights to
    every key of a live run; count crashes, messages applied and refusals."""
    payload = run_fuzz(seed, out)
    rows = [(k, str(v)) for k, v in payload.items() if k not in ("bench", "sent_by_key")]
    report("fuzz", rows, payload, json_out)


def _refused(values: dict[str, Any]) -> dict[str, int]:
    return {k: int(v) for k, v in values.items() if k.startswith("refused.") and v}


def run_fuzz(seed: int, out: Path | None) -> dict[str, Any]:
    from ppor.service.run import Service, ServicePlan
    from ppor.service.status import attach, render

    folder = out or Path(tempfile.mkdtemp(prefix="ppor-bench-fuzz-"))
    plan = ServicePlan(
        env="ur5-sim", variant="replay", steps=10**9, clock="realtime", out=folder,
        port=free_port(), batch_size=100,
        extra_learner=["--epochs", "2", "--off-epochs", "2", "--minibatch-size", "50"],
    )  # fmt: skip
    run = plan.run
    rng = np.random.default_rng(seed)
    svc = Service(plan, 100)
    board = attach(svc.hub, run)
    latest: dict[str, dict[str, Any]] = {}
    rx = Receiver(Stats, run=run)

    def on_stats(key: str, payload: bytes) -> None:
        got = rx.receive(payload, key)
        if got is not None:
            latest[got.msg.role] = {**got.msg.values, "_v": got.msg.weights_version}

    sub = svc.hub.subscribe(keys.stats(run), on_stats)
    client = None
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (
            (latest.get("learner", {}).get("iteration") or 0) >= 1
            and (latest.get("actor", {}).get("policy_version", -1) or -1) >= 0
        ):
            time.sleep(0.5)
        before = {r: _refused(v) for r, v in latest.items()}
        iteration0 = latest.get("learner", {}).get("iteration", 0)
        client = ZenohTransport.open(connect=[plan.endpoint], mode="client")
        t = _templates(run, 8, 2)
        sent: Counter[str] = Counter()

        def fire(key: str, items: list[tuple[str, bytes]], query: bool = False) -> None:
            for _, p in items:
                if query:
                    client.get(key, p, 0.5)
                else:
                    client.publish(key, p, block=True)
                sent[key] += 1

        # first, while nothing else is sent: the held replay server would take a burst of
        # weights at its resume, and keep only the newest (the rest neither applied nor
        # counted)
        acks = corpus(t["ack"], run, None, t["chunk"], rng)
        unacked = _with_replay_held(
            svc, latest, lambda: fire(keys.acks(run, "a0"), acks),
            lambda: client.publish(keys.acks(run, "a0"), t["ack"], block=True),
        )  # fmt: skip
        time.sleep(2.0)  # the replay server back at work
        spoil = {
            "chunk": (keys.rollouts(run, FUZZ_ACTOR), "obs", t["weights"]),
            "weights": (keys.weights(run), "norm_mean", t["chunk"]),
        }
        for kind, (key, arr, other) in spoil.items():
            fire(key, corpus(t[kind], run, arr, other, rng))
        fire(keys.weights(run), [("overflow", t["weights_overflow"])])
        for role, pid in (("actor", "a0"), ("learner", "learner"), ("replay", "replay")):
            fire(keys.control(run, role, pid), corpus(t["stop"], run, None, t["ack"], rng))
        # a command applied once, then the same bytes again: the second must be refused
        fire(keys.control(run, "learner", "learner"), [("valid", t["control"])] * 2)
        queries = corpus(t["chunk"], run, None, t["ack"], rng)
        for key in (keys.sample(run), keys.batch_query(run), keys.transitions(run)):
            fire(key, queries, query=True)
        time.sleep(6.0)  # the processes' next Stats
        exited = svc.exited()
        after = {r: _refused(v) for r, v in latest.items()}
        deltas = {
            r: {k: n - before.get(r, {}).get(k, 0) for k, n in after.get(r, {}).items()}
            for r in ("actor", "replay", "learner")
        }
        deltas = {r: {k: n for k, n in d.items() if n} for r, d in deltas.items()}
        a, rep, lrn = latest.get("actor", {}), latest.get("replay", {}), latest.get("learner", {})
        status_text = _render_text(render(board.snapshot()))
        iteration1 = lrn.get("iteration", 0)
    finally:
        if client is not None:
            client.close()
        sub.close()
        for d in board.declarations:
            d.close()
        codes = svc.stop_all()
    fuzz_chunks = sum(
        decode(p, RolloutChunk, run=run).msg.actor_id == FUZZ_ACTOR
        for p in ChunkLog(folder / "replay" / "chunks.log", fsync=False).replay()
    )
    refused_total = {r: sum(d.values()) for r, d in deltas.items()}
    # what each process should have refused: every message on its keys, but the overflow
    # weights (valid on the wire, refused by the policy probe) and the one valid command
    n = {k.rsplit("/v1/", 1)[1]: v for k, v in sent.items()}
    expected = {
        "actor": n["weights"] - 1 + n["acks/a0"] + n["control/actor/a0"],
        "replay": n[f"rollouts/{FUZZ_ACTOR}"] + n["weights"] - 1 + n["control/replay/replay"]
        + n["replay/sample"] + n["batches/query"] + n["replay/transitions"],
        "learner": n["control/learner/learner"] - 1,
    }  # fmt: skip
    return {
        "bench": "fuzz",
        "messages_sent": sum(sent.values()),
        "keys": len(sent),
        "crashes": sum(code != 0 for code in exited.values()),
        "stops_applied": sum(code == 0 for code in exited.values()),
        "acks_applied": unacked[2] - unacked[1],
        "ack_check_sees_a_valid_ack": int(unacked[3] > unacked[2]),
        # the actor's chunks in flight at the bad acks, and its acknowledged count before
        # them, after them, and after one valid ack
        "actor_unacked_and_acked_at_acks": list(unacked),
        "weights_applied": int((a.get("policy_version") or 0) >= FUZZ_VERSION)
        + int((rep.get("buffer_version") or 0) >= FUZZ_VERSION),
        "fuzz_chunks_stored": fuzz_chunks,
        "replayed_command_refused": deltas["learner"].get("refused.control.replayed", 0),
        "overflow_weights_refused_actor": int(a.get("weights_refused_non_finite") or 0),
        "learner_kept_iterating": int(iteration1 > iteration0),
        **{f"refused_{r}": k for r, k in refused_total.items()},
        "refusals_uncounted": sum(abs(expected[r] - refused_total[r]) for r in expected),
        **{f"refusals_expected_{r}": n for r, n in expected.items()},
        **{f"refused_{r}_by_reason": d for r, d in deltas.items()},
        "status_shows_refusals": int(status_text.count("refused ") >= 3),
        "exit_codes_at_stop": codes,
        "folder": str(folder),
        "sent_by_key": dict(sent),
    }


def _with_replay_held(
    svc: Any,
    latest: dict[str, dict[str, Any]],
    send: Callable[[], None],
    valid: Callable[[], None],
) -> tuple[int, int, int, int]:
    """``send`` while the replay server is stopped (SIGSTOP), once the actor has a chunk in
    flight that nothing else can acknowledge: (its unacknowledged chunks then, and its count
    of chunks acknowledged before, after ``send``, and after one ``valid`` ack). An applied
    bad ack raises the second count; the valid one must raise the third, so the check can
    see an ack applied."""
    pid = svc.procs["replay"].pid

    def actor(name: str) -> int:
        return int(latest.get("actor", {}).get(name) or 0)

    os.kill(pid, signal.SIGSTOP)
    try:
        deadline = time.monotonic() + 30
        while actor("unacked") == 0 and time.monotonic() < deadline:
            time.sleep(0.25)  # the actor's next chunk (an episode, 6 s) goes unacknowledged
        time.sleep(1.5)  # a Stats of the actor after any ack already in the air
        unacked, before = actor("unacked"), actor("acked")
        send()
        time.sleep(2.5)  # the actor's next Stats
        after = actor("acked")
        valid()
        time.sleep(2.5)
        return unacked, before, after, actor("acked")
    finally:
        os.kill(pid, signal.SIGCONT)


def _render_text(renderable: Any) -> str:
    import io

    from rich.console import Console

    console = Console(width=400, record=True, color_system=None, file=io.StringIO())
    console.print(renderable)
    return console.export_text()
