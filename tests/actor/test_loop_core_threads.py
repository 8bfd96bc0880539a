"""Issue 23, item 6: in the loop's process, only the loop keeps to the loop's core. The
stats pump, a real thread of the actor on a real shared block, moves to the bus's cores
when the process is confined to one and told them (as ``ServicePlan.loop_cpu`` starts the
actor, with ``--bus-cores``), so its system calls never delay the loop's wake-up there;
untold, it stays where it was."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

CHILD = """
import json, os, sys, time
confine = sys.argv[1] == "confined"
loop_core = max(os.sched_getaffinity(0))
rest = frozenset(os.sched_getaffinity(0) - {loop_core})
if confine:
    os.sched_setaffinity(0, {loop_core})
from ppor.actor.loop_side.stats_pump import StatsPump
from ppor.actor.shared_memory import ActorBlock
block = ActorBlock.create(3, 2, ring_rows=16)
pump = StatsPump(block, lambda: {"steps": 1}, period_s=0.01, cores=rest if confine else None)
pump.start()
time.sleep(0.3)  # it has published a few times
pump_cores = sorted(os.sched_getaffinity(pump._thread.native_id))
main_cores = sorted(os.sched_getaffinity(0))
pump.close()
block.close()
print(json.dumps({"loop_core": loop_core, "pump": pump_cores, "main": main_cores}))
"""


def run(mode: str) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", CHILD, mode], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs two cores to keep apart",
)
def test_the_stats_pump_keeps_off_the_loop_core() -> None:
    got = run("confined")
    assert got["main"] == [got["loop_core"]]  # the loop's thread keeps its core
    assert got["pump"] and got["loop_core"] not in got["pump"]
    free = run("free")  # not told: it stays on the process's cores
    assert free["pump"] == free["main"] == sorted(os.sched_getaffinity(0))
