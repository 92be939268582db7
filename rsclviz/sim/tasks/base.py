"""What every task provides, and the shared layout of the non-robot simulation state.

A task is a pure description: it samples a randomized *layout* (object poses, initial arm
posture; a JSON-serialisable dict) from a seed, emits the MJCF of its objects for that layout,
puts the objects into their initial state, reads/writes the *environment state* and checks
success. Its objects are the same in every scene family (only their colours follow the scene),
so the physics of a task never depends on the scene.

Environment state (`observation.environment_state`, float32 [8], zeros where a task has no such
object): door hinge angle (rad, 0 = closed), cube position (3, world m), cube quaternion (4, w x y z).
Together with `observation.joints` it is the full `qpos`, so a stored episode can be re-rendered.
"""

from __future__ import annotations

from typing import Any, ClassVar

import mujoco
import numpy as np

from rsclviz.sim import arm

ENV_STATE_NAMES = ("door_angle", "cube_x", "cube_y", "cube_z", "cube_qw", "cube_qx", "cube_qy", "cube_qz")
ENV_STATE_DIM = len(ENV_STATE_NAMES)

# MJCF classes of task objects: they collide with the arm (contype 2) and with each other.
OBJECT_DEFAULTS_XML = """
    <default class="object">
      <geom contype="1" conaffinity="3" condim="3" friction="1.0 0.02 0.001"/>
    </default>
    <default class="marker">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>"""

# Default colours of task objects in the physics-only model (scenes pass their own palette).
DEFAULT_PALETTE = {
    "cabinet": "0.55 0.42 0.30 1",
    "door": "0.62 0.48 0.34 1",
    "handle": "0.75 0.75 0.78 1",
}


class Task:
    """Base class of the three tasks; subclasses fill in the class attributes and methods."""

    name: ClassVar[str]
    instruction: ClassVar[str]
    success_criterion: ClassVar[str]

    def sample_layout(self, rng: np.random.Generator) -> dict[str, Any]:
        """Randomized initial state for one episode (JSON-serialisable)."""
        q0 = arm.HOME_Q + rng.uniform(-0.06, 0.06, size=arm.N_ARM)
        return {"q0": [float(v) for v in q0], **self._sample_objects(rng)}

    def _sample_objects(self, rng: np.random.Generator) -> dict[str, Any]:
        raise NotImplementedError

    def objects_xml(self, layout: dict[str, Any], palette: dict[str, str]) -> str:
        """`<worldbody>` content for the task's objects (bodies after the arm)."""
        raise NotImplementedError

    def place(self, model: mujoco.MjModel, layout: dict[str, Any]) -> None:
        """Move the task's fixed bodies in a compiled model to where `objects_xml(layout)` puts
        them (one render model then draws many layouts; rendering only, not for physics)."""
        raise NotImplementedError

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, layout: dict[str, Any]) -> None:
        """Put arm and objects into the layout's initial state (qpos, ctrl); caller runs mj_forward."""
        q0 = np.asarray(layout["q0"], float)
        data.qpos[:] = 0.0
        data.qvel[:] = 0.0
        data.qpos[:arm.N_ARM] = q0
        data.qpos[arm.N_ARM:arm.N_JOINTS] = arm.FINGER_MAX
        data.ctrl[:arm.N_ARM] = q0
        data.ctrl[arm.N_ARM:arm.N_JOINTS] = arm.FINGER_MAX
        self.set_env_state(model, data, self.initial_env_state(layout))

    def initial_env_state(self, layout: dict[str, Any]) -> np.ndarray:
        """Environment state [8] at reset."""
        return np.zeros(ENV_STATE_DIM)

    def env_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Current environment state [8] (float64)."""
        return np.zeros(ENV_STATE_DIM)

    def set_env_state(self, model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
        """Write an environment state [8] into `data.qpos` (object joints after the robot's 9)."""

    def new_monitor(self) -> dict[str, float]:
        """Running quantities the success check needs (updated every control step)."""
        return {}

    def update_monitor(self, model: mujoco.MjModel, data: mujoco.MjData, monitor: dict[str, float]) -> None:
        """Update the running quantities after a control step."""

    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout: dict[str, Any],
                monitor: dict[str, float]) -> tuple[bool, dict[str, float]]:
        """(success flag, the measured quantities the criterion uses)."""
        raise NotImplementedError


def tcp_pose(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """TCP position [3] and rotation [3, 3] (needs up-to-date kinematics)."""
    sid = model.site("tcp").id
    return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy()


def gripper_opening(data: mujoco.MjData) -> float:
    """Gap between the fingers (m)."""
    return float(data.qpos[arm.N_ARM] + data.qpos[arm.N_ARM + 1])
