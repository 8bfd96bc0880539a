"""Issue 24, section 3: the actor's bus process keeps to the cores the actor may use (an
outer ``taskset``), never to one outside them, unless told ``--bus-cores``. A real bus
process, connected to a real loopback hub, under a restricted affinity."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from ppor.cores import format_cores, usable_cores

CHILD = """
import json, os, sys, threading, time
os.sched_setaffinity(0, {int(sys.argv[1])})  # as `taskset -c N ppor actor` starts it
from ppor.actor.loop_side.bus_handle import BusProcess
from ppor.actor.options import ActorOptions
from ppor.actor.shared_memory import ActorBlock
from ppor.protocol.transport import ZenohTransport, free_port
endpoint = f"tcp/127.0.0.1:{free_port()}"
hub = ZenohTransport.open(listen=[endpoint], mode="router")
opts = ActorOptions(run="cores", connect=[endpoint], bus_cores=sys.argv[2] or None)
block = ActorBlock.create(3, 2, ring_rows=16)
bus = BusProcess(opts, "c0", block, time.monotonic()).start()
bus.wait_ready(threading.Event())  # connected: zenoh's threads are all there
threads = {t: sorted(os.sched_getaffinity(int(t))) for t in os.listdir(f"/proc/{bus.pid}/task")}
bus.close()
block.close()
hub.close()
print(json.dumps({"bus": sorted({tuple(c) for c in threads.values()}), "n": len(threads)}))
"""


def bus_thread_cores(core: int, bus_cores: str = "") -> list[list[int]]:
    """The distinct core sets of the bus process's threads, its actor kept to `core`."""
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(core), bus_cores],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["n"] > 1  # zenoh's threads, not only the main one
    return got["bus"]


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs affinity")
def test_the_bus_keeps_to_the_actors_cores() -> None:
    core = min(usable_cores())
    assert bus_thread_cores(core) == [[core]]


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(usable_cores()) < 2,
    reason="needs two cores to keep apart",
)
def test_bus_cores_place_the_bus_off_the_loops_core() -> None:
    core = max(usable_cores())
    rest = usable_cores() - {core}
    assert bus_thread_cores(core, format_cores(rest)) == [sorted(rest)]


def test_core_lists_read_and_write_alike() -> None:
    from ppor.cores import parse_cores
    from ppor.errors import PporError

    assert parse_cores("0", "--bus-cores") == {0}
    assert format_cores({0, 1, 2, 5}) == "0-2,5"
    assert parse_cores(format_cores(usable_cores()), "x") == usable_cores()
    for bad in ("", "a", "2-1", "-1", str(10**6)):
        with pytest.raises(PporError, match="--bus-cores"):
            parse_cores(bad, "--bus-cores")
