"""`pick_place`: pick up a red cube from the table and place it on a green target disc.

The cube (4 cm, free joint) and the target (a flat visual-only disc on the table) are placed at
random, at least 15 cm apart; the cube also gets a random yaw.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rsclviz.sim import arm
from rsclviz.sim.arm import TABLE_Z
from rsclviz.sim.geometry import fmt
from rsclviz.sim.tasks.base import ENV_STATE_DIM, Task

CUBE_HALF = 0.02
TARGET_R = 0.035
PLACE_TOL = 0.03
LIFT_MIN = 0.05
CUBE_RGBA = "0.85 0.12 0.10 1"
TARGET_RGBA = "0.10 0.75 0.20 1"
REGION = ((0.38, 0.58), (-0.22, 0.22))  # x, y ranges for cube and target


class PickPlace(Task):
    name = "pick_place"
    instruction = "pick up the red cube and place it on the green target"
    success_criterion = (f"cube centre within {PLACE_TOL * 100:.0f} cm (xy) of the target centre, resting on "
                         f"the table and released, after being lifted >= {LIFT_MIN * 100:.0f} cm")

    def _sample_objects(self, rng: np.random.Generator) -> dict[str, Any]:
        (x0, x1), (y0, y1) = REGION
        while True:
            cube = rng.uniform([x0, y0], [x1, y1])
            target = rng.uniform([x0, y0], [x1, y1])
            if np.linalg.norm(cube - target) >= 0.15:
                break
        return {"cube_xy": [float(v) for v in cube], "cube_yaw": float(rng.uniform(-np.pi / 4, np.pi / 4)),
                "target_xy": [float(v) for v in target]}

    def objects_xml(self, layout, palette) -> str:
        tx, ty = layout["target_xy"]
        return f"""
    <body name="target" pos="{fmt([tx, ty, TABLE_Z])}">
      <geom name="target_disc" type="cylinder" size="{TARGET_R} 0.001" pos="0 0 0.001" class="marker" rgba="{TARGET_RGBA}"/>
    </body>
    <body name="cube" pos="0 0 {TABLE_Z + CUBE_HALF}">
      <freejoint name="cube_free"/>
      <geom name="cube_geom" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" class="object" mass="0.05"
            condim="4" friction="1.5 0.05 0.002" rgba="{CUBE_RGBA}"/>
    </body>"""

    def place(self, model, layout) -> None:
        model.body_pos[model.body("target").id] = [*layout["target_xy"], TABLE_Z]

    def _qadr(self, model) -> int:
        return int(model.joint("cube_free").qposadr[0])

    def initial_env_state(self, layout) -> np.ndarray:
        s = np.zeros(ENV_STATE_DIM)
        s[1:4] = [*layout["cube_xy"], TABLE_Z + CUBE_HALF]
        half = layout["cube_yaw"] / 2
        s[4:8] = [np.cos(half), 0.0, 0.0, np.sin(half)]
        return s

    def env_state(self, model, data) -> np.ndarray:
        s = np.zeros(ENV_STATE_DIM)
        a = self._qadr(model)
        s[1:8] = data.qpos[a:a + 7]
        return s

    def set_env_state(self, model, data, state) -> None:
        a = self._qadr(model)
        data.qpos[a:a + 7] = state[1:8]

    def new_monitor(self):
        return {"cube_z_max": TABLE_Z + CUBE_HALF}

    def update_monitor(self, model, data, monitor) -> None:
        z = float(data.qpos[self._qadr(model) + 2])
        monitor["cube_z_max"] = max(monitor["cube_z_max"], z)

    def success(self, model, data, layout, monitor):
        a = self._qadr(model)
        cube = data.qpos[a:a + 3]
        dist = float(np.linalg.norm(cube[:2] - np.asarray(layout["target_xy"])))
        height = float(cube[2] - TABLE_Z - CUBE_HALF)
        lifted = float(monitor["cube_z_max"] - TABLE_Z - CUBE_HALF)
        opening = float(data.qpos[arm.N_ARM] + data.qpos[arm.N_ARM + 1])
        released = opening > 2 * CUBE_HALF + 0.01
        ok = dist <= PLACE_TOL and abs(height) <= 0.008 and lifted >= LIFT_MIN and released
        return bool(ok), {"target_dist_cm": dist * 100, "cube_height_cm": height * 100,
                          "lift_max_cm": lifted * 100, "gripper_opening_cm": opening * 100}
