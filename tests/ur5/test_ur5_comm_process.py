"""The communicator in its own process: commands flow while the actor is blocked, stopj the
moment the actor dies, and the shared-memory records are never torn.

The emulator runs in a process of its own wherever the test process blocks its own GIL
(it would stall with it otherwise), and in this process where the actor is a child.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from multiprocessing import shared_memory
from typing import Any

import numpy as np
import pytest
from ur5_link_support import TICK, emulator, wait_for

from ppor.ipc.seqlock import SeqlockRecord
from ppor.ur5.link.arm import LinkArm, LinkFatal, connect_ur5
from ppor.ur5.link.comm_process import (
    KILLED,
    ORPHANED,
    PIPE_CLOSED,
    LinkBlock,
    ProcessCommunicator,
    ProcessWatch,
)
from ppor.ur5.link.communicator import FaultKind, LinkConfig, UR5Communicator
from ppor.ur5.link.emulator import EmulatorConfig, UR5Emulator
from ppor.ur5.sim.setups import UR5_DEFAULT

QD = [0.0, 0.1, -0.1, 0.0, 0.0, 0.0]
TIMEOUT = LinkConfig().speedj_timeout  # 0.5 s: longer than the blocks
SPAWN = multiprocessing.get_context("spawn")


# ------------------------------------------------------------------ an emulator process
def _serve_emulator(conn: Any) -> None:
    # every port free: RTDE's default (30004) is taken by another test's emulator under -n 2
    emu = UR5Emulator(EmulatorConfig(port=0, dashboard_port=0, rtde_port=0)).start()
    conn.send((emu.port, emu.dashboard_port))
    try:
        while True:
            op, since = conn.recv()
            if op == "commands":
                conn.send([(c.t, c.kind) for c in emu.commands(since)])
            else:
                return
    except EOFError:
        return
    finally:
        emu.close()


class _RemoteEmulator:
    def __init__(self, conn: Any, port: int, dashboard_port: int) -> None:
        self.conn, self.port, self.dashboard_port = conn, port, dashboard_port

    def commands(self, since: float) -> list[tuple[float, str]]:
        self.conn.send(("commands", since))
        return self.conn.recv()


@contextlib.contextmanager
def remote_emulator() -> Iterator[_RemoteEmulator]:
    """An emulator in a process of its own (its own GIL, as a controller has)."""
    conn, child = SPAWN.Pipe()
    proc = SPAWN.Process(target=_serve_emulator, args=(child,), daemon=True)
    proc.start()
    try:
        deadline = time.monotonic() + 30
        while not conn.poll(0.1):
            assert proc.is_alive(), f"the emulator process exited ({proc.exitcode}) at start"
            assert time.monotonic() < deadline, "the emulator process did not start in 30 s"
        yield _RemoteEmulator(conn, *conn.recv())
    finally:
        with contextlib.suppress(OSError):
            conn.send(("close", 0.0))
        proc.join(5)
        if proc.is_alive():
            proc.kill()


def _gil_holder(seconds: float) -> int:
    """How long a ``range`` to ``sum`` for about ``seconds`` in one C call, during which no
    other thread of this process runs."""
    n = 100_000
    while True:
        start = time.perf_counter()
        sum(range(n))
        took = time.perf_counter() - start
        if took > 0.05:
            return int(n * seconds / took)
        n *= 4


def _block(kind: str, n: int) -> tuple[float, float]:
    """Block this process's main thread, asleep (holding nothing) or holding the GIL."""
    start = time.monotonic()
    if kind == "gil":
        sum(range(n))
    else:
        time.sleep(0.2)
    return start, time.monotonic()


@contextlib.contextmanager
def _moving(
    kind: type[ProcessCommunicator] | type[UR5Communicator],
) -> Iterator[tuple[_RemoteEmulator, Any, int]]:
    """An emulator in its own process, a started communicator already sending speedj, and
    the loop count that holds the GIL for 0.5 s; the communicator is closed on exit."""
    with remote_emulator() as emu:
        config = LinkConfig(port=emu.port, dashboard_port=emu.dashboard_port)
        comm = kind(config).start(wait=5.0)
        n = _gil_holder(0.5)  # twice the 0.25 s needed: one CI run took half its calibration
        try:
            comm.speedj(QD)
            time.sleep(0.1)
            yield emu, comm, n
        finally:
            comm.close()


# ------------------------------------------------------------------ (a) a blocked actor
@pytest.mark.parametrize("kind", ["sleep", "gil"])
def test_commands_flow_while_the_actor_is_blocked(kind: str) -> None:
    with _moving(ProcessCommunicator) as (emu, comm, n):
        assert comm.speedj(QD)
        written = time.monotonic()
        start, end = _block(kind, n)
        assert comm.speedj(QD)  # the newest action; the actor sends nothing after it
        last = time.monotonic()
        time.sleep(TIMEOUT + 0.3)
        cmds = emu.commands(start - 0.02)
    assert end - start >= 0.15
    during = [(t, k) for t, k in cmds if start <= t <= end]
    # 125 Hz while blocked: the gaps are the emulator's and the host's jitter, not 200 ms.
    assert len(during) >= 0.7 * (end - start) / TICK
    times = [start, *(t for t, _ in during), end]
    # A link that waited for the actor would leave one gap as long as the block (>= 0.15 s);
    # a loaded host's stall is shorter (73 ms seen under load 7), and the bench counts those.
    assert max(np.diff(times)) < (end - start) / 2
    print(f"{len(during)} commands in {end - start:.3f} s, max gap {max(np.diff(times)):.4f} s")
    assert all(k == "speedj" for t, k in during if t < written + TIMEOUT - 0.01)
    after = [(t, k) for t, k in cmds if t > last]
    # On a loaded machine the block can outlast TIMEOUT: the link then rightly stops the arm
    # during it, and its stopj ticks go on until it reads the newest action. Time the stale
    # stop from there, not from a stopj the newest action had not reached yet.
    resumed = next(t for t, k in after if k == "speedj")
    stop = next(t for t, k in after if k == "stopj" and t > resumed)
    assert TIMEOUT - 0.02 <= stop - last <= TIMEOUT + 0.15  # stopj once the action is stale
    assert not any(k == "speedj" for t, k in after if t > stop)


def test_a_thread_communicator_stalls_while_the_gil_is_held() -> None:
    """The control: the same block starves a communicator thread of this process."""
    with _moving(UR5Communicator) as (emu, _, n):
        start, end = _block("gil", n)
        time.sleep(0.05)
        cmds = emu.commands(start - 0.1)
    gaps = np.diff([t for t, _ in cmds])
    assert gaps.max() >= 0.8 * (end - start)


# ------------------------------------------------------------------ (b) a killed actor
ACTOR_MB = 300  # a real actor's size (torch, zenoh, mujoco): the kernel takes 10-30 ms to
# tear down that much memory before it closes the dead process's pipes


def _actor(conn: Any, port: int, dashboard_port: int) -> None:
    """The actor side: a process communicator, a new speedj every 40 ms, until killed."""
    ballast = np.ones(ACTOR_MB * 2**20 // 8)  # noqa: F841 (touched, so resident)
    config = LinkConfig(port=port, dashboard_port=dashboard_port)
    comm = ProcessCommunicator(config).start(wait=5.0)
    conn.send((comm.block_name, comm.pid))
    while True:
        comm.speedj(QD)
        time.sleep(0.04)


def _running(pid: int) -> bool:
    """True while ``pid`` runs (an exited orphan may linger as a zombie: not running)."""
    try:
        return _state(pid) != "Z"
    except FileNotFoundError:
        return False


def test_the_link_stops_the_arm_when_the_actor_dies() -> None:
    with emulator() as emu:
        conn, child = SPAWN.Pipe()
        actor = SPAWN.Process(target=_actor, args=(child, emu.port, emu.dashboard_port))
        actor.start()
        block, link_pid = None, None
        try:
            assert conn.poll(30), "the actor process did not start"
            name, link_pid = conn.recv()
            block = LinkBlock.attach(name)
            assert emu.wait_command("speedj", time.monotonic(), 2.0) is not None
            time.sleep(0.2)
            killed = time.monotonic()
            os.kill(actor.pid, signal.SIGKILL)
            # the kill is sent by now: speedj received after this are the link's, while one
            # taken before it may have been the actor's last (a loaded host can hold this
            # process between the two clock reads for ticks on end)
            kill_sent = time.monotonic()
            actor.join(5)

            def closed() -> bool:
                status = block.read_status()
                return status is not None and status["closed"] == 1.0

            assert wait_for(closed, 5.0), "the link process did not close"
            status = block.read_status()
            assert status is not None
            cmds = emu.commands(killed)
            assert wait_for(lambda: emu.stats()["clients"] == 0, 3.0)
            assert wait_for(lambda: float(np.abs(emu.state().qd_actual).max()) < 1e-3, 1.0)
        finally:
            if actor.is_alive():
                actor.kill()
            if block is not None:
                block.shm.unlink()  # the owner was killed; the name is ours to remove
                block.close()
    assert wait_for(lambda: not _running(link_pid), 3.0), "the link process is still running"
    # What the link recorded: it saw the death at the first tick after it (or between two,
    # from the pipe) and its stopj left at once. The wall-clock bound is generous: on a
    # loaded host that tick itself may come late.
    assert status["lost_reason"] in (PIPE_CLOSED, KILLED, ORPHANED)
    lost_at, stopj_at = status["lost_at"], status["lost_stopj_at"]
    assert status["lost_tick"] - status["alive_tick"] <= 1
    assert status["alive_at"] <= lost_at
    assert killed <= lost_at < killed + 0.1
    assert 0.0 <= stopj_at - lost_at < TICK
    # What the controller received: nothing but stopj once the link's stopj arrived, and at
    # most a tick's worth of the old speedj before it.
    kinds = [c.kind for c in cmds]
    first_stop = kinds.index("stopj")
    print(
        f"reason {status['lost_reason']:.0f},"
        f" ticks {status['lost_tick'] - status['alive_tick']:.0f},"
        f" detected {1000 * (lost_at - killed):.2f} ms after the kill, stopj sent"
        f" {1000 * (stopj_at - lost_at):.3f} ms later, received"
        f" {1000 * (cmds[first_stop].t - killed):.2f} ms after the kill;"
        f" {kinds[:first_stop].count('speedj')} speedj between"
    )
    assert set(kinds[first_stop:]) == {"stopj"}
    late = [c for c in cmds[:first_stop] if c.kind == "speedj" and c.t >= kill_sent]
    assert len(late) <= 2, [round(1000 * (c.t - kill_sent), 2) for c in late]
    assert cmds[first_stop].t < killed + 0.25


def test_the_watch_sees_a_kill_at_once_and_a_stopped_process_as_alive() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        watch = ProcessWatch(proc.pid)
        assert not watch.dying()
        os.kill(proc.pid, signal.SIGSTOP)  # a stalled actor is the speedj timeout's case
        assert wait_for(lambda: _state(proc.pid) == "T", 2.0)
        assert not watch.dying()
        os.kill(proc.pid, signal.SIGKILL)
        assert watch.dying()  # at once: the kill is queued, the teardown has not begun
        proc.wait(5)
        assert watch.dying()
        watch.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rpartition(")")[2].split()[0]


# ------------------------------------------------------------------ (c) shared memory
N_RACE = 4096  # 32 KB records: a copy takes long enough for the writer to land inside it


def _write_forever(name: str, seconds: float) -> None:
    shm = shared_memory.SharedMemory(name=name)
    record = SeqlockRecord(shm.buf, 0, N_RACE)
    values = np.empty(N_RACE)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        values[:] = record.newest + 1  # every value of record k is k
        record.write(values)
    del record
    shm.close()


def _race(buf: memoryview, writer: Any, seconds: float) -> tuple[int, set[int], int, int]:
    """Read while the writer writes: (reads, record numbers seen, torn, torn unguarded)."""
    record = SeqlockRecord(buf, 0, N_RACE)
    raw = np.frombuffer(buf, np.float64)
    assert wait_for(lambda: record.newest > 0, 30.0)
    reads, numbers, torn, unguarded_torn = 0, set(), 0, 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and writer.is_alive():
        got = record.read()
        if got is not None:
            number, values = got
            reads += 1
            numbers.add(number)
            torn += int(values.min() != number or values.max() != number)
        # The same copy without the protocol, to show that the race is real.
        base = 1 + (record.newest & 1) * (3 + N_RACE) + 3
        copy = raw[base : base + N_RACE].copy()
        unguarded_torn += int(copy.min() != copy.max())
    return reads, numbers, torn, unguarded_torn


def test_racing_reader_never_sees_a_torn_record() -> None:
    shm = shared_memory.SharedMemory(create=True, size=SeqlockRecord.nbytes(N_RACE))
    writer = SPAWN.Process(target=_write_forever, args=(shm.name, 1.5), daemon=True)
    try:
        writer.start()
        reads, numbers, torn, unguarded_torn = _race(shm.buf, writer, 1.0)
        writer.join(5)
    finally:
        shm.close()
        shm.unlink()
    assert reads >= 200 and len(numbers) >= 20
    assert torn == 0
    print(f"{reads} reads of {len(numbers)} records; unguarded copies torn: {unguarded_torn}")


def test_a_writer_killed_mid_write_leaves_the_last_complete_record() -> None:
    buf = memoryview(bytearray(SeqlockRecord.nbytes(4)))
    record = SeqlockRecord(buf, 0, 4)
    assert record.read() is None
    record.write(np.full(4, 1.0))  # record 1 -> slot 1
    record.write(np.full(4, 2.0))  # record 2 -> slot 0
    words = np.frombuffer(buf, np.uint64)
    slot_version = [1, 1 + 3 + 4]
    words[slot_version[1]] += 1  # record 3 begun in slot 1, its writer killed
    number, values = record.read()
    assert number == 2 and values.tolist() == [2.0] * 4
    again = SeqlockRecord(buf, 0, 4)  # a writer that attaches continues the numbering
    again.write(np.full(4, 3.0))
    number, values = record.read()
    assert number == 3 and values.tolist() == [3.0] * 4
    words[slot_version[1]] += 1  # a read that finds no clean copy returns, it never waits
    assert record.read() is None


# ------------------------------------------------------------------ the drop-in
def test_connect_ur5_runs_the_link_in_a_process_unless_told_otherwise() -> None:
    with emulator() as emu:
        arm = connect_ur5("127.0.0.1", emu.port, emu.dashboard_port, unlock_delay=0.2)
        thread_arm = connect_ur5("127.0.0.1", emu.port, emu.dashboard_port, in_process=True)
        try:
            assert isinstance(arm.communicator, ProcessCommunicator)
            assert isinstance(thread_arm.communicator, UR5Communicator)
            thread_arm.close()
            state = arm.tick()
            np.testing.assert_allclose(state.q_actual, UR5_DEFAULT.q_ref, atol=1e-6)
            emu.raise_protective_stop()
            assert wait_for(lambda: arm.communicator.halted is not None, 1.0)
            faults = arm.pop_faults()
            assert [f.kind for f in faults] == [FaultKind.PROTECTIVE_STOP]
            assert faults[0].stop_latency is not None  # how fast: bench ur5-link
            assert not arm.communicator.speedj(QD)  # refused while halted
            since = time.monotonic()
            arm.movej(UR5_DEFAULT.q_ref, t=0.5)  # waits for the recovery, then moves
            assert arm.communicator.halted is None
            assert emu.wait_command("movej", since, 1.0) is not None
            assert arm.communicator.stats.packet_size == 1108
        finally:
            arm.close()
            thread_arm.close()


def test_a_link_process_that_dies_is_fatal_for_the_actor() -> None:
    with emulator() as emu:
        comm = ProcessCommunicator(LinkConfig(port=emu.port, dashboard_port=emu.dashboard_port))
        arm = LinkArm(comm.start(wait=5.0))
        try:
            assert comm.pid is not None
            os.kill(comm.pid, signal.SIGKILL)
            assert wait_for(lambda: comm.fatal is not None, 2.0)
            assert "link process exited" in comm.fatal.message
            assert [f.kind for f in arm.pop_faults()] == [FaultKind.DISCONNECTED]
            assert not comm.speedj(QD)
            with pytest.raises(LinkFatal, match="link process exited"):
                arm.movej(UR5_DEFAULT.q_ref, t=0.5)
        finally:
            arm.close()
