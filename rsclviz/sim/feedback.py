"""Closed-loop ("feedback") experts: every action is a function of what the robot observes.

The scripted experts (`rsclviz.sim.experts`) follow a plan drawn per episode: via points,
approach distances and min-jerk segment timings that no frame shows, so a policy that sees the
frames and the state cannot predict their actions (measured in issue 11: R^2 of the k-NN bound
from state + true object positions 0.18 / 0.22 / -0.04 on reach). A feedback expert instead
moves toward the goal of its current phase with a capped proportional step,

    a_pos = clip_norm(GAIN * (p_goal - p), MAX_STEP_POS)
    a_rot = clip_norm(GAIN * log(R_goal R^T), MAX_STEP_ROT)

where the goal depends only on the layout's fixed geometry and the *current* object state (the
door's hinge angle, the cube's pose). A phase ends on arrival (position within `tol`, rotation
within ROT_TOL), after a fixed number of steps for the gripper phases (grasp, release, hold), or
at its step limit. The phase itself is visible: the gripper's opening, the TCP height and the
objects' poses tell which phase the expert is in. Small Gaussian action noise (as the scripted
experts add) keeps executions apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from rsclviz.sim.arm import TABLE_Z
from rsclviz.sim.experts import CLOSED, HOME_YAW, OPEN, down, grasp_yaw
from rsclviz.sim.geometry import axis_angle_from_rot, clip_norm, rot_from_6d
from rsclviz.sim.tasks import open_door, pick_place

Pose = tuple[np.ndarray, np.ndarray]  # (position [3], rotation [3, 3])
GoalFn = Callable[[np.ndarray, np.ndarray], Pose]  # (tcp position [3], env_state [8]) -> pose

GAIN = 1.0
MAX_STEP_POS = 0.02    # m per control step (0.4 m/s at 20 Hz)
MAX_STEP_ROT = 0.1     # rad per control step
ROT_TOL = 0.08         # rad, arrival
PHASE_LIMIT = 90       # control steps: a phase that has not arrived by then ends anyway


@dataclass
class Phase:
    """Move toward `goal` holding the `gripper` command until arrival (`tol` m, ROT_TOL rad),
    or, with `steps` set, for exactly that many control steps; `done` (of env_state) can end
    the phase instead of arrival."""

    name: str
    goal: GoalFn
    gripper: float
    tol: float = 0.008
    steps: int | None = None
    done: Callable[[np.ndarray], bool] | None = None


class FeedbackExpert:
    """`act(obs)` -> action [7] for an observation {"state": [10], "env_state": [8]}."""

    def __init__(self, phases: list[Phase], rng: np.random.Generator, *, pos_noise: float = 0.0015,
                 rot_noise: float = 0.01):
        self.phases = phases
        self.rng = rng
        self.pos_noise, self.rot_noise = pos_noise, rot_noise
        self.i, self.k = 0, 0

    @property
    def done(self) -> bool:
        return self.i >= len(self.phases)

    @property
    def length(self) -> int:
        """The most control steps the expert can take."""
        return sum(p.steps if p.steps is not None else PHASE_LIMIT for p in self.phases)

    @property
    def phase(self) -> str:
        return self.phases[min(self.i, len(self.phases) - 1)].name

    @property
    def pushable(self) -> bool:
        """Whether `rsclviz.sim.pushes` may push the arm now: the current phase moves an open
        gripper toward a goal (it ends on arrival, not after a step count or an object's state)
        and is not the last one (a push there would end the episode off its goal)."""
        if self.done or self.i == len(self.phases) - 1:
            return False
        ph = self.phases[self.i]
        return ph.steps is None and ph.done is None and ph.gripper == OPEN

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        ph = self.phases[min(self.i, len(self.phases) - 1)]
        pos, rot, env = obs["state"][:3], rot_from_6d(obs["state"][3:9]), obs["env_state"]
        p_goal, R_goal = ph.goal(pos, env)
        dp, dr = p_goal - pos, axis_angle_from_rot(R_goal @ rot.T)
        action = np.empty(7)
        action[:3] = clip_norm(GAIN * dp, MAX_STEP_POS) + self.rng.normal(0.0, self.pos_noise, 3)
        action[3:6] = clip_norm(GAIN * dr, MAX_STEP_ROT) + self.rng.normal(0.0, self.rot_noise, 3)
        action[6] = ph.gripper
        self.k += 1
        if ph.steps is not None:
            finished = self.k >= ph.steps
        elif ph.done is not None:
            finished = ph.done(env)
        else:
            finished = np.linalg.norm(dp) <= ph.tol and np.linalg.norm(dr) <= ROT_TOL
        if finished or self.k >= PHASE_LIMIT:
            self.i, self.k = self.i + 1, 0
        return action


def fixed(pose: Pose) -> GoalFn:
    return lambda pos, env: pose


def phases_reach(layout: dict[str, Any], start: Pose) -> list[Phase]:
    """Straight to the target sphere (top-down, yawed by the layout), then hold."""
    goal = (np.asarray(layout["target"], float), down(HOME_YAW + layout["target_yaw"]))
    return [Phase("approach", fixed(goal), OPEN, tol=0.005),
            Phase("hold", fixed(goal), OPEN, steps=20)]


DOOR_ANGLE = np.deg2rad(78.0)  # pull until the hinge reaches this (success needs 60)
DOOR_LEAD = 0.3                # rad: the pull's goal runs this far ahead of the door
DOOR_BACK = 0.10               # pre-grasp distance in front of the handle


def phases_open_door(layout: dict[str, Any], start: Pose) -> list[Phase]:
    """In front of the handle, onto it, grasp, pull along the hinge arc, release, back off."""

    def on_handle(theta: float, retreat: float = 0.0) -> Pose:
        p, R = open_door.handle_pose(layout, theta)
        return p - retreat * R[:, 2], R

    def pull(pos: np.ndarray, env: np.ndarray) -> Pose:
        return on_handle(min(float(env[0]) + DOOR_LEAD, DOOR_ANGLE))

    def back_off(pos: np.ndarray, env: np.ndarray) -> Pose:
        return on_handle(float(env[0]), 0.08)

    return [
        Phase("approach", fixed(on_handle(0.0, DOOR_BACK)), OPEN, tol=0.01),
        Phase("reach_handle", fixed(on_handle(0.0)), OPEN, tol=0.005),
        Phase("grasp", fixed(on_handle(0.0)), CLOSED, steps=6),
        Phase("pull", pull, CLOSED, done=lambda env: float(env[0]) >= DOOR_ANGLE - 0.03),
        Phase("release", lambda pos, env: on_handle(float(env[0])), OPEN, steps=4),
        Phase("retreat", back_off, OPEN, tol=0.01),
    ]


HOVER, CARRY = 0.11, 0.13      # TCP above the cube centre before descending / while carrying
GRIP_Z = 0.002


def phases_pick_place(layout: dict[str, Any], start: Pose) -> list[Phase]:
    """Above the cube, down, grasp, straight up, over the target, down, release, up."""
    half = pick_place.CUBE_HALF
    target = np.array([*layout["target_xy"], TABLE_Z + half])
    R = down(grasp_yaw(layout["cube_yaw"]))

    def at_cube(dz: float) -> GoalFn:
        return lambda pos, env: (np.asarray(env[1:4], float) + [0.0, 0.0, dz], R)

    def up(pos: np.ndarray, env: np.ndarray) -> Pose:
        return np.array([pos[0], pos[1], TABLE_Z + half + CARRY]), R

    return [
        Phase("approach", at_cube(HOVER), OPEN, tol=0.008),
        Phase("descend", at_cube(GRIP_Z), OPEN, tol=0.004),
        Phase("grasp", at_cube(GRIP_Z), CLOSED, steps=6),
        Phase("lift", up, CLOSED, tol=0.01),
        Phase("carry", fixed((target + [0.0, 0.0, CARRY], R)), CLOSED, tol=0.008),
        Phase("lower", fixed((target + [0.0, 0.0, GRIP_Z + 0.006], R)), CLOSED, tol=0.004),
        Phase("release", fixed((target + [0.0, 0.0, GRIP_Z + 0.006], R)), OPEN, steps=5),
        Phase("retreat", fixed((target + [0.0, 0.0, 0.10], R)), OPEN, tol=0.01),
    ]


PHASES = {"open_door": phases_open_door, "pick_place": phases_pick_place, "reach": phases_reach}


def make_feedback_expert(task: str, layout: dict[str, Any], start: Pose,
                         rng: np.random.Generator) -> FeedbackExpert:
    """The feedback expert of `task` for one episode (start = the TCP pose at reset)."""
    return FeedbackExpert(PHASES[task](layout, start), rng)
