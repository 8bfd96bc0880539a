"""SenseAct's ``UR5_default`` setup: the safety box, joint limits and speeds of the reacher."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _deg(values: list[float]) -> np.ndarray:
    return np.deg2rad(np.array(values, dtype=float))


@dataclass(frozen=True)
class UR5Setup:
    """The numbers of one physical cell: where the arm may go and how fast (all SI, radians)."""

    end_effector_low: np.ndarray = field(default_factory=lambda: np.array([-0.2, -0.3, 0.5]))
    end_effector_high: np.ndarray = field(default_factory=lambda: np.array([0.2, 0.4, 1.0]))
    angles_low: np.ndarray = field(default_factory=lambda: _deg([60, -180, -120, -50, 50, 50]))
    angles_high: np.ndarray = field(default_factory=lambda: _deg([90, -60, 130, 25, 120, 175]))
    speed_max: float = 0.3
    accel_max: float = 1.0
    reset_speed_limit: float = 0.5
    q_ref: np.ndarray = field(
        default_factory=lambda: np.array(
            [1.58724391, -2.4, 1.5, -0.71790582, 1.63685572, 1.00910473]
        )
    )
    box_bound_buffer: float = 0.001
    angle_bound_buffer: float = 0.001


UR5_DEFAULT = UR5Setup()
