"""Headless offscreen rendering: one GL context per process, one MjrContext per model.

A GL context only works in the thread (process) that created it, so each worker process
creates its own, lazily, on first use. A `Renderer` is tied to one compiled model; making a new
one costs only an `MjrContext` upload (a few ms), not a new GL context.

Default settings are the fast ones: no anti-aliasing (model `offsamples=0`), an offscreen buffer
the size of the image, no shadows (`shadows=True` turns them on; the model then needs a
`shadow_size`).
"""

from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

_GL_CONTEXT: "mujoco.GLContext | None" = None
_GL_PID: int | None = None


def _context_class():
    """EGL without a display (even if `mujoco` was imported before MUJOCO_GL was set)."""
    backend = os.environ.get("MUJOCO_GL", "").lower()
    if backend == "egl" or (not os.environ.get("DISPLAY") and backend in ("", "glfw")):
        from mujoco.egl import GLContext

        return GLContext
    return mujoco.GLContext


def gl_context() -> "mujoco.GLContext":
    """This process's GL context (created on first call, made current)."""
    global _GL_CONTEXT, _GL_PID
    if _GL_CONTEXT is None or _GL_PID != os.getpid():
        _GL_CONTEXT = _context_class()(64, 64)
        _GL_PID = os.getpid()
    _GL_CONTEXT.make_current()
    return _GL_CONTEXT


class Renderer:
    """Draw the model's fixed cameras to uint8 RGB images [H, W, 3].

    `width`/`height` must not exceed the model's offscreen buffer (`model_xml(image_size=...)`).
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int, *, shadows: bool = False,
                 max_geom: int = 1500):
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(f"image {width}x{height} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}")
        gl_context()
        self.model = model
        self.width, self.height = width, height
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._opt = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._buf = np.empty((height, width, 3), np.uint8)

    def render(self, data: mujoco.MjData, camera: str | int) -> np.ndarray:
        """Image [H, W, 3] uint8 of `camera` for the pose in `data` (kinematics must be current)."""
        if self._con is None:
            raise RuntimeError("renderer is closed")
        gl_context()
        # several MjrContexts may share the GL context: bind this one's offscreen buffer
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._cam.fixedcamid = camera if isinstance(camera, int) else self.model.camera(camera).id
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._buf, None, self._rect, self._con)
        return np.flipud(self._buf).copy()

    def close(self) -> None:
        """Free the model's GPU-side resources (the process GL context stays)."""
        if self._con is not None:
            gl_context()
            self._con.free()
            self._con = None

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
