"""Compose and compile the MuJoCo model of one episode.

Two models share one kinematic tree (so one `qpos` layout):
- the *physics* model (`scene=None`): arm, a collision-only table and floor (geom group 3,
  never drawn), the task's objects. It is what gets simulated; nothing in it depends on the
  scene family, so the physics of a task is the same in every scene.
- the *render* model: the same plus the visual-only scene of a (family, variant) and the task
  objects in the scene's colours. It is only ever posed (`mj_kinematics`) and drawn.

Cameras (in both): `left_shoulder`, `right_shoulder` (behind the robot, over each shoulder,
looking at the workspace) and `wrist` (on the hand, see `arm`).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from rsclviz.sim import arm
from rsclviz.sim.arm import TABLE_Z
from rsclviz.sim.geometry import look_at_xyaxes
from rsclviz.sim.scenes import SceneSpec
from rsclviz.sim.tasks.base import DEFAULT_PALETTE, OBJECT_DEFAULTS_XML, Task

CAMERAS = ("left_shoulder", "right_shoulder", "wrist")
TIMESTEP = 0.002

_SHOULDER_TARGET = np.array([0.52, 0.0, TABLE_Z + 0.02])


def _shoulder_camera(name: str, side: float) -> str:
    pos = np.array([-0.12, 0.68 * side, TABLE_Z + 0.80])
    return (f'<camera name="{name}" pos="{" ".join(f"{v:.4f}" for v in pos)}" '
            f'xyaxes="{look_at_xyaxes(pos, _SHOULDER_TARGET)}" fovy="55"/>')


def model_xml(task: Task, layout: dict[str, Any], scene: SceneSpec | None = None, *,
              image_size: int = 96, shadow_size: int = 0) -> str:
    """The MJCF text of an episode's model (physics model when `scene` is None)."""
    if scene is None:
        assets, scene_bodies, headlight, palette = "", "", "", DEFAULT_PALETTE
    else:
        assets, scene_bodies, headlight = scene.xml()
        palette = scene.palette
    return f"""<mujoco model="rsclviz_{task.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="3"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality offsamples="0" shadowsize="{shadow_size}" numslices="16" numstacks="8" numquads="1"/>
    <map znear="0.01" zfar="30"/>
    {headlight}
  </visual>
  <statistic center="0.4 0 {TABLE_Z}" extent="1.5"/>
  <default>
    {arm.arm_defaults_xml()}
    {OBJECT_DEFAULTS_XML}
  </default>
  <asset>
    {assets}
  </asset>
  <worldbody>
    {scene_bodies}
    <geom name="table_collision" type="box" size="0.75 1.0 0.02" pos="0.45 0 {TABLE_Z - 0.02}" class="object" group="3"/>
    <geom name="floor_collision" type="plane" size="5 5 0.1" class="object" group="3"/>
    {_shoulder_camera("left_shoulder", 1.0)}
    {_shoulder_camera("right_shoulder", -1.0)}
    {arm.arm_body_xml()}
    {task.objects_xml(layout, palette)}
  </worldbody>
  <actuator>
    {arm.arm_actuators_xml()}
  </actuator>
</mujoco>
"""


def build_model(task: Task, layout: dict[str, Any], scene: SceneSpec | None = None, *,
                image_size: int = 96, shadow_size: int = 0) -> mujoco.MjModel:
    """Compile `model_xml(...)`."""
    return mujoco.MjModel.from_xml_string(model_xml(task, layout, scene, image_size=image_size,
                                                   shadow_size=shadow_size))
