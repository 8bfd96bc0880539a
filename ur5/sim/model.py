"""Our own small MJCF of the UR5 (CB3), built from the DH table: capsules, no meshes.

Each DH link becomes one body whose frame is DH frame i-1 turned by its joint angle, so the
``flange`` site sits exactly at the DH flange pose and model FK equals the DH formula. Link
masses are UR's published values (MuJoCo derives inertias from the capsules). Joints are
driven by PD servos with velocity feed-forward, the way a UR joint controller tracks the
target trajectory; gravity is compensated per body, as the UR controller does. Arm geoms do
not collide: the safety box keeps the arm far from the floor, and contacts would only cost
time.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ppor.ur5.sim.kinematics import DH_A, DH_ALPHA, DH_D, LINK_MASSES

JOINT_NAMES = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow",
    "wrist_1",
    "wrist_2",
    "wrist_3",
)
# Physics step: two substeps per 8 ms controller tick.
TIMESTEP = 0.004
# Joint servo gains (N m/rad, N m s/rad), reflected rotor inertia (kg m^2) and torque limits.
SERVO_KP = (4000.0, 4000.0, 3000.0, 600.0, 600.0, 300.0)
SERVO_KV = (250.0, 250.0, 180.0, 30.0, 30.0, 15.0)
ARMATURE = (1.0, 1.0, 0.6, 0.15, 0.15, 0.08)
TORQUE_LIMIT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
LINK_RADII = (0.06, 0.054, 0.04, 0.035, 0.035, 0.03)


def _fmt(values: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(f"{float(v):.12g}" for v in values)


def _link_offset(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Position and quaternion of DH frame i within frame i-1 turned by theta_i."""
    pos = np.array([DH_A[i], 0.0, DH_D[i]])
    half = DH_ALPHA[i] / 2.0
    quat = np.array([math.cos(half), math.sin(half), 0.0, 0.0])
    return pos, quat


def build_mjcf() -> str:
    """The UR5 MJCF as a string: world = the controller's base frame (DH base turned by pi)."""
    body_xml = ""
    closing = ""
    for i in range(6):
        indent = "  " * (i + 2)
        if i == 0:
            pos, quat = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])  # Rz(pi)
        else:
            pos, quat = _link_offset(i - 1)
        end, _ = _link_offset(i)
        body_xml += (
            f'{indent}<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" '
            f'gravcomp="1">\n'
            f'{indent}  <joint name="{JOINT_NAMES[i]}" axis="0 0 1" armature="{ARMATURE[i]}" '
            f'damping="0.5"/>\n'
            f'{indent}  <geom type="capsule" fromto="0 0 0 {_fmt(end)}" size="{LINK_RADII[i]}" '
            f'mass="{LINK_MASSES[i]}" rgba="0.6 0.65 0.7 1"/>\n'
        )
        closing = f"{indent}</body>\n" + closing
        if i == 5:
            end_pos, end_quat = _link_offset(5)
            body_xml += (
                f'{indent}  <site name="flange" pos="{_fmt(end_pos)}" quat="{_fmt(end_quat)}" '
                f'size="0.01" rgba="1 0.3 0.1 1"/>\n'
            )
    actuators = "".join(
        f'    <position name="servo_{name}" joint="{name}" kp="{SERVO_KP[i]}" '
        f'kv="{SERVO_KV[i]}" ctrllimited="false" forcelimited="true" '
        f'forcerange="{-TORQUE_LIMIT[i]} {TORQUE_LIMIT[i]}"/>\n'
        for i, name in enumerate(JOINT_NAMES)
    )
    return f"""<mujoco model="ur5_cb3_dh">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.05" rgba="0.3 0.3 0.3 1"/>
    <geom name="base" type="cylinder" pos="0 0 0.04" size="0.075 0.04" rgba="0.2 0.2 0.25 1"/>
{body_xml}{closing}    <body name="target" mocap="true" pos="0 0 0.8">
      <geom type="sphere" size="0.02" rgba="0.1 0.9 0.2 0.6"/>
      <site name="target" size="0.005"/>
    </body>
  </worldbody>
  <actuator>
{actuators}  </actuator>
</mujoco>
"""


def load_model() -> mujoco.MjModel:
    """Compile the UR5 MJCF into a MuJoCo model."""
    return mujoco.MjModel.from_xml_string(build_mjcf())
