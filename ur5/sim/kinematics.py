"""UR5 (CB3) kinematics from Universal Robots' published DH parameters.

The UR controller reports poses in its *base* frame, which is the DH base frame turned by
pi about z (x and y flipped). Every function here answers in that base frame so that the
safety box and targets of ``UR5_default`` mean what they mean on the real robot.
"""

from __future__ import annotations

import math

import numpy as np

# Standard DH parameters of the UR5 (m, rad).
DH_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
DH_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])

_D1, _D4, _D5, _D6 = (float(DH_D[i]) for i in (0, 3, 4, 5))
_A2, _A3 = float(DH_A[1]), float(DH_A[2])

# UR's published link masses (kg), shoulder link first, wrist 3 last.
LINK_MASSES = np.array([3.7, 8.393, 2.275, 1.219, 1.219, 0.1879])

# Rotation from the DH base frame to the controller's base frame: Rz(pi).
BASE_ROTATION = np.diag([-1.0, -1.0, 1.0])


def dh_matrix(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """One standard-DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward(q: np.ndarray) -> np.ndarray:
    """4x4 pose of the tool flange (DH frame 6) in the controller's base frame."""
    t = np.eye(4)
    t[:3, :3] = BASE_ROTATION
    for i in range(6):
        t = t @ dh_matrix(float(q[i]), DH_D[i], DH_A[i], DH_ALPHA[i])
    return t


def forward_xyz(q: np.ndarray | list[float]) -> tuple[float, float, float]:
    """Flange position in the base frame as floats, in closed form (hot path: no arrays)."""
    q1, q2, q3, q4, q5 = (q.tolist() if isinstance(q, np.ndarray) else list(q))[:5]
    d1, d4, d5, d6 = _D1, _D4, _D5, _D6
    c1, s1 = math.cos(q1), math.sin(q1)
    c5, s5 = math.cos(q5), math.sin(q5)
    q23 = q2 + q3
    q234 = q23 + q4
    c234, s234 = math.cos(q234), math.sin(q234)
    # Planar reach of the arm in the plane of joint 1, then the wrist offsets.
    r = _A2 * math.cos(q2) + _A3 * math.cos(q23) + d5 * s234 - d6 * c234 * s5
    lateral = d4 + d6 * c5
    x = c1 * r + s1 * lateral
    y = s1 * r - c1 * lateral
    z = d1 + _A2 * math.sin(q2) + _A3 * math.sin(q23) - d5 * c234 - d6 * s234 * s5
    return -x, -y, z  # BASE_ROTATION


def forward_position(q: np.ndarray) -> np.ndarray:
    """Flange position (3,) in the base frame (closed form of :func:`forward`)."""
    return np.array(forward_xyz(q))


def rotvec_from_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a rotation matrix, as UR's tool_vector carries it."""
    cos_angle = max(-1.0, min(1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0))
    angle = math.acos(cos_angle)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:
        # Near pi the skew part vanishes: take the axis from the symmetric part.
        k = int(np.argmax(np.diag(r)))
        axis = (r[:, k] + np.eye(3)[:, k]) / math.sqrt(2.0 * (1.0 + r[k, k]))
        return axis * angle
    return w * (angle / (2.0 * math.sin(angle)))


def tool_vector(q: np.ndarray) -> np.ndarray:
    """UR tool vector (x, y, z, rx, ry, rz) of the flange at joint angles q."""
    t = forward(q)
    return np.concatenate([t[:3, 3], rotvec_from_matrix(t[:3, :3])])
