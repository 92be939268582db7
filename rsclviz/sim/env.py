"""The closed-loop task environment: what the scripted experts use, and what a policy
evaluator uses to run a policy in exactly the initial state an expert saw.

    env = TaskEnv("pick_place", family=2, variant=17, seed=5)
    obs = env.reset()                 # {"state": [10], "joints": [9], "env_state": [8], "objects": [11]}
    obs = env.step(action)            # action [7]: ee delta pos (3), delta axis-angle (3), gripper
    images = env.render()             # {"left_shoulder": uint8 [H, W, 3], ...}
    ok, info = env.success()

Action semantics (one control step = 1/20 s): the TCP target is the current TCP pose moved by
`action[:3]` (world frame, m) and rotated by `action[3:6]` (world-frame axis-angle, applied on the
left: R_target = exp(a) R); damped-least-squares IK turns it into joint targets for the position
servos. `action[6]` in [0, 1] is the gripper command (0 open, 1 closed). Deltas are clipped to
`MAX_DELTA_POS` m and `MAX_DELTA_ROT` rad.

The randomized initial state (layout) depends only on (task, seed); the scene (family, variant)
only on appearance, so the same seed gives the same physics in every scene.
"""

from __future__ import annotations

from typing import Any, Sequence

import mujoco
import numpy as np

from rsclviz.sim import arm
from rsclviz.sim.geometry import clip_norm, rot6d, rot_from_axis_angle
from rsclviz.sim.ik import DlsIK
from rsclviz.sim.model import CAMERAS, TIMESTEP, build_model
from rsclviz.sim.tasks import TASK_NAMES, get_task
from rsclviz.sim.tasks.base import gripper_opening, tcp_pose

CONTROL_HZ = 20
SUBSTEPS = int(round(1.0 / (CONTROL_HZ * TIMESTEP)))
MAX_DELTA_POS = 0.08
MAX_DELTA_ROT = 0.5


def layout_rng(task: str, seed: int) -> np.random.Generator:
    """The generator of an episode's randomized initial state."""
    return np.random.default_rng([int(seed), TASK_NAMES.index(task), 0])


def expert_rng(task: str, seed: int) -> np.random.Generator:
    """The generator of the expert's timing, path and noise (independent of the layout's)."""
    return np.random.default_rng([int(seed), TASK_NAMES.index(task), 1])


def clip_action(action: np.ndarray) -> np.ndarray:
    """The action [7] as the environment applies it: delta norms clipped, gripper in [0, 1]."""
    a = np.array(action, np.float64).reshape(7)
    for sl, limit in ((slice(0, 3), MAX_DELTA_POS), (slice(3, 6), MAX_DELTA_ROT)):
        a[sl] = clip_norm(a[sl], limit)
    a[6] = min(max(a[6], 0.0), 1.0)
    return a


def state_vector(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """observation.state [10]: TCP position (3), TCP 6D rotation (6), gripper opening (1)."""
    pos, rot = tcp_pose(model, data)
    return np.concatenate([pos, rot6d(rot), [gripper_opening(data)]])


class TaskEnv:
    """One task episode: the physics model and, when `render` is set, its scene view."""

    def __init__(self, task: str, family: int = 0, variant: int = 0, seed: int = 0, *,
                 image_size: int = 96, cameras: Sequence[str] = CAMERAS, render: bool = True,
                 shadows: bool = False):
        self.task = get_task(task)
        self.family, self.variant, self.seed = int(family), int(variant), int(seed)
        self.layout: dict[str, Any] = self.task.sample_layout(layout_rng(task, seed))
        self.model = build_model(self.task, self.layout)
        self.data = mujoco.MjData(self.model)
        self.ik = DlsIK(self.model)
        self.view = None
        if render:
            # lazy: physics-only environments (IK checks, experts) never load the renderer / EGL
            from rsclviz.sim.scene_view import SceneView

            self.view = SceneView(task, self.layout, family, variant, image_size=image_size,
                                  cameras=cameras, shadows=shadows)
        self.monitor: dict[str, float] = {}
        self.steps = 0
        self.reset()

    @classmethod
    def from_meta(cls, meta: dict[str, Any], **kwargs: Any) -> "TaskEnv":
        """The environment of a generated episode from its stored metadata (`Episode.meta` /
        `Dataset.episode_meta(i)`): same task, scene and randomized initial state."""
        kwargs.setdefault("image_size", int(meta.get("image_size", 96)))
        if "cameras" in meta:
            kwargs.setdefault("cameras", tuple(meta["cameras"]))
        return cls(meta["task_name"], int(meta["family"]), int(meta["variant"]), int(meta["seed"]), **kwargs)

    @property
    def instruction(self) -> str:
        return self.task.instruction

    def reset(self) -> dict[str, np.ndarray]:
        """Back to the episode's randomized initial state; returns the observation."""
        mujoco.mj_resetData(self.model, self.data)
        self.task.reset(self.model, self.data, self.layout)
        mujoco.mj_forward(self.model, self.data)
        self.monitor = self.task.new_monitor()
        self.steps = 0
        return self.observation()

    def observation(self) -> dict[str, np.ndarray]:
        """state [10], joints [9] (arm 7 + fingers 2), env_state [8] (float64), objects
        [LABEL_DIM] (float32: the task objects' true positions relative to the TCP,
        `annotated.oracle_objects`; only a perception-oracle model reads them)."""
        from rsclviz.sim.annotated import object_labels, oracle_objects   # lazy: annotated imports env

        state, env_state = state_vector(self.model, self.data), self.task.env_state(self.model, self.data)
        labels, mask = object_labels(self.task.name, self.layout, env_state[None].astype(np.float32))
        return {"state": state,
                "joints": self.data.qpos[:arm.N_JOINTS].copy(),
                "env_state": env_state,
                "objects": oracle_objects(labels, mask, state[None])[0]}

    def step(self, action: np.ndarray) -> dict[str, np.ndarray]:
        """Apply one 7-d action for one control step (1/20 s); returns the new observation."""
        a = clip_action(action)
        dpos, drot = a[:3], a[3:6]
        pos, rot = tcp_pose(self.model, self.data)
        q_target = self.ik.solve(self.data.qpos, pos + dpos, rot_from_axis_angle(drot) @ rot)
        self.data.ctrl[:arm.N_ARM] = q_target
        self.data.ctrl[arm.N_ARM:arm.N_JOINTS] = arm.finger_target(a[6])
        for _ in range(SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_kinematics(self.model, self.data)
        self.task.update_monitor(self.model, self.data, self.monitor)
        self.steps += 1
        return self.observation()

    @property
    def joint_targets(self) -> np.ndarray:
        """The servo targets of the last step [9] (action.joints)."""
        return self.data.ctrl[:arm.N_JOINTS].copy()

    def success(self) -> tuple[bool, dict[str, float]]:
        """The task's success check on the current state: (flag, measured quantities)."""
        return self.task.success(self.model, self.data, self.layout, self.monitor)

    def render(self) -> dict[str, np.ndarray]:
        """Images uint8 [H, W, 3] per camera of the current state."""
        if self.view is None:
            raise RuntimeError("TaskEnv was created with render=False")
        self.view.set_qpos(self.data.qpos)
        return self.view.render()

    def close(self) -> None:
        if self.view is not None:
            self.view.close()
