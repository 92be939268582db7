"""Draw a task's state in a scene: the render model of (task, layout, family, variant) posed
from stored joint and environment states.

Posing uses only `mj_kinematics` + `mj_camlight` (no dynamics), so drawing a stored trajectory
in any scene is cheap and reproduces exactly the robot and object poses that were simulated.
"""

from __future__ import annotations

from typing import Any, Sequence

import mujoco
import numpy as np

from rsclviz.sim import arm
from rsclviz.sim.model import CAMERAS, build_model
from rsclviz.sim.render import Renderer
from rsclviz.sim.scenes import scene_spec
from rsclviz.sim.tasks import get_task

DEFAULT_SHADOW_SIZE = 512


class SceneView:
    """The render model of one episode in one scene, with its renderer."""

    def __init__(self, task: str, layout: dict[str, Any], family: int, variant: int, *,
                 image_size: int = 96, cameras: Sequence[str] = CAMERAS, shadows: bool = False):
        self.task = get_task(task)
        self.layout = layout
        self.cameras = tuple(cameras)
        self.spec = scene_spec(family, variant)
        self.model = build_model(self.task, layout, self.spec, image_size=image_size,
                                 shadow_size=DEFAULT_SHADOW_SIZE if shadows else 0)
        self.data = mujoco.MjData(self.model)
        self.renderer = Renderer(self.model, image_size, image_size, shadows=shadows)

    def relayout(self, layout: dict[str, Any]) -> None:
        """Draw another layout of the same task in this scene: the task's objects move, nothing
        is recompiled (what a freshly built view of `layout` renders, to float rounding)."""
        self.task.place(self.model, layout)
        self.layout = layout

    def set_qpos(self, qpos: np.ndarray) -> None:
        """Pose the scene from a full qpos [nq]."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def set_state(self, joints: np.ndarray, env_state: np.ndarray) -> None:
        """Pose the scene from observation.joints [9] and observation.environment_state [8]."""
        self.data.qpos[:] = 0.0
        self.data.qpos[:arm.N_JOINTS] = np.asarray(joints, np.float64)
        self.task.set_env_state(self.model, self.data, np.asarray(env_state, np.float64))
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Where world points [P, 3] appear in each camera of the current pose: float64 [V, P, 3]
        = (u, v, depth), u to the right and v downwards in [0, 1] over the image (pixel centre of
        column c: (c + 0.5) / W), depth (m) along the optical axis; depth <= 0 is behind the
        camera. MuJoCo's pinhole model: the camera looks along its -z axis, y up, `fovy` the
        vertical field of view; occlusion is not checked."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.empty((len(self.cameras), len(pts), 3))
        aspect = self.renderer.width / self.renderer.height
        for k, cam in enumerate(self.cameras):
            c = self.model.camera(cam).id
            rot = self.data.cam_xmat[c].reshape(3, 3)          # columns: camera axes in world
            pc = (pts - self.data.cam_xpos[c]) @ rot            # [P, 3] camera frame
            depth = -pc[:, 2]
            t = np.tan(np.deg2rad(self.model.cam_fovy[c]) / 2)
            with np.errstate(divide="ignore", invalid="ignore"):
                out[k, :, 0] = 0.5 + 0.5 * pc[:, 0] / (depth * t * aspect)
                out[k, :, 1] = 0.5 - 0.5 * pc[:, 1] / (depth * t)
            out[k, :, 2] = depth
        return out

    def render(self) -> dict[str, np.ndarray]:
        """One uint8 image [H, W, 3] per camera of the current pose."""
        return {cam: self.renderer.render(self.data, cam) for cam in self.cameras}

    def render_trajectory(self, joints: np.ndarray, env_state: np.ndarray) -> dict[str, np.ndarray]:
        """Images uint8 [T, H, W, 3] per camera for joints [T, 9] and env_state [T, 8]."""
        T = len(joints)
        h, w = self.renderer.height, self.renderer.width
        out = {cam: np.empty((T, h, w, 3), np.uint8) for cam in self.cameras}
        for t in range(T):
            self.set_state(joints[t], env_state[t])
            for cam in self.cameras:
                out[cam][t] = self.renderer.render(self.data, cam)
        return out

    def project_trajectory(self, joints: np.ndarray, env_state: np.ndarray, points: np.ndarray) -> np.ndarray:
        """`project` of world points [T, P, 3] in the pose of each frame (joints [T, 9], env_state
        [T, 8]; the wrist camera moves with the arm) -> float64 [T, V, P, 3]."""
        out = np.empty((len(joints), len(self.cameras), points.shape[1], 3))
        for t in range(len(joints)):
            self.set_state(joints[t], env_state[t])
            out[t] = self.project(points[t])
        return out

    def close(self) -> None:
        self.renderer.close()
