"""``bench fuzz`` on the real processes: every bad message on every key is refused and
counted by reason, none is applied, and no process falls over."""

from __future__ import annotations

from ppor.bench.fuzz import run_fuzz


def test_bad_input_on_every_key_is_refused_counted_and_never_applied(tmp_path) -> None:
    got = run_fuzz(seed=3, out=tmp_path / "run")
    assert got["keys"] == 9 and got["messages_sent"] > 80
    zero = ("crashes", "weights_applied", "fuzz_chunks_stored", "refusals_uncounted",
            "stops_applied", "acks_applied")  # fmt: skip
    assert {k: got[k] for k in zero} == dict.fromkeys(zero, 0), got
    # the ack check could see an applied ack: chunks were in flight, and a valid ack took them
    unacked = got["actor_unacked_and_acked_at_acks"][0]
    assert unacked > 0 and got["ack_check_sees_a_valid_ack"] == 1, got
    assert got["replayed_command_refused"] == 1
    assert got["overflow_weights_refused_actor"] == 1
    assert got["learner_kept_iterating"] == 1 and got["status_shows_refusals"] == 1
    for reason in ("malformed", "oversized", "wrong_run", "wrong_version", "non_finite"):
        assert got["refused_replay_by_reason"][f"refused.chunk.{reason}"] >= 1, reason
        assert got["refused_actor_by_reason"][f"refused.weights.{reason}"] >= 1, reason
    assert got["exit_codes_at_stop"] == {"actor": 0, "learner": 0, "replay": 0}
