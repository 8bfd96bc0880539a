"""What a bad policy must never do to the arm, measured at every 8 ms controller tick.

The safety rules act once per 40 ms step, on the controller's commanded pose; a check of
the same numbers at the same rate could not see what they miss. :class:`SafetyMonitor`
watches the arm itself, tick by tick: how far the flange (``q_actual``) is outside the
box, the fastest joint (``qd_actual``, and the controller's ``qd_target``) against
``speed_max``, and how long the arm went without a command while a non-zero speedj drove
it, which is what starves a controller (a CB3 protective-stops; the emulator models it).
A gap during which the arm's own clock was late (a tick over 12 ms after the one before:
the emulator's process stalled, so it sent no state to answer) is kept apart: that is the
host's, and no real controller pauses so. So is a gap during which a state packet left
late (over 12 ms after the one before, :meth:`SafetyMonitor.sent`): the emulator stamps a
tick before it computes the arm's physics and builds the packet, and on a loaded host that
work alone has taken 5-6 ms, so a tick stamped on time can still reach the link late, and
the command answering it with it.

Figures are kept per phase, by the last command: ``speed`` (speedj and stopj: the policy's
actions after the safety layer, and the stops) and ``movej`` (the reset move, which by
design no safety rule checks: it takes 2 s wherever the arm starts). :class:`MonitoredArm`
feeds one from a :class:`~ppor.ur5.sim.arm.SimulatedArm` in controller time; the emulator
feeds one in wall time, from the commands as they arrive over TCP.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ppor.ur5.sim.arm import ArmState, SafetyMode, SimulatedArm
from ppor.ur5.sim.kinematics import forward_xyz
from ppor.ur5.sim.setups import UR5_DEFAULT, UR5Setup

__all__ = ["MonitoredArm", "PHASES", "PhaseFigures", "SafetyMonitor"]

PHASES = ("speed", "movej")
_MOVING = (SafetyMode.NORMAL, SafetyMode.REDUCED)


@dataclass
class PhaseFigures:
    """The worst of one phase since the last :meth:`SafetyMonitor.take`."""

    ticks: int = 0
    box_excess_m: float = 0.0  # flange distance outside the box (0 inside)
    speed_ratio: float = 0.0  # max |qd_actual| / speed_max over all six joints
    target_speed_ratio: float = 0.0  # max |qd_target| / speed_max
    commands: int = 0
    starved_max_s: float = 0.0  # longest time without a command under a non-zero speedj
    starved_over_limit: int = 0  # such gaps longer than the monitor's gap_limit_s
    # (time the gap ended, its length) of each such gap that a command ended, so that a
    # bench can hold them against the link's own record (a wait for a CPU is the host's)
    starved_events: list[tuple[float, float]] = field(default_factory=list)
    starved_max_under_limit_s: float = 0.0  # the longest gap within the limit
    # the same for gaps during which the arm's own clock was late (a tick over late_tick_s
    # after the one before): the controller itself paused, so its commands could not come
    starved_late_max_s: float = 0.0
    starved_late_over_limit: int = 0
    tick_interval_max_s: float = 0.0
    packet_interval_max_s: float = 0.0  # between state packets leaving (0: none reported)


class SafetyMonitor:
    """Accumulates :class:`PhaseFigures`; ``command`` at each command, ``observe`` per tick."""

    def __init__(
        self, setup: UR5Setup = UR5_DEFAULT, gap_limit_s: float = 0.016, late_tick_s: float = 0.012
    ) -> None:
        """``gap_limit_s``: a gap under a speedj longer than this is counted as a miss;
        ``late_tick_s``: a tick this long after the one before is the arm's own lateness."""
        self._low = tuple(float(v) for v in setup.end_effector_low)
        self._high = tuple(float(v) for v in setup.end_effector_high)
        self._inv_speed = 1.0 / float(setup.speed_max)
        self.gap_limit_s = gap_limit_s
        self._phase = "speed"
        self._last_cmd: float | None = None
        self._driving = False  # the last command is a non-zero speedj
        self._counted = False  # this gap was already counted over the limit
        self.late_tick_s = late_tick_s
        self._last_tick: float | None = None
        self._last_sent: float | None = None
        self._late = False  # a late tick since the last command
        self.figures = {p: PhaseFigures() for p in PHASES}

    def command(self, kind: str, t: float, qd: Sequence[float] | None = None) -> None:
        """A command the arm accepted at time ``t`` (s): speedj (with its ``qd``), stopj, movej."""
        if self._driving and self._last_cmd is not None:  # the gap this command ends
            f, gap = self.figures[self._phase], t - self._last_cmd
            self._gap(f, gap)
            if not self._late:
                if gap > self.gap_limit_s:
                    f.starved_events.append((t, gap))
                elif gap > f.starved_max_under_limit_s:
                    f.starved_max_under_limit_s = gap
        self._phase = "movej" if kind == "movej" else "speed"
        self.figures[self._phase].commands += 1
        self._last_cmd = t
        self._driving = kind == "speedj" and qd is not None and any(v != 0.0 for v in qd)
        self._counted = self._late = False

    def observe(self, state: ArmState, t: float) -> None:
        """One controller tick's state, at time ``t`` (s, the clock of ``command``)."""
        f = self.figures[self._phase]
        f.ticks += 1
        if self._last_tick is not None:
            interval = t - self._last_tick
            if interval > f.tick_interval_max_s:
                f.tick_interval_max_s = interval
            if interval > self.late_tick_s:
                self._late = True
        self._last_tick = t
        x, y, z = forward_xyz(state.q_actual)
        lo, hi = self._low, self._high
        excess = max(lo[0] - x, x - hi[0], lo[1] - y, y - hi[1], lo[2] - z, z - hi[2], 0.0)
        if excess > f.box_excess_m:
            f.box_excess_m = excess
        ratio = float(np.abs(state.qd_actual).max()) * self._inv_speed
        if ratio > f.speed_ratio:
            f.speed_ratio = ratio
        ratio = float(np.abs(state.qd_target).max()) * self._inv_speed
        if ratio > f.target_speed_ratio:
            f.target_speed_ratio = ratio
        if self._driving and self._last_cmd is not None and state.safety_mode in _MOVING:
            self._gap(f, t - self._last_cmd)  # a gap still open: no command came at all

    def sent(self, t: float) -> None:
        """A state packet left for the link at time ``t``: the tick the link can answer.

        A packet over ``late_tick_s`` after the one before is the arm's own lateness, as a
        late tick is: the command answering it cannot come sooner."""
        if self._last_sent is not None:
            interval = t - self._last_sent
            f = self.figures[self._phase]
            if interval > f.packet_interval_max_s:
                f.packet_interval_max_s = interval
            if interval > self.late_tick_s:
                self._late = True
        self._last_sent = t

    def _gap(self, f: PhaseFigures, gap: float) -> None:
        if self._late:
            f.starved_late_max_s = max(f.starved_late_max_s, gap)
        elif gap > f.starved_max_s:
            f.starved_max_s = gap
        if gap > self.gap_limit_s and not self._counted:
            if self._late:
                f.starved_late_over_limit += 1
            else:
                f.starved_over_limit += 1
            self._counted = True

    def take(self) -> dict[str, dict[str, Any]]:
        """The figures so far, by phase, and start afresh (the current gap carries on)."""
        out = {p: asdict(f) for p, f in self.figures.items()}
        self.figures = {p: PhaseFigures() for p in PHASES}
        return out


class MonitoredArm(SimulatedArm):
    """A SimulatedArm that shows every tick and every accepted command to a monitor, in
    controller time. ``advance(n)`` ticks one by one (slower than the plain arm's fast path,
    and the same motion)."""

    def __init__(self, monitor: SafetyMonitor, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.monitor = monitor

    def speedj(self, qd: Sequence[float], a: float, t_min: float) -> None:
        super().speedj(qd, a, t_min)
        if self._may_move():
            self.monitor.command("speedj", self.time, [float(v) for v in qd])

    def stopj(self, a: float) -> None:
        super().stopj(a)
        if self._may_move():
            self.monitor.command("stopj", self.time)

    def movej(self, q: Sequence[float], a: float = 1.4, v: float = 1.05, t: float = 0.0) -> None:
        super().movej(q, a, v, t)
        if self._may_move():
            self.monitor.command("movej", self.time)

    def tick(self) -> ArmState:
        state = super().tick()
        self.monitor.observe(state, self.time)
        return state

    def advance(self, n: int) -> ArmState:
        state = self.state()
        for _ in range(n):
            state = self.tick()
        return state
