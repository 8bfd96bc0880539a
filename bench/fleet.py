"""``ppor bench fleet``: what a fleet of N simulated actors collects, what the learner
consumes of it, how far the actors lag, and that no row is lost on the way.

Contract: for each N of ``--actors`` a fresh, real ``ppor run`` service (``service.run``:
the loopback router, the replay server, the learner and N UR5-sim actors as processes,
lockstep off) runs until the learner has consumed ``--steps`` transitions (or
``--timeout-s`` passed), and is then stopped in the service's order (actors first, each
flushing its chunks). From what the processes wrote and said it reports:

- ``collection_steps_per_s``: Σ over actors of steps / acting wall time (actor-<id>.json);
- ``learner_transitions_per_s``: transitions per second between the learner's first and
  last iteration (progress.csv), so its start-up and the first batch's filling are not in it;
- ``weights_lag_median`` / ``_max`` per actor and over the fleet: the newest learner
  weights version minus the one the actor acts with, in versions, sampled twice a second
  from their Stats exactly as ``ppor status`` shows it; ``row_lag_max``: the learner's
  worst row lag in iterations (progress.csv ``policy_lag``);
- rows by their identities, as ``bench chaos`` counts them (``bench.chaos.audit_rows``:
  the actors run with ``--audit``, so each keeps the chunks it made and the acks it got):
  ``rows_lost``, rows of acknowledged chunks that are not in the replay server's log (must
  be 0); ``rows_duplicated``, chunks or rows (actor, episode, observation, action) the log
  holds more than once (must be 0); ``rows_stored_not_made`` and ``rows_stored_differ``
  (must be 0); ``rows_unacked_at_exit``, rows acted (the loop's own count) but never
  acknowledged, reported apart because no one promised to store them. An actor that
  wrote no final record is an error, not 0 rows.

Nothing here reaches into a process: the figures come from the run folder and the bus.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import typer

from ppor.errors import PporError
from ppor.finite_json import json_line

NAN = float("nan")


def parse_actors(text: str) -> list[int]:
    """``1,2,4`` -> [1, 2, 4]; PporError for anything that is not positive integers."""
    try:
        ns = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        ns = []
    if not ns or any(n < 1 for n in ns):
        raise PporError(f"--actors takes positive integers separated by commas, not {text!r}")
    return ns


def command(
    actors: str = typer.Option("1,2,4", "--actors", help="Fleet sizes to run, e.g. 1,2,4."),
    clock: str = typer.Option("fast", "--clock", help="fast (as fast as possible) or realtime."),
    steps: int = typer.Option(
        6000, "--steps", min=1, help="Transitions the learner consumes per fleet size."
    ),
    batch_size: int = typer.Option(1000, "--batch-size", min=1, help="On-policy batch."),
    variant: str = typer.Option("replay", "--variant", help="Learner variant: ppo or replay."),
    timeout_s: float = typer.Option(
        600.0, "--timeout-s", min=1.0, help="Stop a fleet size's run after this long."
    ),
    out: Path | None = typer.Option(
        None, "--out", help="Keep the run folders here (default: temporary, removed)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print exactly one JSON line."),
) -> None:
    """Run a real service per fleet size (UR5-sim): collection and learning throughput,
    per-actor weights lag, rows lost and duplicated."""
    sizes = parse_actors(actors)
    if clock not in ("fast", "realtime"):
        raise PporError(f"--clock is fast or realtime, not {clock!r}")
    from ppor.learner.ppo_family import build_config

    # the learner's own checks, here: a bad --batch-size is one line, not a failed service
    build_config("ur5-sim", variant, None, {"batch_size": batch_size})
    root = out or Path(tempfile.mkdtemp(prefix="ppor-bench-fleet-"))
    runs = []
    try:
        for n in sizes:
            runs.append(run_fleet(n, root / f"actors-{n}", clock, steps, batch_size, variant,
                                  timeout_s))  # fmt: skip
    finally:
        if out is None:
            shutil.rmtree(root, ignore_errors=True)
    payload = {
        "bench": "fleet",
        "clock": clock,
        "variant": variant,
        "steps": steps,
        "batch_size": batch_size,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "runs": runs,
    }
    if as_json:
        print(json_line(payload))
        return
    from rich.console import Console

    Console().print(render_table(payload))


def run_fleet(
    n: int, folder: Path, clock: str, steps: int, batch_size: int, variant: str, timeout_s: float
) -> dict[str, Any]:
    """One fleet size: start the service, sample the lag until the learner is done, stop,
    then count rows from the actors' final numbers and the replay server's log."""
    from ppor.protocol.transport import free_port
    from ppor.service.run import Service, ServicePlan
    from ppor.service.status import LIVE, attach, learner_version, with_weights_lag

    plan = ServicePlan(
        env="ur5-sim", variant=variant, steps=steps, clock=clock, out=folder,
        port=free_port(), actors=n, batch_size=batch_size, extra_actor=["--audit"],
    )  # fmt: skip
    t0 = time.monotonic()
    svc = Service(plan, batch_size)
    board = attach(svc.hub, plan.run)
    lags: dict[str, list[int]] = {a: [] for a in plan.actor_ids}

    def sample() -> None:
        snap = board.snapshot()
        lv = learner_version(snap.rows)
        for r in snap.rows:
            if r.role == "actor" and r.pid in lags and r.state == LIVE:
                lag = with_weights_lag(r, lv).values.get("weights_lag")
                if isinstance(lag, int):
                    lags[r.pid].append(lag)

    try:
        learner = svc.procs["learner"]
        while learner.poll() is None and time.monotonic() - t0 < timeout_s:
            sample()
            time.sleep(0.5)
        timed_out = learner.poll() is None
        # A short run can end before an actor's first Stats name its version: sample once
        # more for each actor not yet seen (its lag to the learner's last weights), briefly.
        until = time.monotonic() + 3.0
        while not all(lags.values()) and time.monotonic() < until:
            sample()
            time.sleep(0.25)
    finally:
        for d in board.declarations:
            d.close()
        codes = svc.stop_all()
    wall = time.monotonic() - t0
    result: dict[str, Any] = {"actors": n, "wall_s": wall, "timed_out": timed_out}
    result.update(learner_figures(folder))
    result.update(row_accounting(folder, plan.run, plan.actor_ids))
    all_lags = [x for v in lags.values() for x in v]
    result["weights_lag_median"] = statistics.median(all_lags) if all_lags else NAN
    result["weights_lag_max"] = max(all_lags) if all_lags else NAN
    result["weights_lag_by_actor"] = {
        a: {"median": statistics.median(v), "max": max(v)} if v else None for a, v in lags.items()
    }
    result["exit_codes"] = codes
    return result


def learner_figures(folder: Path) -> dict[str, Any]:
    """Iterations, transitions consumed and their rate, and the row lag, from progress.csv."""
    path = folder / "progress.csv"
    rows = []
    if path.exists():
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    if not rows:
        return {"learner_iterations": 0, "learner_transitions": 0,
                "learner_transitions_per_s": NAN, "row_lag_max": NAN}  # fmt: skip
    steps = [int(r["steps"]) for r in rows]
    wall = [float(r["wall_s"]) for r in rows]
    if len(rows) > 1 and wall[-1] > wall[0]:
        rate = (steps[-1] - steps[0]) / (wall[-1] - wall[0])
    else:
        rate = steps[-1] / wall[-1] if wall[-1] > 0 else NAN
    return {
        "learner_iterations": len(rows),
        "learner_transitions": steps[-1],
        "learner_transitions_per_s": rate,
        "learner_iteration_s_median": statistics.median(float(r["iteration_s"]) for r in rows),
        "row_lag_max": max(int(r["policy_lag"]) for r in rows),
    }


def row_accounting(folder: Path, run: str, actor_ids: list[str]) -> dict[str, Any]:
    """Rows acted, acknowledged, stored, lost and duplicated, per actor and in all: the rows'
    identities in the actors' audit logs against the replay server's log."""
    from ppor.bench.chaos import audit_rows
    from ppor.protocol.chunk_log import ChunkLog
    from ppor.protocol.messages import Receiver, RolloutChunk

    audit = audit_rows(folder, run)
    rx = Receiver(RolloutChunk, run=run)
    stored: dict[tuple[str, int], int] = {}
    log = ChunkLog(folder / "replay" / "chunks.log", fsync=False)
    try:
        for payload in log.replay():
            got = rx.receive(payload)
            if got is not None:
                stored.setdefault((got.msg.actor_id, got.msg.chunk_seq), len(got.msg))
    finally:
        log.close()
    per_actor = {}
    rates = []
    backpressure = 0.0
    resent = acted = 0
    for aid in actor_ids:
        path = folder / f"actor-{aid}.json"
        try:
            st = json.loads(path.read_text())["stats"]
        except (OSError, ValueError, KeyError) as e:
            raise PporError(f"bench fleet: actor {aid} left no final record {path} ({e})") from None
        a_steps, a_acked = int(st["steps"]), int(st.get("acked_rows", 0))
        a_wall = float(st.get("wall_s", NAN))
        rate = a_steps / a_wall if a_wall > 0 else NAN
        rates.append(rate)
        backpressure += float(st.get("backpressure_wait_s", 0.0))
        resent += int(st.get("resent", 0))
        acted += a_steps
        mine = sum(n for (a, _), n in stored.items() if a == aid)
        per_actor[aid] = {"steps": a_steps, "steps_per_s": rate, "acked_rows": a_acked,
                          "stored_rows": mine}  # fmt: skip
    return {
        "collection_steps_per_s": sum(rates),
        "rows_acted": acted,
        "rows_made": audit["rows_reached_outbox"],
        "rows_acked": audit["rows_acked"],
        "rows_stored": audit["rows_stored"],
        "rows_lost": audit["acked_rows_lost"],
        "acked_chunks_not_in_audit": audit["acked_chunks_not_in_audit"],
        "rows_duplicated": audit["rows_stored_twice"],
        "rows_stored_not_made": audit["rows_stored_not_made"],
        "rows_stored_differ": audit["rows_stored_differ"],
        "rows_unacked_at_exit": acted - audit["rows_acked"],
        "chunks_resent": resent,  # resends the server had to recognise as duplicates
        "backpressure_wait_s": backpressure,
        "by_actor": per_actor,
    }


def render_table(payload: dict[str, Any]):  # type: ignore[no-untyped-def]
    """One column per fleet size, one row per figure (fits a terminal for any N list)."""
    from rich.table import Table

    from ppor.service.status import fmt

    table = Table(
        title=f"ppor bench fleet: clock {payload['clock']}, {payload['variant']}, "
        f"{payload['steps']} transitions per size, batch {payload['batch_size']}, "
        f"{payload.get('cores')} cores"
    )
    table.add_column("actors")
    for r in payload["runs"]:
        table.add_column(str(r["actors"]), justify="right")
    for key, label in ROWS:
        table.add_row(label, *(fmt(r.get(key)) for r in payload["runs"]))
    return table


ROWS = (
    ("collection_steps_per_s", "collection steps/s (sum of actors)"),
    ("learner_transitions_per_s", "transitions/s the learner consumes"),
    ("learner_iterations", "learner iterations"),
    ("learner_iteration_s_median", "learner iteration s (median)"),
    ("weights_lag_median", "weights lag, versions (median)"),
    ("weights_lag_max", "weights lag, versions (max)"),
    ("row_lag_max", "row lag at the learner, iterations (max)"),
    ("rows_acted", "rows acted"),
    ("rows_acked", "rows acknowledged"),
    ("rows_stored", "rows stored"),
    ("rows_lost", "rows lost"),
    ("rows_duplicated", "rows duplicated"),
    ("rows_stored_not_made", "rows stored that no actor made"),
    ("rows_stored_differ", "rows stored unlike what was made"),
    ("rows_unacked_at_exit", "rows unacknowledged at exit"),
    ("chunks_resent", "chunks resent"),
    ("backpressure_wait_s", "actors held by backpressure, s"),
    ("wall_s", "wall s"),
)
