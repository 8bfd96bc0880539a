"""A network partition of the actor from its hub (``bench partition``'s TCP cut), healed:
the actor acts on through it, status shows it, and rollouts and weights come back."""

from __future__ import annotations

import socket

from ppor.bench.partition import TcpCut, run_partitions


def test_the_cut_drops_connections_refuses_new_ones_and_heals() -> None:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    cut = TcpCut(server.getsockname()[1])
    try:
        c = socket.create_connection(("127.0.0.1", cut.port), timeout=2)
        s, _ = server.accept()
        c.sendall(b"ping")
        assert s.recv(4) == b"ping"
        cut.cut()
        s.settimeout(2)
        assert s.recv(4) == b""  # the far side sees the link go
        late = socket.create_connection(("127.0.0.1", cut.port), timeout=2)
        late.settimeout(2)
        assert late.recv(4) == b""  # refused while cut
        cut.heal()
        again = socket.create_connection(("127.0.0.1", cut.port), timeout=2)
        s2, _ = server.accept()
        again.sendall(b"back")
        assert s2.recv(4) == b"back"
    finally:
        cut.close()
        server.close()


def test_a_partitioned_actor_acts_on_and_its_rollouts_and_weights_come_back(tmp_path) -> None:
    # 12 s: longer than an episode and its reset (7.5 s), so a chunk is made in the cut
    got = run_partitions([12.0], tmp_path / "run")
    (cut,) = got["cuts"]
    # it kept acting at its rate through the cut, with the weights it had, never held
    # (the expected count is rough: the rate over the last 20 s, resets included)
    assert cut["actor_steps_over_cut"] >= 0.5 * cut["actor_steps_expected"] > 0, cut
    assert cut["actor_held_s_over_cut"] == 0, cut
    # its overruns over the cut are measured (not NaN) but not asserted: they are timing,
    # which a loaded machine disturbs, and `ppor bench partition` reports them
    assert cut["actor_overruns_over_cut"] >= 0, cut
    assert cut["status_dead_s"] >= 3.0, cut  # the console showed the partition
    # it kept what it could not deliver, and resent it (how many are still unacked when the
    # first Stats after the heal come depends on whether the resends beat them)
    assert cut["actor_resent_over_cut"] > 0, cut
    for back in ("stats_back_after_s", "weights_back_after_s", "rollouts_delivered_after_s"):
        assert cut[back] == cut[back] and cut[back] < 60, (back, cut)  # not NaN: it came back
    assert got["acked_rows_lost"] == 0 and got["rows_stored_twice"] == 0
    assert got["exit_codes_at_stop"] == {"actor": 0, "learner": 0, "replay": 0}
