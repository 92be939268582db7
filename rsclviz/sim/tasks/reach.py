"""`reach`: move the gripper's tool centre point to a target sphere floating above the table.

The target is visual-only (no collision); its position is part of the layout (not in qpos), so
it is stored in the episode metadata for replay.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rsclviz.sim.arm import TABLE_Z
from rsclviz.sim.geometry import fmt
from rsclviz.sim.tasks.base import Task

TARGET_R = 0.02
REACH_TOL = 0.025
TARGET_RGBA = "0.90 0.10 0.85 1"   # magenta: no family palette, burner or prop has it
                                    # (orange was camouflaged on family 0's oak and by family
                                    # 2's burners: a grounding detector missed it in 23% of views)
REGION = ((0.34, 0.60), (-0.25, 0.25), (0.08, 0.30))  # x, y, z above the table


class Reach(Task):
    name = "reach"
    instruction = "move the gripper to the target"
    success_criterion = f"tool centre point within {REACH_TOL * 100:.1f} cm of the target at the end of the episode"

    def _sample_objects(self, rng: np.random.Generator) -> dict[str, Any]:
        lo = [r[0] for r in REGION]
        hi = [r[1] for r in REGION]
        p = rng.uniform(lo, hi)
        p[2] += TABLE_Z
        return {"target": [float(v) for v in p], "target_yaw": float(rng.uniform(-0.8, 0.8))}

    def objects_xml(self, layout, palette) -> str:
        return f"""
    <body name="target" pos="{fmt(layout['target'])}">
      <geom name="target_sphere" type="sphere" size="{TARGET_R}" class="marker" rgba="{TARGET_RGBA}"/>
    </body>"""

    def place(self, model, layout) -> None:
        model.body_pos[model.body("target").id] = layout["target"]

    def success(self, model, data, layout, monitor):
        tcp = data.site_xpos[model.site("tcp").id]
        dist = float(np.linalg.norm(tcp - np.asarray(layout["target"])))
        return bool(dist <= REACH_TOL), {"target_dist_cm": dist * 100}
