"""Choose a headless OpenGL backend for MuJoCo before MuJoCo is imported.

MuJoCo's Python bindings read ``MUJOCO_GL`` once, when ``mujoco`` is first
imported, and on Linux fall back to GLFW, which needs a display. The Meta-World
envs render offscreen, so this module picks ``egl`` (hardware or Mesa's
software EGL, shipped by ``libegl1`` + ``libegl-mesa0``) and falls back to
``osmesa`` (``libosmesa6``) when no EGL library is found. A value the user set
is never overridden.

It lives outside `pfd_gym.envs` so that the lerobot plugin can set the default for lerobot's own
MuJoCo envs (``--env.type=metaworld``, ...) without importing Meta-World.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
import warnings

#: Backends tried in order when ``MUJOCO_GL`` is unset, with the shared library
#: that each one loads.
_CANDIDATES = (("egl", "EGL"), ("osmesa", "OSMesa"))


def choose_mujoco_gl() -> str | None:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) if unset; return the backend.

    Returns the backend in effect, or ``None`` when nothing headless was found
    (MuJoCo then uses GLFW, which works only with a display).
    """
    current = os.environ.get("MUJOCO_GL")
    if current:
        return current
    if not sys.platform.startswith("linux"):
        return None  # macOS (cgl) and Windows (wgl) pick a working default.
    if "mujoco" in sys.modules:
        # Too late: mujoco already chose GLFW. Say so instead of failing later
        # with an obscure GLFW error.
        warnings.warn(
            "mujoco was imported before pfd_gym.envs with MUJOCO_GL unset; offscreen "
            "rendering may fail without a display. Set MUJOCO_GL=egl (or osmesa) "
            "before importing mujoco.",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    for backend, library in _CANDIDATES:
        if ctypes.util.find_library(library):
            os.environ["MUJOCO_GL"] = backend
            # PyOpenGL must agree with MuJoCo's context type.
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    return None
