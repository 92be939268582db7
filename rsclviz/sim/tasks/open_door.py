"""`open_door`: open the hinged door of a cabinet standing on the table in front of the robot.

The cabinet (static, a box open at the front) stands on a short plinth; its door hangs on a
vertical hinge at the cabinet's right edge (seen from the robot) and carries a vertical bar
handle near its free edge. The door opens towards the robot (positive hinge angle).

Cabinet frame: origin at the centre of the cabinet's front-bottom edge on the table top, x into
the cabinet (away from the robot), z up; the layout places and yaws it.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from rsclviz.sim.arm import TABLE_Z
from rsclviz.sim.geometry import fmt, rot_z
from rsclviz.sim.tasks.base import ENV_STATE_DIM, Task

WIDTH, DEPTH, HEIGHT, WALL = 0.32, 0.24, 0.34, 0.015
PLINTH = 0.06                  # cabinet floor above the table top
HINGE_X = -0.011               # hinge axis in front of the cabinet's front edge
DOOR_T = 0.009                 # half thickness of the door
HANDLE_OFFSET = 0.05           # bar axis in front of the door's outer face
HANDLE_FROM_EDGE = 0.045       # bar axis from the door's free edge
HANDLE_HALF_LEN = 0.065
HANDLE_R = 0.009
SUCCESS_ANGLE = np.deg2rad(60.0)


def handle_local() -> np.ndarray:
    """Handle-bar centre in the door frame (origin on the hinge axis at the cabinet floor) [3]."""
    return np.array([-DOOR_T - HANDLE_OFFSET, WIDTH - HANDLE_FROM_EDGE, HEIGHT / 2])


def hinge_world(layout: dict[str, Any]) -> np.ndarray:
    """World position [3] of the hinge axis at cabinet-floor height."""
    x, y, yaw = layout["cabinet_x"], layout["cabinet_y"], layout["cabinet_yaw"]
    return np.array([x, y, TABLE_Z + PLINTH]) + rot_z(yaw) @ np.array([HINGE_X, -WIDTH / 2, 0.0])


def handle_pose(layout: dict[str, Any], angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Grasp pose on the handle with the door at `angle`: TCP position [3] and rotation [3, 3]
    (approach axis z into the door, fingers closing horizontally across the bar)."""
    Rd = rot_z(layout["cabinet_yaw"] + angle)
    pos = hinge_world(layout) + Rd @ handle_local()
    z = Rd @ np.array([1.0, 0.0, 0.0])
    y = Rd @ np.array([0.0, 1.0, 0.0])
    return pos, np.stack([np.cross(y, z), y, z], axis=1)


class OpenDoor(Task):
    name = "open_door"
    instruction = "open the cabinet door"
    success_criterion = f"door hinge angle >= {np.rad2deg(SUCCESS_ANGLE):.0f} degrees at the end of the episode"

    def _sample_objects(self, rng: np.random.Generator) -> dict[str, Any]:
        return {
            "cabinet_x": float(rng.uniform(0.60, 0.65)),
            "cabinet_y": float(rng.uniform(0.02, 0.10)),
            "cabinet_yaw": float(rng.uniform(-0.12, 0.12)),
        }

    def objects_xml(self, layout: dict[str, Any], palette: dict[str, str]) -> str:
        w, d, h, t = WIDTH, DEPTH, HEIGHT, WALL
        cab = f'class="object" rgba="{palette["cabinet"]}"'
        hl = handle_local()
        return f"""
    <body name="cabinet" pos="{fmt([layout['cabinet_x'], layout['cabinet_y'], TABLE_Z])}" euler="0 0 {layout['cabinet_yaw']:.6f}">
      <geom name="plinth" type="box" size="{fmt([d / 2 - 0.01, w / 2 - 0.01, PLINTH / 2])}" pos="{fmt([d / 2, 0, PLINTH / 2])}" {cab}/>
      <geom name="cab_bottom" type="box" size="{fmt([d / 2, w / 2, t / 2])}" pos="{fmt([d / 2, 0, PLINTH + t / 2])}" {cab}/>
      <geom name="cab_top" type="box" size="{fmt([d / 2, w / 2, t / 2])}" pos="{fmt([d / 2, 0, PLINTH + h - t / 2])}" {cab}/>
      <geom name="cab_back" type="box" size="{fmt([t / 2, w / 2, h / 2])}" pos="{fmt([d - t / 2, 0, PLINTH + h / 2])}" {cab}/>
      <geom name="cab_left" type="box" size="{fmt([d / 2, t / 2, h / 2])}" pos="{fmt([d / 2, w / 2 - t / 2, PLINTH + h / 2])}" {cab}/>
      <geom name="cab_right" type="box" size="{fmt([d / 2, t / 2, h / 2])}" pos="{fmt([d / 2, -w / 2 + t / 2, PLINTH + h / 2])}" {cab}/>
      <body name="door" pos="{fmt([HINGE_X, -w / 2, PLINTH])}">
        <joint name="door_hinge" type="hinge" axis="0 0 1" range="0 2.0" damping="0.4" frictionloss="0.05" armature="0.01"/>
        <geom name="door_panel" type="box" size="{fmt([DOOR_T, w / 2 - 0.004, h / 2 - 0.004])}" pos="{fmt([0, w / 2, h / 2])}" class="object" density="400" rgba="{palette['door']}"/>
        <geom name="handle_bar" type="capsule" fromto="{fmt([hl[0], hl[1], hl[2] - HANDLE_HALF_LEN])} {fmt([hl[0], hl[1], hl[2] + HANDLE_HALF_LEN])}" size="{HANDLE_R}" class="object" condim="4" friction="1.5 0.05 0.002" rgba="{palette['handle']}"/>
        <geom type="cylinder" fromto="{fmt([-DOOR_T, hl[1], hl[2] - HANDLE_HALF_LEN + 0.006])} {fmt([hl[0], hl[1], hl[2] - HANDLE_HALF_LEN + 0.006])}" size="0.006" class="object" rgba="{palette['handle']}"/>
        <geom type="cylinder" fromto="{fmt([-DOOR_T, hl[1], hl[2] + HANDLE_HALF_LEN - 0.006])} {fmt([hl[0], hl[1], hl[2] + HANDLE_HALF_LEN - 0.006])}" size="0.006" class="object" rgba="{palette['handle']}"/>
      </body>
    </body>"""

    def place(self, model, layout) -> None:
        b = model.body("cabinet").id
        model.body_pos[b] = [layout["cabinet_x"], layout["cabinet_y"], TABLE_Z]
        half = layout["cabinet_yaw"] / 2
        model.body_quat[b] = [np.cos(half), 0.0, 0.0, np.sin(half)]

    def _qadr(self, model: mujoco.MjModel) -> int:
        return int(model.joint("door_hinge").qposadr[0])

    def env_state(self, model, data) -> np.ndarray:
        s = np.zeros(ENV_STATE_DIM)
        s[0] = data.qpos[self._qadr(model)]
        return s

    def set_env_state(self, model, data, state) -> None:
        data.qpos[self._qadr(model)] = state[0]

    def success(self, model, data, layout, monitor):
        angle = float(data.qpos[self._qadr(model)])
        return bool(angle >= SUCCESS_ANGLE), {"door_angle_deg": float(np.rad2deg(angle))}
