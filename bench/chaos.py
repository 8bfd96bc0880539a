"""``ppor bench chaos``: SIGKILL the learner, the replay server or an actor at random
moments of a short service run, restart it, and check every promise row by row.

Contract: a run on UR5-sim (``ppor run``'s processes, the actor with ``--audit``) gets
``--kills`` kills at seeded random times within ``--seconds``, each of a random role (every
role once before any twice), each restarted after a random 0.5-3 s. At the end the run is
stopped cleanly and the audit compares:

- the chunks the actors sent and had acknowledged (their audit logs) with the replay
  server's durable log: acknowledged rows lost, rows stored twice, rows stored that no actor
  made, and rows that differ from what was made (each must be 0). The promise is about
  acknowledged rows: rows never acknowledged are counted apart, per actor session, from the
  loop's own count of the rows it made (``bus_side.loop_rows``): rows made, rows that
  reached the outbox, rows acknowledged, rows sent but never acknowledged nor stored (lost
  in flight: only a killed actor's, after its last ack), and the rows a SIGKILL takes with
  it before they reach the outbox (in the ring, in a partial chunk, or held by the loop).
  A session whose bus was killed too has only a running count, a lower bound ("≥");
- the learner's consumed batches (``progress.csv``: batch id, ``batch_digest``) with the
  batches the same assembler cuts from the log: digests that differ and batch ids skipped
  (0), and iterations redone after a kill (counted);
- the learner's optimiser across resumes: every progress row's Adam step count equals the
  previous row's plus the steps its iteration made (rows after a gap in iteration numbers
  are not checked, and counted), and every restart said ``resumed at``;
- the actor's cycles around each kill of the learner or the replay server (1 s before it
  to 5 s after the restart): overruns, and time held (backpressure, weights, lockstep), in
  one actor session that was acting when the window opened (else the kill is counted as
  unmeasured: a just-restarted actor's wait for its first weights is not the kill's cost);
- processes that exited without being killed (crashes).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import tempfile
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import typer

from ppor.actor.bus_side.loop_rows import FINISH, REASONS, LoopRows, last_record
from ppor.bench.common import report
from ppor.errors import PporError
from ppor.protocol import keys
from ppor.protocol.chunk_log import ChunkLog
from ppor.protocol.messages import Receiver, RolloutChunk, Stats, decode
from ppor.protocol.transport import free_port

ROLES = ("learner", "replay", "actor")
SMALL = ["--epochs", "3", "--off-epochs", "3", "--minibatch-size", "50"]
HELD = ("backpressure_wait_s", "weights_wait_s", "lockstep_wait_s")
WINDOW_BEFORE_S, WINDOW_AFTER_S = 1.0, 5.0


@dataclass
class Kill:
    at_s: float
    role: str
    down_s: float
    killed_at: float = float("nan")  # monotonic
    restarted_at: float = float("nan")


def schedule(rng: np.random.Generator, kills: int, seconds: float) -> list[Kill]:
    """Kill times spread over the run after a warm-up (a first checkpoint), roles shuffled
    so that each is killed once before any is killed twice."""
    warm, tail = min(45.0, seconds / 3), 10.0
    times = np.sort(rng.uniform(warm, max(warm + 1.0, seconds - tail), kills))
    roles: list[str] = []
    while len(roles) < kills:
        roles += list(rng.permutation(ROLES))
    out, last = [], -1e9
    for t, role in zip(times, roles[:kills], strict=True):
        t = max(float(t), last + 8.0)  # room for the last restart to settle
        out.append(Kill(t, str(role), float(rng.uniform(0.5, 3.0))))
        last = t
    return out


class StatsLog:
    """Every actor Stats with its arrival time, and the newest of each role."""

    def __init__(self, run: str) -> None:
        self.rx = Receiver(Stats, run=run)
        self.latest: dict[str, dict[str, Any]] = {}
        self.actor: list[tuple[float, dict[str, Any]]] = []
        self._lock = threading.Lock()

    def on_stats(self, key: str, payload: bytes) -> None:
        got = self.rx.receive(payload, key)
        if got is None:
            return
        with self._lock:
            self.latest[got.msg.role] = dict(got.msg.values)
            if got.msg.role == "actor":
                self.actor.append((time.monotonic(), dict(got.msg.values)))

    def actor_between(self, t0: float, t1: float) -> list[dict[str, Any]]:
        with self._lock:
            return [v for t, v in self.actor if t0 <= t <= t1]


def delta(before: dict[str, Any], after: dict[str, Any], names: tuple[str, ...]) -> float:
    """How much the counters ``names`` of one actor session's Stats grew between two."""
    return sum(float((after.get(k) or 0) - (before.get(k) or 0)) for k in names)


def cycles_missed(stats: list[dict[str, Any]], dt: float) -> dict[str, float]:
    """Overruns and held time within one window of one actor session's Stats."""
    nan = {"overruns": float("nan"), "held_s": float("nan"), "missed": float("nan")}
    if len(stats) < 2:
        return nan
    a, b = stats[0], stats[-1]
    if not (a.get("steps") or 0):  # a session still starting: its first wait is not ours
        return nan
    if (b.get("cycles") or 0) < (a.get("cycles") or 0):  # another session: not comparable
        return nan
    over, held = delta(a, b, ("overruns",)), delta(a, b, HELD)
    return {"overruns": over, "held_s": held, "missed": over + np.ceil(held / dt - 1e-9)}


# ----------------------------------------------------------------------------------- audit
def _chunks(path: Path, run: str) -> list[RolloutChunk]:
    log = ChunkLog(path, fsync=False)
    out = [decode(p, RolloutChunk, run=run).msg for p in log.replay()]
    log.close()
    return out


def _rows_equal(a: RolloutChunk, b: RolloutChunk) -> bool:
    names = ("obs", "next_obs", "action", "reward", "terminated", "truncated", "logp_mu",
             "policy_version", "episode_id")  # fmt: skip
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in names)


def audit_rows(folder: Path, run: str) -> dict[str, int]:
    """The actors' audit logs against the replay server's log (see the module docstring)."""
    made: dict[tuple[str, int], RolloutChunk] = {}
    acked: set[tuple[str, int]] = set()
    sessions: dict[str, list[tuple[str, int]]] = {}  # each session's chunks, as it made them
    session_acked: dict[str, set[tuple[str, int]]] = {}
    for path in sorted((folder / "audit").glob("*.made.log")):
        stem = path.name[: -len(".made.log")]
        sessions[stem] = []
        for c in _chunks(path, run):
            made.setdefault((c.actor_id, c.chunk_seq), c)
            sessions[stem].append((c.actor_id, c.chunk_seq))
    for path in sorted((folder / "audit").glob("*.acked.log")):
        stem = path.name[: -len(".acked.log")]
        actor_id = stem.rsplit("-", 1)[0]
        log = ChunkLog(path, fsync=False)
        session_acked[stem] = {(actor_id, int(np.frombuffer(p, "<i8")[0])) for p in log.replay()}
        acked |= session_acked[stem]
        log.close()
    stored = _chunks(folder / "replay" / "chunks.log", run)
    counts = Counter((c.actor_id, c.chunk_seq) for c in stored)
    first = {}
    for c in stored:
        first.setdefault((c.actor_id, c.chunk_seq), c)
    # a row stored again under another chunk (a chunk stored twice is counted above, once)
    row_keys = Counter(
        (c.actor_id, int(c.episode_id[i]), c.obs[i].tobytes(), c.action[i].tobytes())
        for c in first.values()
        for i in range(len(c))
    )
    sessions_out = audit_sessions(
        folder / "audit", sessions, session_acked, acked, set(first), made
    )
    return {
        "chunks_reached_outbox": len(made),
        "rows_reached_outbox": sum(len(c) for c in made.values()),
        "chunks_acked": len(acked),
        "rows_acked": sum(len(made[k]) for k in acked if k in made),
        "rows_stored": sum(len(c) for c in first.values()),
        "acked_rows_lost": sum(len(made[k]) for k in acked if k in made and k not in first),
        "acked_chunks_not_in_audit": sum(k not in made for k in acked),
        "rows_stored_twice": sum((n - 1) * len(first[k]) for k, n in counts.items() if n > 1)
        + sum(n - 1 for n in row_keys.values() if n > 1),
        "rows_stored_not_made": sum(len(c) for k, c in first.items() if k not in made),
        "rows_stored_differ": sum(
            len(c) for k, c in first.items() if k in made and not _rows_equal(c, made[k])
        ),
        "rows_never_acked_lost": sum(
            len(c) for k, c in made.items() if k not in acked and k not in first
        ),
        **_unacked_losses(sessions, session_acked, acked, set(first), made),
        **session_totals(sessions_out),
        "actor_sessions": sessions_out,
    }


def audit_sessions(
    audit: Path,
    sessions: dict[str, list[tuple[str, int]]],
    session_acked: dict[str, set[tuple[str, int]]],
    acked: set[tuple[str, int]],
    stored: set[tuple[str, int]],
    made: dict[tuple[str, int], RolloutChunk],
) -> list[dict[str, Any]]:
    """Per actor session (one bus process): the loop's rows made (its own count) against
    the rows that reached the outbox, were acknowledged, were stored without an ack, were
    lost in flight, and the rows the session's end took before they reached the outbox
    (`taken_by_kill`; those in the ring apart). A session whose count is a running record
    (its bus killed too) is ``made_exact`` False: then ``made`` is a lower bound."""
    out = []
    for stem in sorted(
        set(sessions) | {p.name[: -len(".rows.log")] for p in audit.glob("*.rows.log")}
    ):
        chunks = sessions.get(stem, [])
        rows = [len(made[k]) for k in chunks]
        sent = sum(rows)
        got_acked = sum(
            n for k, n in zip(chunks, rows, strict=True) if k in session_acked.get(stem, ())
        )
        unacked = [(k, n) for k, n in zip(chunks, rows, strict=True) if k not in acked]
        path = audit / f"{stem}.rows.log"
        rec: LoopRows | None = last_record(path) if path.exists() else None
        row: dict[str, Any] = {
            "session": stem,
            "end": "no count" if rec is None else REASONS[rec.reason],
            "made": None if rec is None else rec.made,
            "made_exact": rec is not None and rec.final,
            "reached_outbox": sent,
            "acked": got_acked,
            "stored_without_ack": sum(n for k, n in unacked if k in stored),
            "lost_in_flight": sum(n for k, n in unacked if k not in stored),
        }
        if rec is not None:
            row["taken_by_kill"] = rec.made - sent
            row["taken_by_kill_in_ring"] = rec.in_ring
            row["handed_not_sent"] = rec.to_outbox - sent  # in the outbox's queue at its end
        out.append(row)
    return out


def session_totals(sessions: list[dict[str, Any]]) -> dict[str, int]:
    """The sessions' figures summed; a killed session is one that did not end with the
    actor's finish. ``rows_reached_outbox_not_made`` (the loop's count below what its
    outbox sent) and ``rows_not_sent_at_a_clean_stop`` must be 0."""
    counted = [r for r in sessions if r["made"] is not None]
    killed = [r for r in counted if r["end"] != REASONS[FINISH]]
    return {
        "actor_sessions_counted": len(counted),
        "actor_sessions_without_a_count": len(sessions) - len(counted),
        "actor_sessions_killed": len(killed),
        "actor_sessions_count_a_lower_bound": sum(not r["made_exact"] for r in counted),
        "rows_made_by_loop": sum(r["made"] for r in counted),
        "rows_taken_by_kill": sum(r["taken_by_kill"] for r in killed),
        "rows_taken_by_kill_in_ring": sum(r["taken_by_kill_in_ring"] for r in killed),
        "rows_not_sent_at_a_clean_stop": sum(
            r["taken_by_kill"] for r in counted if r["end"] == REASONS[FINISH]
        ),
        "rows_reached_outbox_not_made": sum(
            max(0, -r["taken_by_kill"]) for r in counted if r["made_exact"]
        ),
    }


def _unacked_losses(
    sessions: dict[str, list[tuple[str, int]]],
    session_acked: dict[str, set[tuple[str, int]]],
    acked: set[tuple[str, int]],
    stored: set[tuple[str, int]],
    made: dict[tuple[str, int], RolloutChunk],
) -> dict[str, int]:
    """Where the rows made but never acknowledged nor stored were, per actor session: after
    the session's last acknowledged chunk (the tail a SIGKILL takes with it, in
    ``sessions_with_rows_lost`` sessions: at most the actor kills), or before it, which
    only an outbox that gave a chunk up could do (must be 0)."""
    tail = mid = lost_sessions = 0
    for stem, chunks in sessions.items():
        mine = session_acked.get(stem, set())
        last = max((i for i, k in enumerate(chunks) if k in mine), default=-1)
        lost = [(i, k) for i, k in enumerate(chunks) if k not in acked and k not in stored]
        tail += sum(len(made[k]) for i, k in lost if i > last)
        mid += sum(len(made[k]) for i, k in lost if i < last)
        lost_sessions += any(i > last for i, _ in lost)
    return {
        "rows_lost_with_a_killed_actor": tail,
        "sessions_with_rows_lost": lost_sessions,
        "rows_never_acked_lost_mid_session": mid,
    }


def audit_learner(folder: Path, run: str, batch_size: int) -> dict[str, int]:
    """The learner's progress rows against the batches cut from the replay log."""
    from ppor.learner.presets import PPOConfig
    from ppor.replay.assembly import BatchAssembler

    cfg = PPOConfig.from_dict(json.loads((folder / "config.json").read_text())["config"])
    assembler = BatchAssembler(batch_size)
    digests: dict[int, str] = {}
    seen: set[tuple[str, int]] = set()
    for c in _chunks(folder / "replay" / "chunks.log", run):
        if (c.actor_id, c.chunk_seq) in seen:
            continue
        seen.add((c.actor_id, c.chunk_seq))
        for msg in assembler.add(c):
            digests[msg.batch_id] = msg.rows_digest()
    with open(folder / "progress.csv") as fh:
        rows = list(csv.DictReader(fh))
    consumed = [int(r["batch"]) for r in rows]
    steps_per_on = cfg.on_epochs * (batch_size // cfg.minibatch_size)
    bad_opt = unchecked = 0
    prev_it, prev_steps = 0, 0
    for r in rows:
        it, steps = int(r["iteration"]), int(r["opt_steps"])
        if it == prev_it + 1:
            on = 0 if int(r["on_policy_skipped"]) else steps_per_on
            off = int(float(r["off_epochs_run"] or 0)) * cfg.minibatches_per_off_epoch
            bad_opt += steps != prev_steps + on + off
        else:
            unchecked += 1
        prev_it, prev_steps = it, steps
    ids = sorted(set(consumed))
    return {
        "batches_consumed": len(ids),
        "batch_digest_mismatches": sum(
            digests.get(int(r["batch"])) != r["batch_digest"] for r in rows
        ),
        "batches_skipped": (ids[-1] + 1 - len(ids)) if ids else 0,
        "iterations_redone": len(consumed) - len(ids),
        "optimiser_steps_wrong": bad_opt,
        "optimiser_rows_unchecked": unchecked,
    }


# --------------------------------------------------------------------------------- command
def command(
    kills: int = typer.Option(6, min=1, help="kills in the campaign"),
    seconds: float = typer.Option(240.0, min=30.0, help="length of the service run"),
    seed: int = typer.Option(0, min=0, help="seed of the kill schedule (and of the run)"),
    clock: str = typer.Option("realtime", help="realtime (cycles missed are measurable) or fast"),
    batch_size: int = typer.Option(200, min=10, help="the learner's batch (small: many batches)"),
    out: Path | None = typer.Option(None, help="run folder (default: a temporary one)"),
    json_out: bool = typer.Option(False, "--json", help="one JSON line"),
) -> None:
    """Kill -9 the processes of a short UR5-sim service run at random moments; check that no
    acknowledged row is lost or stored twice, that the learner resumes with its optimiser,
    what a kill costs the actor, and the rows a killed actor takes with it (never acked)."""
    payload = run_campaign(kills, seconds, seed, clock, batch_size, out)
    lists = ("bench", "kills", "actor_sessions")
    rows = [(k, str(v)) for k, v in payload.items() if k not in lists]
    rows += [(f"actor session {r['session']} ({r['end']})", session_line(r))
             for r in payload["actor_sessions"]]  # fmt: skip
    report("chaos", rows, payload, json_out)


def session_line(r: dict[str, Any]) -> str:
    """One actor session's rows, for the table: made (the loop's count) -> outbox -> acked."""
    if r["made"] is None:
        return f"made ? (no count), reached the outbox {r['reached_outbox']}, acked {r['acked']}"
    at_least = "" if r["made_exact"] else "≥ "  # a running count: made and taken are bounds
    made = f"{at_least}{r['made']}"
    return (
        f"made {made}, reached the outbox {r['reached_outbox']}, acked {r['acked']} "
        f"(+{r['stored_without_ack']} stored without an ack), lost in flight "
        f"{r['lost_in_flight']}, taken by the kill {at_least}{r['taken_by_kill']} "
        f"({r['taken_by_kill_in_ring']} in the ring)"
    )


def run_campaign(
    kills: int, seconds: float, seed: int, clock: str, batch_size: int, out: Path | None
) -> dict[str, Any]:
    from ppor.service.run import Service, ServicePlan, last_error_line

    if clock not in ("realtime", "fast"):
        raise PporError(f"unknown clock {clock!r} (choose realtime or fast)")
    folder = out or Path(tempfile.mkdtemp(prefix="ppor-bench-chaos-"))
    plan = ServicePlan(
        env="ur5-sim", variant="replay", steps=10**9, seed=seed, clock=clock, out=folder,
        port=free_port(), batch_size=batch_size, extra_learner=SMALL, extra_actor=["--audit"],
    )  # fmt: skip
    plan_kills = schedule(np.random.default_rng(seed), kills, seconds)
    stats = StatsLog(plan.run)
    crashes: list[str] = []
    t0 = time.monotonic()
    svc = Service(plan, batch_size)
    sub = svc.hub.subscribe(keys.stats(plan.run), stats.on_stats)
    restarts = Counter()
    try:
        pending = list(plan_kills)
        while time.monotonic() - t0 < seconds:
            now = time.monotonic() - t0
            if pending and now >= pending[0].at_s:
                k = pending.pop(0)
                k.killed_at = time.monotonic()
                svc.kill(k.role)
                time.sleep(k.down_s)
                svc.start(k.role)
                k.restarted_at = time.monotonic()
                restarts[k.role] += 1
            for role, code in svc.exited().items():  # kills are restarted at once, above
                crashes.append(f"{role} exited with {code}: {last_error_line(folder, role)}")
                svc.start(role)  # keep the campaign going, and count it
            time.sleep(0.1)
        time.sleep(WINDOW_AFTER_S)
    finally:
        sub.close()
        codes = svc.stop_all()
    wall = time.monotonic() - t0
    dt = 0.04
    per_role: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    kill_rows = []
    for k in plan_kills:
        cost = {"overruns": float("nan"), "held_s": float("nan"), "missed": float("nan")}
        if k.role != "actor" and clock == "realtime":
            t1, t2 = k.killed_at - WINDOW_BEFORE_S, k.restarted_at + WINDOW_AFTER_S
            cost = cycles_missed(stats.actor_between(t1, t2), dt)
        kill_rows.append({**dataclasses.asdict(k), **cost})
        r = per_role[k.role]
        r["kills"] += 1
        if k.role != "actor" and cost["missed"] != cost["missed"]:
            r["unmeasured"] += 1
        for key in ("overruns", "held_s", "missed"):
            if cost[key] == cost[key]:
                r[f"cycles_{key}"] += cost[key]
    learner_log = (folder / "learner.log").read_text(errors="replace")
    rows_audit = audit_rows(folder, plan.run)
    learner_audit = audit_learner(folder, plan.run, batch_size)
    final = {r: codes.get(plan.actor_name("a0") if r == "actor" else r) for r in ROLES}
    return {
        "bench": "chaos",
        "clock": clock,
        "seed": seed,
        "seconds": seconds,
        "kills_planned": len(plan_kills),
        **{f"kills_{r}": int(per_role[r]["kills"]) for r in ROLES},
        **{
            f"actor_{what}_at_{r}_kills": per_role[r][f"cycles_{what}"]
            for r in ("learner", "replay")
            for what in ("missed", "overruns", "held_s")
        },
        # kills whose window had no acting actor session throughout (one just restarted)
        **{f"{r}_kills_unmeasured": int(per_role[r]["unmeasured"]) for r in ("learner", "replay")},
        **rows_audit,
        **learner_audit,
        "learner_resumes_said": learner_log.count("resumed at iteration"),
        "learner_restarts": restarts["learner"],
        "crashes": len(crashes),
        "crash_lines": crashes,
        "exit_codes_at_stop": final,
        "wall_s": wall,
        "folder": str(folder),
        "kills": kill_rows,
    }
