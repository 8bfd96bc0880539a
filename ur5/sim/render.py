"""Offscreen pictures of the simulated UR5 and its target: the reacher's ``rgb_array`` mode.

Contract: ``ArmRenderer(width, height).render(q, target_xyz)`` returns a ``(height, width, 3)``
uint8 image of the arm at joint angles ``q`` (6, rad) with the target marker at ``target_xyz``
(base frame, m), seen by a fixed camera from the side of the reacher's y–z plane that frames
the whole safety box. It poses its own copy of the MJCF (``model.py``) from those numbers
alone, so rendering never touches the physics of the arm it shows, and any backend that
reports ``q_actual`` (a real arm too) can be drawn.

It needs an OpenGL context. On a machine without a display that is ``MUJOCO_GL=osmesa``
(libosmesa6 and PyOpenGL) or ``egl``, set before mujoco is first imported; without one the
constructor raises :class:`RenderUnavailable` with the reason.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from ppor.ur5.sim.model import build_mjcf

# The free camera: from the +x side, slightly above, looking at the middle of the reach
# (the flange moves in y in [-0.3, 0.4], z in [0.5, 1.0] at x ~ -0.1; the base is at 0).
CAMERA_LOOKAT = (-0.1, 0.05, 0.6)
CAMERA_DISTANCE = 1.7
CAMERA_AZIMUTH = 165.0  # degrees about +z; 180 would look straight along -x
CAMERA_ELEVATION = -12.0
# Visual-only additions to the physics MJCF: a sky, a checker floor, the offscreen size.
_VISUALS = """  <visual>
    <global offwidth="{w}" offheight="{h}"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.85" rgb2="0.1 0.12 0.15"
      width="32" height="192"/>
    <texture name="checker" type="2d" builtin="checker" rgb1="0.55 0.56 0.58"
      rgb2="0.45 0.46 0.48" width="64" height="64"/>
    <material name="floor" texture="checker" texrepeat="8 8"/>
  </asset>
"""


class RenderUnavailable(RuntimeError):
    """No OpenGL context can be made here (no display, no OSMesa/EGL, or no PyOpenGL)."""


class ArmRenderer:
    """One offscreen renderer of the UR5 model; reuse it for every frame of an episode."""

    def __init__(self, width: int = 320, height: int = 240) -> None:
        if width < 1 or height < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.model = mujoco.MjModel.from_xml_string(render_mjcf(self.width, self.height))
        # No shadows: under OSMesa the shadow pass costs 3-4x the rest of a 320x240 frame.
        self.model.light_castshadow[:] = False
        self.data = mujoco.MjData(self.model)
        renderer_type = getattr(mujoco, "Renderer", None)
        if renderer_type is None:  # mujoco could not import its GL context (e.g. no PyOpenGL)
            raise RenderUnavailable(_hint("mujoco has no OpenGL renderer here"))
        try:
            self._renderer = renderer_type(self.model, self.height, self.width)
        except Exception as exc:  # no display, no OSMesa/EGL library
            raise RenderUnavailable(_hint(f"{type(exc).__name__}: {exc}")) from exc
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = CAMERA_LOOKAT
        cam.distance = CAMERA_DISTANCE
        cam.azimuth = CAMERA_AZIMUTH
        cam.elevation = CAMERA_ELEVATION
        self.camera = cam

    def render(self, q: Sequence[float], target_xyz: Sequence[float]) -> np.ndarray:
        """The picture of the arm at ``q`` with the target at ``target_xyz``."""
        d = self.data
        d.qpos[:] = np.asarray(q, dtype=float)
        d.mocap_pos[0] = np.asarray(target_xyz, dtype=float)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        self._renderer.update_scene(d, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        """Free the GL context."""
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            renderer.close()
            self._renderer = None


def render_mjcf(width: int = 640, height: int = 480) -> str:
    """The physics MJCF with visual-only extras: sky, lit checker floor, a larger target."""
    xml = build_mjcf()
    visuals = _VISUALS.format(w=max(width, 640), h=max(height, 480))
    xml = xml.replace("  <worldbody>\n", visuals + "  <worldbody>\n", 1)
    xml = xml.replace(
        '<geom name="floor" type="plane" size="2 2 0.05" rgba="0.3 0.3 0.3 1"/>',
        '<geom name="floor" type="plane" size="2 2 0.05" material="floor"/>',
        1,
    )
    return xml.replace(
        '<geom type="sphere" size="0.02" rgba="0.1 0.9 0.2 0.6"/>',
        '<geom type="sphere" size="0.03" rgba="0.1 0.9 0.2 0.85"/>',
        1,
    )


def _hint(reason: str) -> str:
    return (
        f"cannot render offscreen ({reason}); on a machine without a display install "
        "libosmesa6 and PyOpenGL and set MUJOCO_GL=osmesa"
    )
