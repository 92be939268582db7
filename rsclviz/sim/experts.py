"""Scripted experts: a plan of TCP-pose segments per task, tracked in closed loop.

A plan is a list of `Segment`s; each maps a phase s in [0, 1] (minimum-jerk timed over its
`steps` control steps) to a desired TCP pose and holds a gripper command. At every control step
the expert emits the 7-d action that moves the *measured* TCP pose onto the desired one, plus
small Gaussian noise. Plans are randomized per episode (segment durations, approach distances,
grasp offsets, via points, door opening angle), so executions differ in timing and path.

Top-down grasp frame (`down(yaw)`): TCP z points down, x = (cos yaw, sin yaw, 0); the fingers
close along y.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from rsclviz.sim.arm import TABLE_Z
from rsclviz.sim.geometry import axis_angle_from_rot, min_jerk, rot_from_6d, slerp_rot
from rsclviz.sim.tasks import open_door, pick_place

Pose = tuple[np.ndarray, np.ndarray]  # (position [3], rotation [3, 3])

OPEN, CLOSED = 0.0, 1.0
HOME_YAW = np.pi  # TCP x axis of the home posture points back at the robot


@dataclass
class Segment:
    steps: int
    gripper: float
    path: Callable[[float], Pose]
    phase: str

    @staticmethod
    def line(start: Pose, end: Pose, steps: int, gripper: float, phase: str) -> "Segment":
        (p0, R0), (p1, R1) = start, end
        return Segment(steps, gripper, lambda s: (p0 + s * (p1 - p0), slerp_rot(R0, R1, s)), phase)

    @staticmethod
    def hold(pose: Pose, steps: int, gripper: float, phase: str) -> "Segment":
        return Segment(steps, gripper, lambda s: pose, phase)

    @property
    def end(self) -> Pose:
        return self.path(1.0)


def down(yaw: float) -> np.ndarray:
    """Top-down TCP rotation [3, 3] with TCP x axis at `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def grasp_yaw(cube_yaw: float) -> float:
    """Yaw of a top-down grasp across the cube faces closest to the home wrist orientation."""
    candidates = cube_yaw + np.pi / 2 * np.arange(-4, 5)
    return float(candidates[np.argmin(np.abs(candidates - HOME_YAW))])


class ScriptedExpert:
    """Follow a plan; `act(obs)` returns the action [7] for the measured TCP pose of the
    observation {"state": [10], ...}."""

    def __init__(self, plan: list[Segment], rng: np.random.Generator, *, pos_noise: float = 0.0015,
                 rot_noise: float = 0.01):
        self.plan = plan
        self.rng = rng
        self.pos_noise, self.rot_noise = pos_noise, rot_noise
        self.seg, self.k = 0, 0

    @property
    def done(self) -> bool:
        return self.seg >= len(self.plan)

    @property
    def length(self) -> int:
        """Total number of control steps of the plan."""
        return sum(s.steps for s in self.plan)

    @property
    def phase(self) -> str:
        return self.plan[min(self.seg, len(self.plan) - 1)].phase

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        pos, rot = obs["state"][:3], rot_from_6d(obs["state"][3:9])
        seg = self.plan[min(self.seg, len(self.plan) - 1)]
        s = min_jerk((self.k + 1) / seg.steps)
        p_des, R_des = seg.path(s)
        action = np.empty(7)
        action[:3] = p_des - pos + self.rng.normal(0.0, self.pos_noise, 3)
        action[3:6] = axis_angle_from_rot(R_des @ rot.T) + self.rng.normal(0.0, self.rot_noise, 3)
        action[6] = seg.gripper
        self.k += 1
        if self.k >= seg.steps:
            self.seg, self.k = self.seg + 1, 0
        return action


def _steps(rng: np.random.Generator, lo: int, hi: int) -> int:
    return int(rng.integers(lo, hi + 1))


def plan_open_door(layout: dict[str, Any], start: Pose, rng: np.random.Generator) -> list[Segment]:
    """Approach the handle, grasp it, pull the door open along the hinge arc, release, back off."""
    angle = float(rng.uniform(np.deg2rad(72), np.deg2rad(84)))
    dz = float(rng.uniform(-0.02, 0.02))          # grasp height along the bar
    back = float(rng.uniform(0.08, 0.12))         # pre-grasp distance in front of the handle

    def on_handle(theta: float, retreat: float = 0.0) -> Pose:
        p, R = open_door.handle_pose(layout, theta)
        return p + np.array([0, 0, dz]) - retreat * R[:, 2], R

    pre = on_handle(0.0, back)
    grasp = on_handle(0.0)
    pull = Segment(_steps(rng, 34, 44), CLOSED, lambda s: on_handle(s * angle), "pull")
    opened = pull.end
    retreat = (opened[0] - rng.uniform(0.06, 0.09) * opened[1][:, 2], opened[1])
    return [
        Segment.line(start, pre, _steps(rng, 20, 28), OPEN, "approach"),
        Segment.line(pre, grasp, _steps(rng, 10, 14), OPEN, "reach_handle"),
        Segment.hold(grasp, _steps(rng, 5, 7), CLOSED, "grasp"),
        pull,
        Segment.hold(opened, _steps(rng, 3, 5), OPEN, "release"),
        Segment.line(opened, retreat, _steps(rng, 8, 12), OPEN, "retreat"),
    ]


def plan_pick_place(layout: dict[str, Any], start: Pose, rng: np.random.Generator) -> list[Segment]:
    """Above the cube, descend, grasp, lift, carry over the target, lower, release, back off."""
    half = pick_place.CUBE_HALF
    cube = np.array([*layout["cube_xy"], TABLE_Z + half])
    target = np.array([*layout["target_xy"], TABLE_Z + half])
    R_pick = down(grasp_yaw(layout["cube_yaw"]))
    R_place = down(grasp_yaw(layout["cube_yaw"]) + rng.uniform(-0.3, 0.3))
    hover = float(rng.uniform(0.09, 0.13))
    carry = float(rng.uniform(0.11, 0.15))
    grip_z = float(rng.uniform(0.0, 0.004))
    above_cube = (cube + [0, 0, hover], R_pick)
    at_cube = (cube + [0, 0, grip_z], R_pick)
    lifted = (cube + [0, 0, carry], R_pick)
    above_target = (target + [0, 0, carry], R_place)
    at_target = (target + [0, 0, grip_z + 0.006], R_place)
    away = (target + [0, 0, rng.uniform(0.08, 0.12)], R_place)
    return [
        Segment.line(start, above_cube, _steps(rng, 18, 26), OPEN, "approach"),
        Segment.line(above_cube, at_cube, _steps(rng, 10, 13), OPEN, "descend"),
        Segment.hold(at_cube, _steps(rng, 5, 7), CLOSED, "grasp"),
        Segment.line(at_cube, lifted, _steps(rng, 9, 12), CLOSED, "lift"),
        Segment.line(lifted, above_target, _steps(rng, 16, 24), CLOSED, "carry"),
        Segment.line(above_target, at_target, _steps(rng, 9, 12), CLOSED, "lower"),
        Segment.hold(at_target, _steps(rng, 4, 6), OPEN, "release"),
        Segment.line(at_target, away, _steps(rng, 7, 10), OPEN, "retreat"),
    ]


def plan_reach(layout: dict[str, Any], start: Pose, rng: np.random.Generator) -> list[Segment]:
    """Move through a random via point to the target and hold there."""
    target = np.asarray(layout["target"], float)
    R_goal = down(HOME_YAW + layout["target_yaw"])
    p0 = start[0]
    via_p = 0.5 * (p0 + target) + rng.uniform([-0.06, -0.08, 0.0], [0.06, 0.08, 0.10])
    via = (via_p, slerp_rot(start[1], R_goal, 0.5))
    return [
        Segment.line(start, via, _steps(rng, 26, 36), OPEN, "move"),
        Segment.line(via, (target, R_goal), _steps(rng, 26, 36), OPEN, "approach"),
        Segment.hold((target, R_goal), _steps(rng, 16, 24), OPEN, "hold"),
    ]


PLANNERS = {"open_door": plan_open_door, "pick_place": plan_pick_place, "reach": plan_reach}


def make_expert(task: str, layout: dict[str, Any], start: Pose, rng: np.random.Generator) -> ScriptedExpert:
    """The scripted expert of `task` for one episode (start = the TCP pose at reset)."""
    return ScriptedExpert(PLANNERS[task](layout, start, rng), rng)
