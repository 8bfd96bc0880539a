"""The UR controller's own safety checks, which protective-stop the arm: one definition for
the simulated arm (in controller time) and the emulator (in wall time).

A CB3 protective-stops the arm when

- it is starved of commands while moving under speedj: no speedj or stopj for more than
  ``starve_limit`` while a non-zero speedj is active and a joint moves faster than
  ``moving_speed`` (a one-line speedj program would have ended; SenseAct's link re-sends);
- a joint is beyond its limit and moving further out.

Checks are of the arm's own state (``q_actual``, ``qd_actual``), after the tick, so what a
bad policy does to the arm is counted where it happens, whatever the task's rules did.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ppor.ur5.sim.setups import UR5_DEFAULT

LIMIT_PRESETS = ("physical", "ur5-default")
_OUTWARD_SPEED = 1e-3  # rad/s: slower than this a joint past its limit is at rest on it


def joint_limits(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Joint limits (rad) by preset name.

    ``physical``: the UR5's +-2 pi on every joint. ``ur5-default``: SenseAct's UR5_default
    limits on the 2-D reacher's joints (1 and 2) and +-2 pi elsewhere; the other joints sit at
    q_ref, whose shoulder-pan angle is outside UR5_default's pan limits by design.
    """
    low, high = np.full(6, -2 * np.pi), np.full(6, 2 * np.pi)
    if name == "physical":
        return low, high
    if name == "ur5-default":
        for j in (1, 2):
            low[j], high[j] = UR5_DEFAULT.angles_low[j], UR5_DEFAULT.angles_high[j]
        return low, high
    raise ValueError(f"unknown joint-limit preset {name!r} ({', '.join(LIMIT_PRESETS)})")


@dataclass(frozen=True)
class ControllerSafety:
    """The checks, with the limits of one controller."""

    limits: str = "physical"
    starve_limit: float = 0.2  # s without a command while moving under speedj
    moving_speed: float = 0.05  # rad/s: faster than this counts as moving
    _bounds: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_bounds", joint_limits(self.limits))

    def violation(self, q: np.ndarray, qd: np.ndarray, starved_s: float | None) -> str | None:
        """Why the controller stops the arm now, or None. ``starved_s``: the time since the
        last motion command while a non-zero speedj is active (None: none is)."""
        if starved_s is not None and starved_s > self.starve_limit:
            if float(np.abs(qd).max()) > self.moving_speed:
                return f"starved of commands for {starved_s:.3f} s while moving"
        low, high = self._bounds
        outward = ((q < low) & (qd < -_OUTWARD_SPEED)) | ((q > high) & (qd > _OUTWARD_SPEED))
        if outward.any():
            joint = int(np.flatnonzero(outward)[0])
            return f"joint {joint} at {q[joint]:.4f} rad beyond its limit"
        return None
