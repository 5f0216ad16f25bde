"""Fast offscreen rendering of a Meta-World scene from a configurable camera.

Meta-World's own rendering is slow headless (about 7 frames/s at any size) because
of its 4096-pixel shadow map and 4x multisampling; with both off a frame at
64-128 px takes a few milliseconds. The camera is a MuJoCo *free* camera
described by a `CameraPose` (look-at point, distance, azimuth, elevation), so a
shift can move it without editing the model's cameras.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraPose:
    """A MuJoCo free camera: it looks at `lookat` from `distance` metres away.

    `azimuth` and `elevation` are in degrees (MuJoCo's convention: azimuth -90
    looks along -y, i.e. from the far side of the table towards the robot;
    negative elevation looks down). `fovy` is the vertical field of view.
    """

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float
    fovy: float = 45.0

    def moved(self, **changes: float | Sequence[float]) -> CameraPose:
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)


#: Camera presets. "oblique" (the default) looks over the robot's right
#: shoulder at the table area where Meta-World places objects, so it sees the
#: sides of drawers, doors, buttons and handles that face the robot, and the arm
#: enters from the left instead of covering them. "front" faces the robot from
#: beyond the table (objects large and centred, but their robot-facing handles
#: and buttons are hidden). "top" looks straight down.
CAMERAS: dict[str, CameraPose] = {
    "oblique": CameraPose(lookat=(0.0, 0.74, 0.08), distance=1.15, azimuth=140.0, elevation=-48.0),
    "front": CameraPose(lookat=(0.0, 0.72, 0.08), distance=1.15, azimuth=-90.0, elevation=-50.0),
    "top": CameraPose(lookat=(0.0, 0.7, 0.0), distance=1.3, azimuth=-90.0, elevation=-89.0),
}


def camera_pose(camera: str | CameraPose) -> CameraPose:
    """Resolve a preset name (or pass a `CameraPose` through)."""
    if isinstance(camera, CameraPose):
        return camera
    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; valid cameras: {', '.join(CAMERAS)}")
    return CAMERAS[camera]


def prepare_model_for_fast_rendering(model: mujoco.MjModel, width: int, height: int) -> None:
    """Turn off shadows and multisampling and size the offscreen buffer.

    Must run before the rendering context is created: MuJoCo allocates the
    shadow map and the multisample buffer when it builds the context.
    """
    model.vis.quality.offsamples = 0
    model.vis.quality.shadowsize = 0
    model.light_castshadow[:] = 0
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)


class FastRenderer:
    """Render RGB frames of `model` at `height` x `width` from a `CameraPose`."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int) -> None:
        prepare_model_for_fast_rendering(model, width, height)
        self._model = model
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as err:  # GL setup errors come in many types
            import os

            raise RuntimeError(
                f"could not create a MuJoCo offscreen renderer with MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL')!r} ({err}). Headless Linux needs EGL "
                "(apt packages libegl1 libegl-mesa0) or OSMesa (libosmesa6, then "
                "MUJOCO_GL=osmesa), set before mujoco is imported."
            ) from err
        scene = self._renderer.scene
        # Shadows and reflections cost a pass each; images do not need them.
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE

    def render(self, data: mujoco.MjData, pose: CameraPose) -> np.ndarray:
        """One uint8 (height, width, 3) frame of `data` seen from `pose`."""
        cam = self._camera
        cam.lookat[:] = pose.lookat
        cam.distance = pose.distance
        cam.azimuth = pose.azimuth
        cam.elevation = pose.elevation
        # A free camera's field of view is the model's global fovy.
        self._model.vis.global_.fovy = pose.fovy
        self._renderer.update_scene(data, camera=cam)
        return self._renderer.render()

    def upload_texture(self, texid: int) -> None:
        """Send a texture whose `model.tex_data` changed to the GPU context."""
        ctx = self._renderer._gl_context  # noqa: SLF001 - mujoco keeps it private
        if ctx is not None:
            ctx.make_current()
        mujoco.mjr_uploadTexture(self._model, self._renderer._mjr_context, texid)  # noqa: SLF001

    def close(self) -> None:
        """Free the GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
