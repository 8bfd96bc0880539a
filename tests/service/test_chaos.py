"""``bench chaos`` on the real processes: one SIGKILL of each role at seeded random moments,
and every promise read off the audit is 0."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np

from ppor.bench.chaos import audit_learner, audit_rows, run_campaign, schedule
from ppor.protocol.chunk_log import ChunkLog

ZERO = (
    "acked_rows_lost", "acked_chunks_not_in_audit", "rows_stored_twice", "rows_stored_not_made",
    "rows_stored_differ", "batch_digest_mismatches", "batches_skipped", "optimiser_steps_wrong",
    "crashes", "actor_held_s_at_learner_kills", "actor_held_s_at_replay_kills",
    "rows_never_acked_lost_mid_session", "rows_reached_outbox_not_made",
    "rows_not_sent_at_a_clean_stop", "actor_sessions_without_a_count",
)  # fmt: skip
# The actor never waits for a killed learner or replay server (held 0 s). Its overruns in
# those windows are timing, which the shared test machine can disturb: `ppor bench chaos`
# reports them (docs/results/faults.md), this test does not assert them.


def test_the_schedule_kills_every_role_before_any_twice_and_is_seeded() -> None:
    a = schedule(np.random.default_rng(4), 7, 300.0)
    assert sorted(k.role for k in a[:3]) == ["actor", "learner", "replay"]
    assert [k.at_s for k in a] == sorted(k.at_s for k in a) and a[0].at_s >= 45.0
    assert all(b.at_s - c.at_s >= 8.0 for b, c in zip(a[1:], a, strict=False))
    assert [(k.role, k.at_s) for k in a] == [
        (k.role, k.at_s) for k in schedule(np.random.default_rng(4), 7, 300.0)
    ]


def test_a_kill_of_each_process_loses_no_acked_row_and_the_learner_resumes(tmp_path) -> None:
    got = run_campaign(
        kills=3, seconds=60.0, seed=2, clock="realtime", batch_size=100, out=tmp_path / "run"
    )
    assert (got["kills_learner"], got["kills_replay"], got["kills_actor"]) == (1, 1, 1)
    nonzero = {k: got[k] for k in ZERO if got[k] != 0}
    assert not nonzero, (nonzero, got["crash_lines"], got["kills"])
    assert got["rows_acked"] > 300 and got["rows_stored"] >= got["rows_acked"]
    assert got["batches_consumed"] >= 2
    assert got["learner_resumes_said"] == got["learner_restarts"] == 1
    # a resume breaks the chain of optimiser steps once at most: every other row is checked
    assert got["optimiser_rows_unchecked"] <= got["learner_restarts"]
    # rows never acknowledged are lost only as the tail of a killed actor session
    assert got["sessions_with_rows_lost"] <= got["kills_actor"]
    assert got["rows_never_acked_lost"] == got["rows_lost_with_a_killed_actor"]
    # every row the loops made (their own count) is acked, stored without an ack, lost in
    # flight by a killed session, or taken by the kill before it reached the outbox
    assert 1 <= got["actor_sessions_killed"] <= got["kills_actor"]
    for r in got["actor_sessions"]:
        assert r["made_exact"] and 0 <= r["taken_by_kill_in_ring"] <= r["taken_by_kill"], r
        parts = r["acked"] + r["stored_without_ack"] + r["lost_in_flight"] + r["taken_by_kill"]
        assert r["made"] == parts, r
    assert got["exit_codes_at_stop"] == {"learner": 0, "replay": 0, "actor": 0}

    # the audit sees what it is there to see: a chunk stored twice, a lost acked chunk,
    # a batch the learner did not get as the log has it, an optimiser that restarted
    run = tmp_path / "run"
    bad = tmp_path / "bad"
    shutil.copytree(run, bad)
    log = bad / "replay" / "chunks.log"
    payloads = list(ChunkLog(log, fsync=False).replay())
    keep = ChunkLog(log.with_suffix(".new"), fsync=False)
    for p in payloads[:-1] + [payloads[0]]:  # the last chunk lost, the first one twice
        keep.append(p)
    keep.close()
    log.with_suffix(".new").replace(log)
    rows = audit_rows(bad, got_run_id(run))
    assert rows["rows_stored_twice"] > 0 and rows["acked_rows_lost"] > 0
    with open(bad / "progress.csv") as fh:
        table = list(csv.DictReader(fh))
    table[-1]["opt_steps"] = "3"
    table[0]["batch_digest"] = "0" * 32
    with open(bad / "progress.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    shutil.copy(run / "replay" / "chunks.log", log)
    learner = audit_learner(bad, got_run_id(run), 100)
    assert learner["optimiser_steps_wrong"] == 1 and learner["batch_digest_mismatches"] == 1
    its = [int(r["iteration"]) for r in table]
    i = next(i for i in range(1, len(its) - 1) if its[i - 1] + 1 == its[i] == its[i + 1] - 1)
    with open(bad / "progress.csv", "w", newline="") as fh:  # a row gone: the next unchecked
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table[:i] + table[i + 1 :])
    gap = audit_learner(bad, got_run_id(run), 100)
    assert gap["optimiser_rows_unchecked"] == got["optimiser_rows_unchecked"] + 1


def got_run_id(folder) -> str:
    return json.loads((folder / "run.json").read_text())["run"]
