"""Pushes: DART-style perturbations of a feedback expert's demonstrations (Laskey et al., 2017).

A demonstration of an expert that never errs shows only its own path: a policy that drifts off
it meets states no frame showed (measured in issue 11: the perceived-objects reach policy comes
within 3-8 cm of the target, then overshoots forward and down, away from it, while its object
estimate is right to 1-2 cm; the feedback expert arrives within 0.5 cm and never overshoots).
With pushes, the arm is now and then moved off the expert's path for a few control steps (a
constant TCP velocity in a random direction, rotation held, the expert's gripper command kept)
and the expert corrects from wherever it is left. The recorded action stays the expert's own
command at every step, so the pushed states carry the correction as their label, as in DART.

    p = Pushes(rate, push_rng(task, seed))
    executed = p.command(t, action, pushable)   # what the arm does at step t
    p.spans()                                   # [[start, stop), ...] of the pushed steps

Only where the expert's current phase moves an open gripper toward a goal (`FeedbackExpert.
pushable`: not while grasping, carrying, releasing or holding, nor its last phase), and never on
the step that finishes a phase. The pushed steps are kept in the episode's metadata: a chunk of
actions recorded across a pushed step was not what the arm executed, so training masks those
chunk entries (`rsclviz.train.data.push_valid`).
"""

from __future__ import annotations

import numpy as np

from rsclviz.sim.tasks import TASK_NAMES

PUSH_STEPS = (3, 8)            # control steps per push (inclusive)
PUSH_SPEED = (0.005, 0.015)    # m per control step (0.1-0.3 m/s): a push moves the TCP 1.5-12 cm
MAX_RATE = 0.5


def push_rng(task: str, seed: int) -> np.random.Generator:
    """The pushes' own stream (independent of the layout's and the expert's: `env.expert_rng`)."""
    return np.random.default_rng([int(seed), TASK_NAMES.index(task), 2])


class Pushes:
    def __init__(self, rate: float, rng: np.random.Generator):
        """`rate`: the probability per pushable control step that a push starts (0..MAX_RATE)."""
        if not 0.0 <= rate <= MAX_RATE:
            raise ValueError(f"push rate must be in 0..{MAX_RATE}, got {rate}")
        self.rate, self.rng = float(rate), rng
        self.left = 0
        self.velocity = np.zeros(3)
        self.pushed: list[int] = []

    def command(self, t: int, action: np.ndarray, pushable: bool) -> np.ndarray:
        """The action [7] the arm executes at control step `t`: the expert's `action`, or, during a
        push, the push's TCP velocity with no rotation and the expert's gripper command. A step
        that is not `pushable` ends any push under way."""
        if not pushable:
            self.left = 0
            return action
        if self.left == 0 and self.rng.random() < self.rate:
            self.left = int(self.rng.integers(PUSH_STEPS[0], PUSH_STEPS[1] + 1))
            d = self.rng.normal(size=3)
            self.velocity = d / np.linalg.norm(d) * self.rng.uniform(*PUSH_SPEED)
        if self.left == 0:
            return action
        self.left -= 1
        self.pushed.append(int(t))
        out = np.array(action, np.float64)
        out[:3], out[3:6] = self.velocity, 0.0
        return out

    def spans(self) -> list[list[int]]:
        """The pushed steps as sorted [start, stop) runs."""
        out: list[list[int]] = []
        for t in self.pushed:
            if out and out[-1][1] == t:
                out[-1][1] = t + 1
            else:
                out.append([t, t + 1])
        return out


def pushed_steps(spans: list[list[int]] | None, length: int) -> np.ndarray:
    """Stored spans -> bool [length]: True where the executed action was a push."""
    out = np.zeros(int(length), bool)
    for s, e in spans or []:
        out[max(0, int(s)):min(int(length), int(e))] = True
    return out
