"""Stall attribution (issue 10): the split of loop stalls into host and own, the real probe
process, overrun events from the clock, and valid JSON from the benchmarks."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

from ppor.bench.stalls import (
    StallProbe,
    StealCounter,
    attribute,
    attribution_report,
    unaccounted,
)
from ppor.clock import RealtimeClock
from ppor.errors import PporError
from ppor.finite_json import json_line

MS = 1_000_000


def test_a_stall_seen_by_both_is_host_and_one_seen_only_by_the_loop_is_own() -> None:
    probe = [(1000 * MS, 80 * MS), (5000 * MS, 4 * MS)]
    events = [
        (1010 * MS, 70 * MS),  # inside the probe's 80 ms stall: the machine stopped both
        (1085 * MS, 5 * MS),  # starts 5 ms after it ended: within the window, host
        (3000 * MS, 60 * MS),  # the probe saw nothing then: ours
        (4990 * MS, 4 * MS),  # ends 6 ms before the probe's stall: outside the window, own
    ]
    own, host = attribute(events, probe)
    assert own == [events[2], events[3]]
    assert [e for e, _ in host] == [events[0], events[1]]
    assert host[0][1] == probe[0]
    assert attribute(events, []) == (events, [])
    # a small probe stall just before the big one is not the evidence for the big one
    own, host = attribute([(1010 * MS, 70 * MS)], [(1003 * MS, 3 * MS), *probe])
    assert host == [((1010 * MS, 70 * MS), probe[0])]


def test_a_stall_met_only_by_the_loop_cores_steal_is_host_with_that_evidence() -> None:
    probe = StallProbe(watch_cpu=0, policy="SCHED_FIFO")
    probe.stalls = [(1000 * MS, 30 * MS)]
    probe.steals = [(2000 * MS, 10 * MS)]  # the counter moved by one 10 ms tick
    probe.started_ns, probe.stopped_ns = 0, 10_000 * MS
    events = [(1005 * MS, 8 * MS), (2003 * MS, 6 * MS), (3000 * MS, 6 * MS)]
    own, host = probe.explain(events)
    assert own == [events[2]]
    assert host == [(events[0], "probe", probe.stalls[0]), (events[1], "steal", probe.steals[0])]
    rep = attribution_report("overruns", events, probe)
    assert (rep["overruns_own"], rep["overruns_host"], rep["overruns_host_by_steal"]) == (1, 2, 1)
    assert rep["overruns_host_evidence_ms"][1] == {"loop": [2003.0, 6.0], "steal": [2000.0, 10.0]}
    # by chance, in 10 s: each of the 3 events spans its length + the stall's + 2 x 5 ms of
    # one 30 ms probe stall and of one 10 ms steal
    spans = sum(d for _, d in events) / MS
    expected = (spans + 3 * (30 + 10)) / 10_000 + (spans + 3 * (10 + 10)) / 10_000
    assert rep["overruns_host_by_chance_expected"] == round(expected, 3)
    assert rep["overruns_probe_policy"] == "SCHED_FIFO"
    assert unaccounted("overruns", rep, 3) is None
    assert "2 overruns attributed" in unaccounted("overruns", {**rep, "overruns_own": 0}, 3)
    # a collection overlapping the own one explains it (it stays ours)
    gc_pauses = [(2999 * MS, 3 * MS)]
    assert (
        attribution_report("overruns", events, probe, gc_pauses=gc_pauses)["overruns_own_in_gc"]
        == 1
    )
    assert attribution_report("overruns", events, probe, gc_pauses=[])["overruns_own_in_gc"] == 0


def test_the_steal_counter_reads_its_cores_eighth_number(tmp_path) -> None:
    stat = tmp_path / "stat"
    stat.write_text(
        "cpu  9 9 9 9 9 9 9 99 0 0\ncpu0 1 2 3 4 5 6 7 42 0 0\ncpu1 1 2 3 4 5 6 7 8 0 0\n"
    )
    c0, c1 = StealCounter(0, str(stat)), StealCounter(1, str(stat))
    assert (c0.read(), c1.read()) == (42, 8)
    stat.write_text(
        "cpu  9 9 9 9 9 9 9 99 0 0\ncpu0 1 2 3 4 5 6 7 45 0 0\ncpu1 1 2 3 4 5 6 7 8 0 0\n"
    )
    assert c0.read() == 45  # re-read from the start each time, as /proc/stat is
    assert StealCounter(7, str(stat)).read() is None
    assert StealCounter(0, str(tmp_path / "absent")).read() is None
    c0.close()
    c1.close()


def test_the_probe_records_a_stall_of_its_own_process() -> None:
    with StallProbe(priority=1) as probe:
        time.sleep(0.3)
        os.kill(probe._proc.pid, signal.SIGSTOP)  # what a descheduled VM does to it
        t_stop = time.perf_counter_ns()
        time.sleep(0.06)
        os.kill(probe._proc.pid, signal.SIGCONT)
        time.sleep(0.3)
    big = [(s, d) for s, d in probe.stalls if d > 40 * MS]
    assert len(big) == 1, probe.stalls
    start, dur = big[0]
    assert abs(start - t_stop) < 20 * MS and dur < 200 * MS
    # a loop stall at the same moment is the host's, with the probe's evidence
    rep = attribution_report("overruns", [(t_stop, 55 * MS)], probe)
    assert rep["overruns_host"] == 1 and rep["overruns_own"] == 0
    assert rep["overruns_host_evidence_ms"][0]["probe"][1] > 40


def test_realtime_clock_logs_each_overrun_with_its_lateness() -> None:
    clock = RealtimeClock(0.01)
    clock.start()
    clock.wait_next()
    time.sleep(0.03)  # a cycle that ran 20 ms past its deadline
    clock.wait_next()
    clock.wait_next()
    events = clock.overrun_events()
    # the long cycle is logged, at least 20 ms late; a loaded machine may add late wake-ups,
    # each past the rule's tolerance too
    assert clock.overruns == len(events) >= 1
    assert max(d for _, d in events) >= 20 * MS
    assert all(d > clock.rule.tolerance_ns for _, d in events)


def test_benchmarks_print_null_not_nan() -> None:
    line = json_line({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": -math.inf}})
    assert json.loads(line) == {"a": None, "b": [1.0, None], "c": {"d": None}}
    done = subprocess.run(
        [sys.executable, "-m", "ppor.cli", "bench", "learner", "--repeats", "1",
         "--off-epochs", "0", "--no-peers", "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr

    def refuse(token: str) -> None:
        raise AssertionError(f"{token} in benchmark JSON")

    json.loads(done.stdout.strip().splitlines()[-1], parse_constant=refuse)


def test_a_command_gap_overlapping_a_late_packet_is_the_emulators() -> None:
    from ppor.bench.ur5_link import _link_gaps

    stream = {
        # command gaps (start s, length s): one during a late packet, one with packets on time
        "gap_events_over_16ms": [[1.000, 0.020], [2.000, 0.018]],
        "packet_gap_events_late": [[1.005, 0.014]],
    }
    assert _link_gaps(stream) == 1
    assert _link_gaps({"gap_events_over_16ms": [[1.0, 0.02]]}) == 1
    assert _link_gaps({}) == 0


def test_a_stall_the_loop_cores_probe_shared_is_the_cores() -> None:
    """A stall the other core's probe missed but the loop core's own probe shared is the
    core's: both woke late together. The rest stays own."""
    probe = StallProbe(watch_cpu=0, policy="SCHED_FIFO")
    probe.stalls, probe.steals, probe.started_ns = [(1000 * MS, 30 * MS)], [], 0
    core = StallProbe(cpu=0, priority=11, policy="SCHED_FIFO")
    core.stalls, core.started_ns, core.stopped_ns = [(2000 * MS, 9 * MS)], 0, 10_000 * MS
    events = [(1005 * MS, 8 * MS), (1995 * MS, 6 * MS), (3000 * MS, 6 * MS)]
    rep = attribution_report("overruns", events, probe, core_probe=core)
    assert (rep["overruns_host"], rep["overruns_core"], rep["overruns_own"]) == (1, 1, 1)
    assert rep["overruns_core_evidence_ms"] == [
        {"loop": [1995.0, 6.0], "core_probe": [2000.0, 9.0]}
    ]
    assert rep["overruns_own_events_ms"] == [[3000.0, 6.0]]
    # one 9 ms stall in 10 s: each of the 2 candidates spans 6 + 9 + 2 x 5 ms of it
    assert rep["overruns_core_by_chance_expected"] == round(2 * 25 / 10_000, 3)
    assert "overruns_core" not in attribution_report("overruns", events, probe)


SPIN = """
import os, sys, time
os.sched_setaffinity(0, {int(sys.argv[1])})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
end = time.perf_counter() + 0.03
while time.perf_counter() < end:
    pass
"""


def _can_fifo() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (AttributeError, PermissionError, OSError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.mark.promise
@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or not _can_fifo(), reason="needs FIFO")
def test_a_loop_cannot_delay_the_probe_that_outranks_it_on_its_core() -> None:
    """The premise of the loop core's probe: a loop at FIFO 10 busy for 30 ms delays a probe
    of its own priority on its core by about that long, and one a step above not at all."""
    core = max(os.sched_getaffinity(0))
    with StallProbe(priority=10, cpu=core) as same, StallProbe(priority=11, cpu=core) as above:
        time.sleep(0.2)
        subprocess.run([sys.executable, "-c", SPIN, str(core)], check=True, timeout=30)
        time.sleep(0.2)
    assert max((d for _, d in same.stalls), default=0) >= 25 * MS
    assert max((d for _, d in above.stalls), default=0) < 25 * MS


def test_the_service_bench_gives_the_phases_of_own_overruns_only() -> None:
    from ppor.bench.service import own_phases

    probe = StallProbe(policy="SCHED_FIFO")
    probe.stalls, probe.steals = [(1000 * MS, 30 * MS)], []
    core = StallProbe(cpu=0, priority=11, policy="SCHED_FIFO")
    core.stalls = [(2000 * MS, 9 * MS)]
    events = [(1005 * MS, 45 * MS), (1995 * MS, 46 * MS), (3000 * MS, 44 * MS)]
    phases = [{"env": 44 * MS, "clock_late": k * MS} for k in (5, 6, 0)]
    assert own_phases(events, phases, probe, core) == [{"env": 44.0, "clock_late": 0.0}]
    assert len(own_phases(events, phases, probe)) == 2  # no core probe: the core one is own
    assert own_phases(events, phases[:2], probe, core) == []  # an actor without phases
    core.policy = "SCHED_OTHER"
    assert own_phases(events, phases, probe, core) == []  # no attribution, no phases


def test_a_probe_not_real_time_refuses_to_attribute() -> None:
    """A probe left to the normal scheduler stalls by itself on a loaded core: its stalls
    would pass for the host's, so nothing is split, and the report says why."""
    probe = StallProbe(policy="SCHED_OTHER")
    probe.stalls, probe.steals, probe.started_ns = [(1000 * MS, 30 * MS)], [], 0
    events = [(1005 * MS, 8 * MS), (3000 * MS, 6 * MS)]
    rep = attribution_report("overruns", events, probe, gc_pauses=[])
    assert "SCHED_OTHER" in rep["overruns_attribution_refused"]
    assert rep["overruns_own"] is rep["overruns_host"] is rep["overruns_own_in_gc"] is None
    assert len(rep["overruns_own_events_ms"]) == 2  # every event, unsplit
    assert unaccounted("overruns", rep, 2) is None
    assert "but the loop counted 300" in unaccounted("overruns", rep, 300)
    assert "latest 256" in unaccounted("overruns", rep, 300)
    fifo = StallProbe(policy="SCHED_FIFO")
    fifo.stalls = probe.stalls
    core = StallProbe(policy="SCHED_OTHER")
    rep = attribution_report("overruns", events, fifo, core_probe=core)
    assert "loop core's probe" in rep["overruns_attribution_refused"]
    assert rep["overruns_core"] is None
    # a probe whose log filled cannot explain what came after: refused too
    core.policy, core.dropped = "SCHED_FIFO", 5
    rep = attribution_report("overruns", events, fifo, core_probe=core)
    assert "5 dropped" in rep["overruns_attribution_refused"] and rep["overruns_own"] is None


@pytest.mark.promise
def test_the_probe_reports_the_policy_it_got() -> None:
    with StallProbe(priority=0) as off:  # asks for none: the normal scheduler
        pass
    assert off.policy == "SCHED_OTHER" and not off.realtime
    assert attribution_report("overruns", [], off)["overruns_own"] is None
    if not _can_fifo():
        pytest.skip("needs SCHED_FIFO (CAP_SYS_NICE)")
    with StallProbe(priority=1) as fifo:
        pass
    assert fifo.policy == "SCHED_FIFO" and fifo.realtime


def test_a_missing_actor_record_is_an_error_not_0_overruns(tmp_path) -> None:
    from ppor.bench.service import actor_record

    with pytest.raises(PporError, match="no readable actor-a0.json"):
        actor_record(tmp_path, "a0")
    (tmp_path / "actor-a0.json").write_text(json.dumps({"stats": {"overruns": 3}}))
    with pytest.raises(PporError, match="no overrun events"):
        actor_record(tmp_path, "a0")
    doc = {"stats": {"overruns": 1}, "overrun_events_ns": [[5, 6]]}
    (tmp_path / "actor-a0.json").write_text(json.dumps(doc))
    assert actor_record(tmp_path, "a0") == doc


def test_the_service_bench_says_whether_the_learner_kept_up_from_its_iteration_times(
    tmp_path,
) -> None:
    from ppor.bench.service import learner_keeps_up

    rows = "iteration,iteration_s,steps\n1,1.4,800\n2,6.7,1600\n3,2.4,2400\n"
    (tmp_path / "progress.csv").write_text(rows)
    got = learner_keeps_up(tmp_path, 32.0)
    assert got["learner_keeps_up"] and got["learner_iteration_s_max"] == 6.7
    assert got["learner_iteration_s_median"] == 2.4 and got["batch_robot_s"] == 32.0
    assert not learner_keeps_up(tmp_path, 6.0)["learner_keeps_up"]  # one iteration too long
    (tmp_path / "progress.csv").write_text("iteration,steps\n")
    assert not learner_keeps_up(tmp_path, 32.0)["learner_keeps_up"]  # no iterations: not shown
    with pytest.raises(PporError, match="no readable iteration times"):
        learner_keeps_up(tmp_path / "missing", 32.0)
