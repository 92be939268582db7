"""Annotated frames for grounding pre-training: what a VLM's grounding data is to the paper's backbone.

Camera frames of fresh scripted-expert rollouts (seeds and scene variants no generated dataset
uses), each labelled with the world positions of the task objects in view. No robot state or
action is stored: the labels are object positions only, the arm is in the picture as in any
photo of a robot scene. Half of the frames are drawn with the arm's joints perturbed (render
only, no physics) so that where the arm is does not tell where the object is.

    frames = annotated_frames(400, cameras=("left_shoulder", "right_shoulder", "wrist"))
    frames.images    # uint8 [M, V, H, W, 3]
    frames.labels    # float32 [M, LABEL_DIM] object positions (m, world); 0 where masked
    frames.mask      # float32 [M, LABEL_DIM] 1 where the frame's task has that object

Label layout (`LABELS`): reach target xyz | pick-place cube xyz (its current pose, it moves) |
pick-place target xy | door handle xyz (it swings with the door).
"""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.sim import arm
from rsclviz.sim.model import CAMERAS
from rsclviz.sim.scenes import N_FAMILIES

# (name, task, coordinates): slices of the label vector in this order
LABELS: tuple[tuple[str, str, int], ...] = (("target", "reach", 3), ("cube", "pick_place", 3),
                                            ("place", "pick_place", 2), ("handle", "open_door", 3))
LABEL_DIM = sum(n for _, _, n in LABELS)
TASKS = ("reach", "pick_place", "open_door")
# Generated datasets draw 32-bit physics seeds and variants seed * 1e6 + index (< 2^32 for any
# generator seed below 4026): these ranges never coincide with theirs.
SEED_BASE = 1 << 32
VARIANT_BASE = 0xF000_0000


def label_slices() -> dict[str, slice]:
    """{object name: slice of the label vector}."""
    out, at = {}, 0
    for name, _, n in LABELS:
        out[name] = slice(at, at + n)
        at += n
    return out


def object_labels(task: str, layout: dict[str, Any], env_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Labels float32 [T, LABEL_DIM] and mask [LABEL_DIM] of a trajectory's frames, from its layout
    and `observation.environment_state` [T, 8] (door angle, cube position, cube quaternion)."""
    from rsclviz.sim.tasks.open_door import handle_pose

    sl = label_slices()
    T = len(env_state)
    y = np.zeros((T, LABEL_DIM), np.float32)
    m = np.zeros(LABEL_DIM, np.float32)
    if task == "reach":
        y[:, sl["target"]] = np.asarray(layout["target"], np.float32)
        m[sl["target"]] = 1
    elif task == "pick_place":
        y[:, sl["cube"]] = env_state[:, 1:4]
        y[:, sl["place"]] = np.asarray(layout["target_xy"], np.float32)
        m[sl["cube"]] = m[sl["place"]] = 1
    elif task == "open_door":
        y[:, sl["handle"]] = np.stack([handle_pose(layout, float(a))[0] for a in env_state[:, 0]])
        m[sl["handle"]] = 1
    else:
        raise RsclvizError(f"no object labels for task {task!r}")
    return y, m


@dataclass
class AnnotatedFrames:
    images: np.ndarray      # uint8 [M, V, H, W, 3], views in `cameras` order
    labels: np.ndarray      # float32 [M, LABEL_DIM]
    mask: np.ndarray        # float32 [M, LABEL_DIM]
    episode: np.ndarray     # int64 [M]: index of the rollout (0..n_episodes-1)
    family: np.ndarray      # int64 [M]
    cameras: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.labels)


@dataclass(frozen=True)
class _Job:
    index: int
    task: str
    family: int
    seed: int
    variant: int
    every: int
    arm_noise: float
    image_size: int
    cameras: tuple[str, ...]


def _episode(job: _Job) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One rollout's sampled frames: images [F, V, H, W, 3], labels [F, LABEL_DIM], mask [LABEL_DIM]."""
    from rsclviz.sim.rollout import simulate
    from rsclviz.sim.scene_view import SceneView

    traj = simulate(job.task, job.seed)
    rng = np.random.default_rng([job.seed, 0xA11])
    T = len(traj.features["action"])
    rows = np.arange(int(rng.integers(job.every)), T, job.every)
    joints = traj.features["observation.joints"][rows].astype(np.float64)
    perturb = rng.random(len(rows)) < 0.5
    joints[perturb, :arm.N_ARM] += rng.uniform(-1, 1, (int(perturb.sum()), arm.N_ARM)) * job.arm_noise
    env_state = traj.features["observation.environment_state"][rows]
    view = SceneView(job.task, traj.layout, job.family, job.variant, image_size=job.image_size, cameras=job.cameras)
    try:
        ims = view.render_trajectory(joints, env_state)
    finally:
        view.close()
    labels, mask = object_labels(job.task, traj.layout, env_state)
    return np.stack([ims[c] for c in job.cameras], 1), labels, mask


def annotated_frames(n_episodes: int, *, cameras: Sequence[str] = CAMERAS, image_size: int = 96,
                     tasks: Sequence[str] = TASKS, families: Sequence[int] = tuple(range(N_FAMILIES)),
                     every: int = 6, arm_noise: float = 0.35, seed: int = 0, workers: int = 2) -> AnnotatedFrames:
    """Every `every`-th frame (random phase) of `n_episodes` expert rollouts, tasks and families
    round-robin, each in a scene variant of its own; half the frames with each arm joint moved by
    up to `arm_noise` rad. Deterministic in the arguments (not in `workers`)."""
    if n_episodes < 1 or every < 1 or image_size < 8 or arm_noise < 0 or workers < 1:
        raise RsclvizError(f"annotated frames: need n_episodes >= 1, every >= 1, image_size >= 8, "
                           f"arm_noise >= 0, workers >= 1 (got {n_episodes}, {every}, {image_size}, "
                           f"{arm_noise}, {workers})")
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks or not families:
        raise RsclvizError(f"annotated frames: tasks must be some of {', '.join(TASKS)} and families non-empty")
    seeds = np.random.SeedSequence([int(seed), 0x6A0D]).generate_state(n_episodes, np.uint32)
    jobs = [_Job(k, tasks[k % len(tasks)], int(families[(k // len(tasks)) % len(families)]),
                 SEED_BASE + int(s), VARIANT_BASE + (int(seed) * 100_003 + k) % 0x0FFF_FFFF, every,
                 float(arm_noise), int(image_size), tuple(cameras))
            for k, s in enumerate(seeds)]
    if workers == 1 or n_episodes == 1:
        parts = [_episode(j) for j in jobs]
    else:
        from rsclviz.sim.generate import _init_worker, _worker_env
        import os

        with _worker_env(), ProcessPoolExecutor(min(workers, n_episodes), mp_context=mp.get_context("spawn"),
                                                initializer=_init_worker, initargs=(os.getpid(),)) as pool:
            parts = list(pool.map(_episode, jobs, chunksize=max(1, n_episodes // (8 * workers))))
    n = [len(p[1]) for p in parts]
    return AnnotatedFrames(
        images=np.concatenate([p[0] for p in parts]),
        labels=np.concatenate([p[1] for p in parts]),
        mask=np.concatenate([np.broadcast_to(p[2], (k, LABEL_DIM)) for p, k in zip(parts, n)]).astype(np.float32),
        episode=np.repeat(np.arange(n_episodes), n),
        family=np.repeat([j.family for j in jobs], n),
        cameras=tuple(cameras))
