"""How the loop is paced: by a clock of its own, or by an env that paces itself.

The loop needs of its pacer a re-anchor (`start`, after a hold or a reset), the wait for
the next cycle (`wait_next`), and the pacer's own account of the latest cycle, read only
for an overrun cycle (`last_busy_ns`: its work between wake-ups; `last_late_ns`: how late
it woke after its deadline; -1: a pacer that cannot say). `clock.FastClock` and
`clock.RealtimeClock` are pacers; `EnvPaced` is the pacer of a realtime reacher or of the
real UR5 link, whose `step` already waited.
"""

from __future__ import annotations

from typing import Protocol


class Pacer(Protocol):
    """What the loop needs of a clock (see the module docstring)."""

    @property
    def last_busy_ns(self) -> int: ...

    @property
    def last_late_ns(self) -> int: ...

    def start(self) -> None: ...

    def wait_next(self) -> None: ...


class EnvPaced:
    """The pacer of an env that paces itself (realtime reacher, real UR5 link).

    `wait_next` does nothing: the env's `step` already waited. `start` re-anchors the env's
    own clock (when it has one) after a hold, so the hold is not taken for an overrun; that
    clock's account of a cycle is this pacer's (-1 without one: the UR5 link's stream).
    """

    def __init__(self, env_clock: Pacer | None = None) -> None:
        self.env_clock = env_clock

    def start(self) -> None:
        if self.env_clock is not None:
            self.env_clock.start()

    def wait_next(self) -> None:
        return None

    @property
    def last_busy_ns(self) -> int:
        return -1 if self.env_clock is None else self.env_clock.last_busy_ns

    @property
    def last_late_ns(self) -> int:
        return -1 if self.env_clock is None else self.env_clock.last_late_ns
