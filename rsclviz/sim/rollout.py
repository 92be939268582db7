"""One demonstration episode: simulate an expert, then draw the stored trajectory.

Two kinds of expert (`EXPERTS`): "scripted" (`rsclviz.sim.experts`: a plan drawn per episode,
min-jerk timed, tracked in closed loop) and "feedback" (`rsclviz.sim.feedback`: capped
proportional steps toward phase goals that depend only on what the robot observes).

Generation and replay share the drawing step: images are always rendered from the *stored*
float32 `observation.joints` and `observation.environment_state`, so re-rendering a dataset's
trajectory in its own scene reproduces its images bit for bit, and in any other scene shows
exactly the same robot and object poses.

Per frame t (T = number of control steps, 20 Hz) the episode holds the observation *before*
action t and action t itself:
- `observation.state` float32 [T, 10]: TCP position (3), TCP 6D rotation (6), gripper opening (1)
- `observation.joints` float32 [T, 9]: 7 arm joints (rad), 2 finger positions (m)
- `observation.environment_state` float32 [T, 8]: see `rsclviz.sim.tasks.base`
- `action` float32 [T, 7]: TCP delta position (3), delta axis-angle (3), gripper command (1)
- `action.joints` float32 [T, 9]: the servo targets the action produced (arm 7, fingers 2)
- images uint8 [T, H, W, 3] for each camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import mujoco
import numpy as np

from rsclviz.datasets.episode import Episode
from rsclviz.errors import RsclvizError
from rsclviz.sim import arm
from rsclviz.sim.env import CONTROL_HZ, TaskEnv, clip_action, expert_rng
from rsclviz.sim.experts import make_expert
from rsclviz.sim.feedback import make_feedback_expert
from rsclviz.sim.pushes import Pushes, push_rng
from rsclviz.sim.model import CAMERAS
from rsclviz.sim.scene_view import SceneView
from rsclviz.sim.scenes import FAMILIES
from rsclviz.sim.tasks import ENV_STATE_NAMES, TASK_NAMES, get_task

FPS = CONTROL_HZ
ROBOT_TYPE = "rsclviz_arm7"
FEATURE_NAMES: dict[str, list[str]] = {
    "observation.state": ["eef_x", "eef_y", "eef_z", *(f"rot6d_{i}" for i in range(6)), "gripper"],
    "observation.joints": [*(f"joint_{i}" for i in range(1, 8)), "finger_left", "finger_right"],
    "observation.environment_state": list(ENV_STATE_NAMES),
    "action": ["eef_delta_x", "eef_delta_y", "eef_delta_z",
               "eef_delta_rot_x", "eef_delta_rot_y", "eef_delta_rot_z", "gripper"],
    "action.joints": [*(f"target_joint_{i}" for i in range(1, 8)),
                      "target_finger_left", "target_finger_right"],
}
FEATURE_DOCS = {
    "observation.state": "TCP position (m, world), TCP 6D rotation (first two columns of R), "
                         "gripper opening (m)",
    "observation.joints": "7 arm joint angles (rad), 2 finger positions (m)",
    "observation.environment_state": "door hinge angle (rad), cube position (m), cube quaternion "
                                     "(w x y z); zeros where the task has no such object",
    "action": "TCP delta position (m, world), delta rotation (world axis-angle, rad), gripper "
              "command (0 open, 1 closed), per 1/20 s control step",
    "action.joints": "position-servo targets produced by the action (IK)",
}


@dataclass(frozen=True)
class EpisodeSpec:
    """What defines one generated episode (all of it is stored in the episode's meta)."""

    index: int
    task: str
    family: int
    variant: int
    seed: int
    image_size: int = 96
    cameras: tuple[str, ...] = field(default=CAMERAS)
    expert: str = "scripted"
    pushes: float = 0.0          # feedback expert only: push rate (`rsclviz.sim.pushes`; 0 = none)


@dataclass
class Trajectory:
    """The simulated (physics-only) part of an episode: float32 feature arrays [T, ...]."""

    features: dict[str, np.ndarray]
    layout: dict[str, Any]
    success: bool
    success_info: dict[str, float]
    phases: list[dict[str, Any]]
    pushes: list[list[int]] = field(default_factory=list)   # [start, stop) of the pushed steps


EXPERTS = {"scripted": make_expert, "feedback": make_feedback_expert}


def simulate(task: str, seed: int, expert: str = "scripted", pushes: float = 0.0) -> Trajectory:
    """Run the task's `expert` (a key of EXPERTS) from the seed's randomized initial state (no
    rendering); with `pushes` > 0 (feedback expert only) the arm is pushed off the expert's path
    now and then (`rsclviz.sim.pushes`), the recorded actions staying the expert's.

    With one BLAS thread, whatever the caller's setting: multi-threaded OpenBLAS (seen with
    numpy 1.26's) rounds the experts' small IK products differently from one thread, so an
    episode would otherwise depend on the process it was made in (generator workers run with
    one thread)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return _simulate(task, seed, expert, pushes)


def _simulate(task: str, seed: int, kind: str, rate: float = 0.0) -> Trajectory:
    env = TaskEnv(task, seed=seed, render=False)
    pos0 = env.data.site_xpos[env.model.site("tcp").id].copy()
    rot0 = env.data.site_xmat[env.model.site("tcp").id].reshape(3, 3).copy()
    expert = EXPERTS[kind](task, env.layout, (pos0, rot0), expert_rng(task, seed))
    if rate > 0 and not hasattr(expert, "pushable"):
        raise RsclvizError(f"pushes need the feedback expert (got {kind!r})")
    pusher = Pushes(rate, push_rng(task, seed)) if rate > 0 else None
    cols = {k: np.empty((expert.length, len(v)), np.float64) for k, v in FEATURE_NAMES.items()}
    phases: list[dict[str, Any]] = []
    obs = env.observation()
    T = 0
    while not expert.done and T < expert.length:
        t, T = T, T + 1
        if not phases or phases[-1]["name"] != expert.phase:
            phases.append({"name": expert.phase, "start": t})
        cols["observation.state"][t] = obs["state"]
        cols["observation.joints"][t] = obs["joints"]
        cols["observation.environment_state"][t] = obs["env_state"]
        pushable = pusher is not None and expert.pushable
        phase = expert.i if pusher is not None else None
        action = clip_action(expert.act(obs))
        cols["action"][t] = action
        if pusher is not None:   # never on the step that finishes a phase
            action = clip_action(pusher.command(t, action, pushable and expert.i == phase))
        obs = env.step(action)
        cols["action.joints"][t] = env.joint_targets
    ok, info = env.success()
    env.close()
    feats = {k: v[:T].astype(np.float32) for k, v in cols.items()}
    return Trajectory(feats, env.layout, ok, {k: round(float(v), 4) for k, v in info.items()}, phases,
                      pusher.spans() if pusher is not None else [])


def episode_meta(spec: EpisodeSpec, traj: Trajectory) -> dict[str, Any]:
    """The per-episode metadata stored in meta/rsclviz.json."""
    task = get_task(spec.task)
    return {
        "task_name": spec.task,
        "instruction": task.instruction,
        "family": spec.family,
        "family_name": FAMILIES[spec.family],
        "variant": spec.variant,
        "seed": spec.seed,
        "expert": spec.expert,
        "success": traj.success,
        "success_criterion": task.success_criterion,
        "success_info": traj.success_info,
        "layout": traj.layout,
        "phases": traj.phases,
        "length": int(len(traj.features["action"])),
        "fps": FPS,
        "image_size": spec.image_size,
        "cameras": list(spec.cameras),
        "mujoco_version": mujoco.__version__,
        # only with pushes: the meta of every other episode stays as it was
        **({"push_rate": spec.pushes, "pushes": traj.pushes} if spec.pushes > 0 else {}),
    }


def render_features(task: str, layout: dict[str, Any], family: int, variant: int,
                    features: dict[str, np.ndarray], *, image_size: int = 96,
                    cameras: Sequence[str] = CAMERAS) -> dict[str, np.ndarray]:
    """Images uint8 [T, H, W, 3] per camera of a stored trajectory drawn in (family, variant)."""
    view = SceneView(task, layout, family, variant, image_size=image_size, cameras=cameras)
    try:
        return view.render_trajectory(features["observation.joints"],
                                      features["observation.environment_state"])
    finally:
        view.close()


def generate_episode(spec: EpisodeSpec) -> Episode:
    """Simulate and draw one episode (deterministic in `spec`)."""
    traj = simulate(spec.task, spec.seed, spec.expert, spec.pushes)
    images = render_features(spec.task, traj.layout, spec.family, spec.variant, traj.features,
                             image_size=spec.image_size, cameras=spec.cameras)
    ep = Episode(index=spec.index, task=get_task(spec.task).instruction, features=traj.features,
                 images=images, meta=episode_meta(spec, traj))
    ep.check()
    return ep


def check_replayable(meta: dict[str, Any], features: dict[str, np.ndarray], where: str) -> None:
    """RsclvizError unless an episode carries what replay needs (an rsclviz-generated one)."""
    missing = [k for k in ("task_name", "layout") if k not in meta]
    missing += [k for k in ("observation.joints", "observation.environment_state") if k not in features]
    if missing:
        raise RsclvizError(f"{where}: cannot replay, not an rsclviz-generated episode "
                           f"(missing {', '.join(missing)})")
    if meta["task_name"] not in TASK_NAMES:
        raise RsclvizError(f"{where}: cannot replay unknown task {meta['task_name']!r}")
    j = features["observation.joints"]
    if j.ndim != 2 or j.shape[1] != arm.N_JOINTS:
        raise RsclvizError(f"{where}: observation.joints has shape {j.shape}, expected [T, {arm.N_JOINTS}]")


def replay_episode(source: Episode, *, index: int, family: int, variant: int, image_size: int = 96,
                   cameras: Sequence[str] = CAMERAS, source_name: str = "") -> Episode:
    """The source episode's stored trajectory re-drawn in (family, variant).

    Features, task and trajectory metadata are copied unchanged; images, scene ids and the
    image settings are new; `meta["replay_of"]` records where the motion came from."""
    meta = dict(source.meta)
    check_replayable(meta, source.features, f"{source_name or 'dataset'} episode {source.index}")
    features = {k: np.asarray(v) for k, v in source.features.items()}
    images = render_features(meta["task_name"], meta["layout"], family, variant, features,
                             image_size=image_size, cameras=cameras)
    meta.update({
        "family": int(family), "family_name": FAMILIES[family], "variant": int(variant),
        "image_size": int(image_size), "cameras": list(cameras),
        "replay_of": {"dataset": source_name, "episode": int(source.index),
                      "family": source.meta.get("family"), "variant": source.meta.get("variant")},
    })
    ep = Episode(index=index, task=source.task, features=features, images=images, meta=meta)
    ep.check()
    return ep
