"""The status board's liveness rules and rendering, and `ppor status` on a real Zenoh bus."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable

from rich.console import Console

from ppor.protocol import keys
from ppor.protocol.messages import Encoder, Receiver, Stats, decode
from ppor.protocol.transport import ZenohTransport, free_port, loopback_endpoint
from ppor.service.status import (
    DEAD,
    LIVE,
    SILENT,
    Snapshot,
    StatusBoard,
    attach,
    fleet_totals,
    fmt,
    learner_version,
    render,
    with_weights_lag,
)

RUN = "status-test"


def stats(role: str, pid: str, version: int, **values: float | int | str) -> Stats:
    return Stats(role=role, process_id=pid, weights_version=version, values=values)


def received(msg: Stats):  # type: ignore[no-untyped-def]
    payload = Encoder(RUN, f"{msg.role}/{msg.process_id}").encode(msg)
    return decode(payload, Stats)


def text_of(snapshot: Snapshot) -> str:
    console = Console(width=250, record=True, color_system=None)
    console.print(render(snapshot))
    return console.export_text()


def wait_for(cond: Callable[[], object], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def test_live_silent_dead_and_back() -> None:
    now = [100.0]
    board = StatusBoard(RUN, silent_after=5.0, clock=lambda: now[0])
    board.on_token(keys.alive(RUN, "actor", "a0"), True)
    board.on_stats(received(stats("actor", "a0", 4, cycle_p99_ms=40.2, episodes=3)))
    board.on_token(keys.alive("other-run", "actor", "zz"), True)  # another run: ignored
    board.on_token("not/a/token/key", True)
    snap = board.snapshot()
    assert [(r.role, r.pid, r.state) for r in snap.rows] == [("actor", "a0", LIVE)]
    assert snap.rows[0].weights_version == 4 and snap.rows[0].values["episodes"] == 3
    now[0] += 5.5  # no stats for more than 5 s: silent, though its token is still there
    assert board.snapshot().row("actor", "a0").state == SILENT
    board.on_stats(received(stats("actor", "a0", 5)))
    assert board.snapshot().row("actor", "a0").state == LIVE
    board.on_token(keys.alive(RUN, "actor", "a0"), False)  # token gone: dead at once
    assert board.snapshot().row("actor", "a0").state == DEAD
    board.on_token(keys.alive(RUN, "actor", "a0"), True)  # restarted with the same id
    assert board.snapshot().row("actor", "a0").state == LIVE
    # a token without stats is live for a while, then silent
    board.on_token(keys.alive(RUN, "learner", "l0"), True)
    assert board.snapshot().row("learner", "l0").state == LIVE
    now[0] += 6.0
    assert board.snapshot().row("learner", "l0").state == SILENT
    assert board.snapshot().row("learner", "l0").age_s is None


def test_render_shows_role_columns_unknown_keys_and_states() -> None:
    now = [0.0]
    board = StatusBoard(RUN, clock=lambda: now[0])
    board.on_stats(received(stats(
        "actor", "a0", 7, cycle_p99_ms=40.31, jitter_p99_ms=0.42, overruns=0, episodes=12,
        return_mean_100=-35.5, policy_version=7, weights_latency_p99_ms=12.5, steps=1200,
        cycles=1200, custom_probe=1.5,
    )))  # fmt: skip
    board.on_stats(received(stats(
        "replay", "r0", 7, size=8000, batches=4, recompute_ms=23.4, ess_frac_policy=0.61,
        ess_frac_value=0.55, chunks_accepted=40, chunks_duplicate=2, refused=1,
        buffer_version=7,
    )))  # fmt: skip
    board.on_stats(received(stats(
        "learner", "l0", 7, iteration=3, policy_loss=-0.012, value_loss=0.8, approx_kl=0.004,
        clip_fraction=0.12, updates_per_s=140.0, explained_variance=0.7, state="off-policy",
        lr_now=3e-4,
    )))  # fmt: skip
    board.on_token(keys.alive(RUN, "learner", "l0"), True)
    board.on_token(keys.alive(RUN, "learner", "l0"), False)
    out = text_of(board.snapshot())
    for word in ("actor (1)", "replay (1)", "learner (1)", "a0", "r0", "l0", "cycle p99 ms",
                 "40.3", "jitter p99 ms", "0.42", "return (100)", "-35.5", "w-latency p99 ms",
                 "recompute ms", "23.4", "ESS policy", "0.61", "duplicates", "buffer v", "KL",
                 "0.004", "clip frac", "updates/s", "off-policy", "expl. var", DEAD, LIVE,
                 "custom_probe=1.5", "lr_now=3.00e-04", "2 live", "1 dead"):  # fmt: skip
        assert word in out, word
    assert "cycles=" not in out  # a known actor key, not a detail
    assert out.index("actor (1)") < out.index("replay (1)") < out.index("learner (1)")
    assert "no process" in text_of(StatusBoard(RUN).snapshot())
    assert fmt(True) == "yes" and fmt(3) == "3" and fmt(0.12345) == "0.123" and fmt(None) == "-"


def test_board_on_zenoh_sees_stats_and_marks_dead_when_token_goes() -> None:
    ep = loopback_endpoint(free_port())
    hub = ZenohTransport.open(listen=[ep])
    proc = ZenohTransport.open(connect=[ep], mode="client")
    try:
        board = attach(hub, RUN)
        token = proc.declare_token(keys.alive(RUN, "replay", "r9"))
        enc = Encoder(RUN, "replay/r9")
        key = keys.stats(RUN, "replay", "r9")
        bad = Encoder("another-run", "replay/r9")

        def seen() -> bool:
            proc.publish(key, enc.encode(stats("replay", "r9", 2, size=10)))
            proc.publish(key, bad.encode(stats("replay", "r9", 2, size=10)))
            row = board.snapshot().row("replay", "r9")
            return row is not None and row.age_s is not None and row.token is True

        assert wait_for(seen)
        snap = board.snapshot()
        assert snap.row("replay", "r9").state == LIVE and snap.row("replay", "r9").values == {
            "size": 10
        }
        # the other run's stats are refused and counted, never shown
        assert wait_for(lambda: board.snapshot().refused >= 1)
        assert [r.pid for r in board.snapshot().rows] == ["r9"]
        token.close()
        assert wait_for(lambda: board.snapshot().row("replay", "r9").state == DEAD)
    finally:
        proc.close()
        hub.close()


def test_status_command_once_prints_the_run(tmp_path: object) -> None:
    ep = loopback_endpoint(free_port())
    hub = ZenohTransport.open(listen=[ep])
    try:
        hub.declare_token(keys.alive(RUN, "actor", "cli-a"))
        enc = Encoder(RUN, "actor/cli-a")
        cmd = [sys.executable, "-m", "ppor.cli", "status", "--run", RUN, "--connect", ep,
               "--once", "3"]  # fmt: skip
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        while p.poll() is None:
            msg = stats("actor", "cli-a", 11, cycle_p99_ms=40.1, steps=99)
            hub.publish(keys.stats(RUN, "actor", "cli-a"), enc.encode(msg))
            time.sleep(0.2)
        out = p.communicate()[0]
        assert p.returncode == 0, out
        assert "cli-a" in out and LIVE in out and "40.1" in out and "11" in out
    finally:
        hub.close()
    # with no hub it says so and fails
    r = subprocess.run(
        [*cmd[:-4], "--connect", loopback_endpoint(free_port()), "--once", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode != 0 and "no zenoh hub" in r.stdout + r.stderr


def test_board_counts_malformed_stats() -> None:
    board = StatusBoard(RUN)
    board.on_stats_payload("k", b"\x00garbage")
    assert board.snapshot().refused == 1 and isinstance(board.receiver, Receiver)


def test_a_sac_learner_shows_its_own_columns_and_a_ppo_one_not() -> None:
    board = StatusBoard(RUN, clock=lambda: 0.0)
    board.on_stats(received(stats(
        "learner", "l0", 40, state="updating", iteration=2, updates=4000, update_to_data=0.998,
        alpha=0.052, q_mean=31.4, updates_per_s=24.9, value_loss=0.4, policy_loss=-30.1,
    )))  # fmt: skip
    out = text_of(board.snapshot())
    for word in ("UTD", "0.998", "alpha", "0.052", "Q mean", "31.4", "4000", "updating"):
        assert word in out, word
    assert "update_to_data=" not in out and "KL" not in out  # columns, and no PPO blanks
    ppo = StatusBoard(RUN, clock=lambda: 0.0)
    ppo.on_stats(received(stats("learner", "l1", 3, iteration=3, approx_kl=0.01)))
    assert "UTD" not in text_of(ppo.snapshot())


def test_refusals_show_by_what_was_refused_and_why() -> None:
    board = StatusBoard(RUN, clock=lambda: 0.0)
    board.on_stats(received(stats(
        "replay", "r0", 2, size=10, refused=5, **{
            "refused.chunk.malformed": 3, "refused.control.replayed": 2,
            "refused.weights.bad_hash": 0,
        },
    )))  # fmt: skip
    out = text_of(board.snapshot())
    assert "refused chunk.malformed=3 control.replayed=2" in out
    assert "bad_hash" not in out  # a reason that never happened


def test_actor_rows_show_their_weights_lag_and_a_fleet_row_adds_them_up() -> None:
    now = [0.0]
    board = StatusBoard(RUN, clock=lambda: now[0])
    for pid, v, steps, ret, p99, unacked, overruns in (
        ("a0", 12, 1000, -30.0, 40.5, 2, 1),
        ("a1", 9, 800, -50.0, 41.5, 0, 0),
        ("a2", 4, 300, -70.0, 45.25, 5, 3),
    ):
        board.on_stats(received(stats(
            "actor", pid, v, policy_version=v, steps=steps, episodes=steps // 100,
            return_mean_100=ret, cycle_p99_ms=p99, unacked=unacked, overruns=overruns,
        )))  # fmt: skip
    board.on_token(keys.alive(RUN, "actor", "a2"), False)  # a dead actor's steps still count
    board.on_stats(received(stats("learner", "l0", 14, iteration=7)))
    snap = board.snapshot()
    rows = [with_weights_lag(r, learner_version(snap.rows)) for r in snap.rows if r.role == "actor"]
    assert [r.values["weights_lag"] for r in rows] == [2, 5, 10]
    totals = fleet_totals(rows)
    assert totals == {
        "steps": 2100, "episodes": 21, "unacked": 7, "overruns": 4, "return_mean_100": -50.0,
        "weights_lag": 10, "cycle_p99_ms": 45.25,
    }  # fmt: skip
    out = text_of(snap)
    assert "lag v" in out
    fleet = next(line for line in out.splitlines() if line.strip("│ ").startswith("fleet"))
    for cell in ("2/3 live", "2100", "21", "-50", "45.2", "10"):
        assert cell in fleet, (cell, fleet)
    assert out.index("a2") < out.index("fleet") < out.index("learner (1)")
    # one actor: no fleet row; no learner yet: no lag
    one = StatusBoard(RUN, clock=lambda: now[0])
    one.on_stats(received(stats("actor", "a0", 3, policy_version=3, steps=10)))
    out = text_of(one.snapshot())
    assert "fleet" not in out and "lag v" not in out
    assert with_weights_lag(one.snapshot().rows[0], None).values.get("weights_lag") is None
    assert fleet_totals([]) == {}


def test_details_show_only_what_is_not_zero() -> None:
    board = StatusBoard(RUN, clock=lambda: 0.0)
    board.on_stats(received(stats("learner", "l0", 1, iteration=1, custom_probe=0,
                                  sample_wait_s=0.0, other_probe=2)))  # fmt: skip
    out = text_of(board.snapshot())
    assert "other_probe=2" in out
    assert "custom_probe" not in out and "sample_wait_s" not in out


def test_ppor_runs_progress_line_gives_rate_eta_and_the_returns_at_each_quarter() -> None:
    from ppor.service.status import RunProgress

    now = [0.0]
    board = StatusBoard(RUN, clock=lambda: now[0])
    progress = RunProgress(target=1000)

    def report(t: float, steps: int, ret: float) -> None:
        now[0] = t
        board.on_stats(received(stats("learner", "l0", 1, steps=steps)))
        board.on_stats(received(stats("actor", "a0", 1, return_mean_100=ret)))
        progress.update(board.snapshot(), t)

    report(0.0, 0, -100.0)
    assert "ETA -" in progress.line().plain
    report(10.0, 300, -50.0)
    report(20.0, 600, 10.0)
    line = progress.line().plain
    assert "600 / 1,000 transitions (60.0 %)" in line and "30.0/s" in line
    assert "ETA 0:00:13" in line and "return 10.0" in line
    assert "(25 %: -50.0, 50 %: 10.0)" in line
