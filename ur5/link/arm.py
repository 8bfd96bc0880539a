"""The communicator behind :class:`~ppor.ur5.sim.arm.SimulatedArm`'s interface.

``make_ur5_reacher(arm=...)`` accepts any backend with SimulatedArm's method names, so the
UR5-2D reacher runs unchanged on a real robot or the emulator: ``tick()`` blocks until the
controller's next state packet (the controller's 125 Hz clock replaces the simulated one),
and commands go to the communicator's shared action buffer. The communicator runs in its own
process (:class:`~ppor.ur5.link.comm_process.ProcessCommunicator`, the default of
:func:`connect_ur5`) or as a thread of this one (:class:`UR5Communicator`, ``in_process``);
both have the same methods.

Faults never raise out of ``tick()``: the communicator has already sent stopj and latched a
halt. The caller reads them with :meth:`LinkArm.pop_faults` and aborts the episode; the next
reset's ``movej`` waits for the link to recover (raising :class:`LinkDown` if it does not
in time). A fatal fault (e-stop, too many protective stops) raises :class:`LinkFatal` there.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence

import numpy as np

from ppor.errors import PporError
from ppor.ur5.link.comm_process import LINK_PRIORITY, LinkState, ProcessCommunicator
from ppor.ur5.link.communicator import FaultEvent, LinkConfig, LinkError, UR5Communicator
from ppor.ur5.link.packets import RealtimeState
from ppor.ur5.sim.arm import TICK, ArmState
from ppor.ur5.sim.safety import SafetyFault

__all__ = ["Communicator", "LinkArm", "LinkDown", "LinkFatal", "connect_ur5", "to_arm_state"]

log = logging.getLogger(__name__)

Communicator = UR5Communicator | ProcessCommunicator


class LinkDown(LinkError):
    """The link did not recover in time for a reset (unreachable controller, stale stream)."""


class LinkFatal(LinkError, SafetyFault):
    """A fatal fault (e-stop, fatal safety mode, too many protective stops): stop and close."""


def to_arm_state(state: RealtimeState | LinkState) -> ArmState:
    """The fields of a realtime packet that SimulatedArm's ArmState carries."""
    return ArmState(
        time=state.time,
        q_actual=state.q_actual,
        qd_actual=state.qd_actual,
        q_target=state.q_target,
        qd_target=state.qd_target,
        tool_vector_actual=state.tool_vector_actual,
        tool_vector_target=state.tool_vector_target,
        robot_mode=state.robot_mode,
        safety_mode=state.safety_mode,
        qdd_target=state.qdd_target,
    )


_EARLY = 0.001  # s: a packet this close before a tick's time counts as that tick's


class LinkArm:
    """A UR5 (real or emulated) reached through a started communicator (process or thread)."""

    def __init__(self, communicator: Communicator, recover_timeout: float = 10.0) -> None:
        self.communicator = communicator
        self.recover_timeout = recover_timeout
        seq, state, _ = communicator.latest()
        if state is None:
            raise LinkError("the communicator has no state yet; start() it first")
        self._seq = seq
        self._state = to_arm_state(state)
        self._target = np.zeros(3)
        self._last_unlock = -math.inf
        self._due: float | None = None  # controller time the next tick is due

    # ---- commands ------------------------------------------------------------------------
    def speedj(self, qd: Sequence[float], a: float, t_min: float) -> None:
        """Set the newest velocity action; ignored while the link is halted by a fault."""
        self.communicator.speedj(qd, a, t_min)

    def stopj(self, a: float) -> None:
        self.communicator.stopj(a)

    def movej(self, q: Sequence[float], a: float = 1.4, v: float = 1.05, t: float = 0.0) -> None:
        """A reset move: first wait for the link to recover from any fault, then send it."""
        comm = self.communicator
        if comm.halted is not None and not comm.recover(self.recover_timeout):
            self._raise_if_fatal()
            raise LinkDown(f"ur5 link not recovered within {self.recover_timeout} s: {comm.halted}")
        self._raise_if_fatal()
        comm.movej(q, a, v, t)

    def _raise_if_fatal(self) -> None:
        fatal = self.communicator.fatal
        if fatal is not None:
            raise LinkFatal(f"ur5 {fatal.kind.value}: {fatal.message}")

    # ---- state ---------------------------------------------------------------------------
    def tick(self) -> ArmState:
        """Wait until the controller's clock reaches the next 8 ms tick (at most two stale
        limits): one packet at 125 Hz, four at 500 Hz, so the reacher samples the newest state
        at 125 Hz, as SenseAct does, whatever the stream's rate. Ticks are due on a fixed
        schedule of controller time, so a late wake-up does not stretch the steps after it;
        a wake-up more than a tick late (or a new controller clock) starts a new schedule."""
        comm = self.communicator
        due = self._state.time + TICK if self._due is None else self._due
        deadline = time.monotonic() + 2 * comm.config.stale_limit + TICK
        newest = None
        while (left := deadline - time.monotonic()) > 0:
            got = comm.wait_state(self._seq, left)
            if got is None:
                break
            self._seq, newest = got
            if newest.time >= due - _EARLY or newest.time < due - 2 * TICK:
                break
        if newest is not None:
            self._state = to_arm_state(newest)
            late = newest.time - due
            self._due = due + TICK if -_EARLY <= late < TICK else newest.time + TICK
        return self._state

    def state(self) -> ArmState:
        seq, state, _ = self.communicator.latest()
        if state is not None and seq != self._seq:
            self._seq, self._state = seq, to_arm_state(state)
        return self._state

    @property
    def time(self) -> float:
        return self._state.time

    # ---- targets and safety ----------------------------------------------------------------
    def set_target(self, position: Sequence[float]) -> None:
        """Remember the target (a real cell has no marker to move)."""
        p = np.asarray(position, dtype=float).reshape(-1)
        if p.shape == (2,):
            self._target[1:] = p
        elif p.shape == (3,):
            self._target[:] = p
        else:
            raise ValueError(f"target must be (y, z) or (x, y, z), got {position!r}")

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    def protective_stop(self) -> None:
        """A client cannot raise a controller's protective stop; stop the arm instead."""
        self.communicator.stopj(self.communicator.config.fault_stop_a)

    def set_safety_mode(self, mode: int) -> None:
        """Only the controller sets safety modes; a request to leave normal modes stops."""
        if int(mode) not in (1, 2):
            self.protective_stop()

    def unlock_protective_stop(self) -> bool:
        """Never blocks the control loop; True if the controller is out of the protective stop.

        With the communicator's auto-unlock (the default) the communicator already unlocks
        2 s after the stop, under SenseAct's give-up policy, so this only reports. Without
        it, this asks the dashboard, at most once a second.
        """
        comm = self.communicator
        state = comm.state()
        if comm.fatal is not None or state is None:
            return False
        if state.safety_mode in (1, 2):
            return True
        if state.safety_mode == 3 and not comm.config.auto_unlock:
            now = time.monotonic()
            if now - self._last_unlock >= 1.0:
                self._last_unlock = now
                try:
                    comm.unlock_protective_stop()
                except PporError as exc:
                    log.error("ur5 unlock failed: %s", exc)
        return False

    # ---- faults ----------------------------------------------------------------------------
    def pop_faults(self) -> list[FaultEvent]:
        """Faults since the last call: any of them aborts the current episode."""
        return self.communicator.pop_faults()

    def close(self) -> None:
        self.communicator.close()


def connect_ur5(
    host: str,
    port: int = 30003,
    dashboard_port: int = 29999,
    *,
    firmware: str | tuple[int, ...] | None = None,
    wait: float = 5.0,
    in_process: bool = False,
    link_priority: int = LINK_PRIORITY,
    **options: float | bool | str | int,
) -> LinkArm:
    """Connect to a UR controller (or the emulator) and return it as a reacher backend.

    The link runs in its own process at SCHED_FIFO ``link_priority`` (0: normal scheduling;
    no real-time priority without CAP_SYS_NICE or an rtprio limit, which it logs), so that
    nothing in this process can delay a command; ``in_process`` runs it as a thread of this
    process instead. ``options`` are :class:`LinkConfig` fields (speedj_timeout,
    stale_limit, ...). Raises LinkError with a clear message when no state arrives within
    ``wait`` seconds.
    """
    known = {f.name for f in dataclasses.fields(LinkConfig)}
    for name in options:
        if name not in known:
            raise LinkError(f"unknown ur5 link option {name!r}")
    # built in one go, so that __post_init__ checks every option (state, firmware, ...)
    where = {"host": host, "port": port, "dashboard_port": dashboard_port, "firmware": firmware}
    config = LinkConfig(**{**where, **options})  # type: ignore[arg-type]
    if in_process:
        return LinkArm(UR5Communicator(config).start(wait=wait))
    return LinkArm(ProcessCommunicator(config, rt_priority=link_priority).start(wait=wait))
