"""Annotated frames for grounding pre-training: what a VLM's grounding data is to the paper's backbone.

Camera frames of fresh scenes (layouts, seeds and scene variants no generated dataset uses), the
arm in poses of scripted-expert rollouts, each frame labelled with the world positions of the
task objects. No robot state or action is stored: the labels are object positions only, the
arm is in the picture as in any photo of a robot scene. Half of the frames are drawn with the
arm's joints perturbed (render only, no physics) so that where the arm is does not tell where
the object is. With `own_arm` > 0 that fraction of the scenes instead shows the arm of an expert
rollout in the scene's own layout (unperturbed): the gripper over, at and around its own object,
covering it as in every demonstration's last phases, which bank poses (other layouts) almost
never show.

    frames = annotated_frames(1500, cameras=("left_shoulder", "right_shoulder", "wrist"))
    frames.images    # uint8 [M, V, H, W, 3]
    frames.labels    # float32 [M, LABEL_DIM] object positions (m, world); 0 where masked
    frames.mask      # float32 [M, LABEL_DIM] 1 where the frame's task has that object
    frames.pixels    # float32 [M, V, len(LABELS), 3] where each object is in each view: (u, v, depth)
                     # (SceneView.project; the place target at the table surface)

Label layout (`LABELS`): reach target xyz | pick-place cube xyz (its current pose, it moves) |
pick-place target xy | door handle xyz (it swings with the door).
"""

from __future__ import annotations

import functools
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.sim import arm
from rsclviz.sim.arm import TABLE_Z
from rsclviz.sim.env import layout_rng
from rsclviz.sim.model import CAMERAS
from rsclviz.sim.rollout import simulate
from rsclviz.sim.scene_view import SceneView
from rsclviz.sim.scenes import N_FAMILIES
from rsclviz.sim.tasks import get_task
from rsclviz.sim.tasks.open_door import handle_pose
from rsclviz.workers import spawn_pool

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


def label_mask(task: str) -> np.ndarray:
    """float32 [LABEL_DIM]: 1 on the label slices of `task`'s objects (`LABELS`)."""
    m = np.zeros(LABEL_DIM, np.float32)
    for (name, t, _), sl in zip(LABELS, label_slices().values()):
        m[sl] = float(t == task)
    return m


def instruction_owners(instructions: Sequence[str]) -> np.ndarray:
    """bool [B, LABEL_DIM]: the label coordinates of the objects of the task each instruction
    names (a generated task's instruction, exactly: `rsclviz.sim.tasks`); RsclvizError for any
    other text, as the decoder would otherwise read a made-up mask."""
    tasks = {get_task(t).instruction: t for t in TASKS}
    out = np.zeros((len(instructions), LABEL_DIM), bool)
    for j, text in enumerate(instructions):
        if text not in tasks:
            names = "; ".join(repr(k) for k in tasks)
            raise RsclvizError(f"perceived_own_task: the instruction {str(text)[:80]!r} names none of the "
                               f"generated tasks ({names})")
        out[j] = label_mask(tasks[text]) > 0
    return out


def object_labels(task: str, layout: dict[str, Any], env_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Labels float32 [T, LABEL_DIM] and mask [LABEL_DIM] of a trajectory's frames, from its layout
    and `observation.environment_state` [T, 8] (door angle, cube position, cube quaternion)."""
    sl = label_slices()
    y = np.zeros((len(env_state), LABEL_DIM), np.float32)
    if task == "reach":
        y[:, sl["target"]] = np.asarray(layout["target"], np.float32)
    elif task == "pick_place":
        y[:, sl["cube"]] = env_state[:, 1:4]
        y[:, sl["place"]] = np.asarray(layout["target_xy"], np.float32)
    elif task == "open_door":
        y[:, sl["handle"]] = np.stack([handle_pose(layout, float(a))[0] for a in env_state[:, 0]])
    else:
        raise RsclvizError(f"no object labels for task {task!r}")
    return y, label_mask(task)


def oracle_objects(labels: np.ndarray, mask: np.ndarray, state: np.ndarray) -> np.ndarray:
    """What a perception-oracle model (`TrainConfig.oracle_objects`) reads beside the state: each
    task object's true position relative to the TCP, float32 [T, LABEL_DIM] (object - TCP in
    world axes; the place target's xy - TCP xy), 0 for the objects of other tasks.

    From `object_labels`' labels [T, LABEL_DIM] and mask [LABEL_DIM] and the states [T, S] (TCP
    position first). Relative, not world, coordinates: the same information given the state, what
    the experts act on (goal - TCP), and every coordinate passes through 0 where the gripper meets
    the object, so the 0 of an absent object lies inside each dimension's range. Measured
    2026-12-22 (paper preset, 1600 steps, seed 0, reach / open_door / pick_place of 20): world
    coordinates with 0 for absent objects, which squeezes the reach target's height into a fifth
    of its normalised range, 14 / 5 / 3 (the reach misses stall 4-10 cm off, mostly in z; 19 / 14
    / 8 after 3x the steps); world coordinates with absent objects at their range's midpoint
    20 / 8 / 5; relative 20 / 14 / 9 (README, Status)."""
    tcp_dim = np.concatenate([np.arange(n) for _, _, n in LABELS])       # x, y, z | x, y, z | x, y | ...
    state = np.asarray(state, np.float32).reshape(len(labels), -1)
    return ((np.asarray(labels, np.float32) - state[:, tcp_dim]) * np.asarray(mask, np.float32)).astype(np.float32)


def object_points(labels: np.ndarray) -> np.ndarray:
    """Labels [T, LABEL_DIM] -> one world point per object of `LABELS` [T, len(LABELS), 3] (a 2-d
    label, the place target, lies on the table surface)."""
    pts = np.full((len(labels), len(LABELS), 3), TABLE_Z, np.float64)
    for k, sl in enumerate(label_slices().values()):
        pts[:, k, :sl.stop - sl.start] = labels[:, sl]
    return pts


@dataclass
class AnnotatedFrames:
    images: np.ndarray      # uint8 [M, V, H, W, 3], views in `cameras` order
    labels: np.ndarray      # float32 [M, LABEL_DIM]
    mask: np.ndarray        # float32 [M, LABEL_DIM]
    episode: np.ndarray     # int64 [M]: index of the scene (0..n_scenes-1), one layout each
    family: np.ndarray      # int64 [M]
    task: np.ndarray        # str [M]: the scene's task (its instruction is the text a backbone reads)
    cameras: tuple[str, ...]
    pixels: np.ndarray      # float32 [M, V, len(LABELS), 3]: (u, v, depth) of each object in each view

    def __len__(self) -> int:
        return len(self.labels)


@dataclass(frozen=True)
class _Pose:
    """One frame of a bank rollout: arm and fingers, environment state, and whether the task's
    object has left its initial pose yet (then it is where the arm put it)."""
    joints: np.ndarray      # [9]
    env_state: np.ndarray   # [8]
    moved: bool


@functools.lru_cache(maxsize=16)
def pose_bank(task: str, rollouts: int, seed: int) -> tuple[_Pose, ...]:
    """Every frame of `rollouts` simulated expert rollouts of `task` (seeds no dataset uses).

    Kept per process (a pure function of its arguments, its arrays read-only): simulating the
    default 24 rollouts per task is ~5 s on a 2-core machine, paid again by every pre-training
    in one process otherwise (the analyses' sweeps, the tests)."""
    seeds = np.random.SeedSequence([int(seed), 0xBA4C, TASKS.index(task)]).generate_state(rollouts, np.uint32)
    out = []
    for s in seeds:
        f = simulate(task, SEED_BASE + int(s)).features
        env = f["observation.environment_state"]
        moved = np.abs(env - env[0]).max(1) > 1e-4
        out += [_Pose(_frozen(j), _frozen(e), bool(m)) for j, e, m in zip(f["observation.joints"], env, moved)]
    return tuple(out)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a)            # its own copy, not a view into the rollout's arrays
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class _Scene:
    index: int
    task: str
    family: int
    seed: int
    variant: int


def _own_poses(task: str, seed: int, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(joints [n, 9], env_state [n, 8]) of `n` random frames of the expert's rollout from the
    scene's own seed (its layout: `TaskEnv` samples it from `layout_rng(task, seed)` as the scene
    does); the objects are where that rollout has them."""
    f = simulate(task, seed).features
    t = rng.integers(len(f["action"]), size=n)
    return (f["observation.joints"][t].astype(np.float64),
            f["observation.environment_state"][t].astype(np.float64))


def _render_scenes(job: tuple[list[_Scene], dict[str, list[_Pose]], int, float, int, tuple[str, ...], float, float]):
    """Frames of each scene: its own layout (objects at their initial pose unless a bank pose has
    moved them), the arm from random bank poses of its task, half of them perturbed, or, for a
    fraction `own_arm` of the scenes, from the expert's rollout in that layout (`_own_poses`), half
    of those frames with the arm's joints moved by up to `own_noise` rad each. Consecutive scenes
    of one task, family and variant share a render model (`SceneView.relayout`)."""
    scenes, bank, per_scene, arm_noise, image_size, cameras, own_arm, own_noise = job
    out = []
    view, key = None, None
    try:
        for sc in scenes:
            rng = np.random.default_rng([sc.seed, 0xA11])
            task = get_task(sc.task)
            layout = task.sample_layout(layout_rng(sc.task, sc.seed))
            if key != (sc.task, sc.family, sc.variant):
                if view is not None:
                    view.close()
                view = SceneView(sc.task, layout, sc.family, sc.variant, image_size=image_size, cameras=cameras)
                key = (sc.task, sc.family, sc.variant)
            view.relayout(layout)
            own = task.initial_env_state(layout)
            poses = [bank[sc.task][i] for i in rng.integers(len(bank[sc.task]), size=per_scene)]
            joints = np.stack([p.joints for p in poses]).astype(np.float64)
            env_state = np.stack([p.env_state if p.moved else own for p in poses]).astype(np.float64)
            perturb = rng.random(per_scene) < 0.5
            joints[perturb, :arm.N_ARM] += rng.uniform(-1, 1, (int(perturb.sum()), arm.N_ARM)) * arm_noise
            own_rng = np.random.default_rng([sc.seed, 0x0A4])   # its own stream: own_arm 0 draws as before
            if own_arm > 0 and own_rng.random() < own_arm:
                joints, env_state = _own_poses(sc.task, sc.seed, per_scene, own_rng)
                if own_noise > 0:   # drawn only then: own_noise 0 renders exactly as before
                    moved = own_rng.random(per_scene) < 0.5
                    joints[moved, :arm.N_ARM] += own_rng.uniform(-1, 1, (int(moved.sum()), arm.N_ARM)) * own_noise
            ims = view.render_trajectory(joints, env_state)
            labels, mask = object_labels(sc.task, layout, env_state.astype(np.float32))
            pix = view.project_trajectory(joints, env_state, object_points(labels))
            out.append((np.stack([ims[c] for c in cameras], 1), labels, mask, pix.astype(np.float32)))
    finally:
        if view is not None:
            view.close()
    return out


def annotated_frames(n_scenes: int, *, cameras: Sequence[str] = CAMERAS, image_size: int = 96,
                     tasks: Sequence[str] = TASKS, families: Sequence[int] = tuple(range(N_FAMILIES)),
                     per_scene: int = 4, per_view: int = 4, bank_rollouts: int = 24, arm_noise: float = 0.35,
                     seed: int = 0, workers: int = 2, own_arm: float = 0.0, own_noise: float = 0.0) -> AnnotatedFrames:
    """`per_scene` frames of each of `n_scenes` scenes (tasks and families round-robin, a layout
    and scene variant each). Diversity of object positions is what a position read-out needs
    (measured: 400 rollouts x every 6th frame left the reach target at the mean's error), and a
    rollout costs ~25 frames' rendering in physics, so the arm poses come from a bank of
    `bank_rollouts` simulated expert rollouts per task, reused across scenes: a scene's objects
    are at their own initial pose, or where the bank pose's arm has moved them (grasped cube,
    opened door). Blocks of `per_view` consecutive scenes share task, family and scene variant, so
    one compiled render model draws them all (compiling costs ~10 frames' rendering). `own_arm`:
    the fraction of scenes whose arm comes from an expert rollout in their own layout instead
    (each costs one rollout, ~0.2 s); `own_noise` (rad): half of those frames with each arm joint
    moved uniformly within +-own_noise (render only), so that the gripper is also seen near, not
    only exactly on, the expert's path (a policy's own approach is off it). Deterministic in the
    arguments (not in `workers`)."""
    if not 0 <= own_arm <= 1:
        raise RsclvizError(f"annotated frames: own_arm must be in [0, 1], got {own_arm}")
    if not 0 <= own_noise <= 1:
        raise RsclvizError(f"annotated frames: own_noise must be in [0, 1] rad, got {own_noise}")
    if n_scenes < 1 or per_scene < 1 or per_view < 1 or bank_rollouts < 1 or image_size < 8 or arm_noise < 0 or workers < 1:
        raise RsclvizError(f"annotated frames: need n_scenes, per_scene, bank_rollouts, workers >= 1, "
                           f"image_size >= 8, arm_noise >= 0 (got {n_scenes}, {per_scene}, {bank_rollouts}, "
                           f"{workers}, {image_size}, {arm_noise})")
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks or not families:
        raise RsclvizError(f"annotated frames: tasks must be some of {', '.join(TASKS)} and families non-empty")
    bank = {t: pose_bank(t, bank_rollouts, seed) for t in tasks}
    seeds = np.random.SeedSequence([int(seed), 0x6A0D]).generate_state(n_scenes, np.uint32)
    block = lambda k: k // per_view  # noqa: E731 - scenes of one render model
    scenes = [_Scene(k, tasks[block(k) % len(tasks)], int(families[(block(k) // len(tasks)) % len(families)]),
                     SEED_BASE + int(s), VARIANT_BASE + (int(seed) * 100_003 + block(k)) % 0x0FFF_FFFF)
              for k, s in enumerate(seeds)]
    size = per_view * max(1, min(50 // per_view, -(-n_scenes // (4 * workers * per_view))))  # whole blocks
    chunks = [scenes[i:i + size] for i in range(0, n_scenes, size)]
    jobs = [(c, {t: bank[t] for t in {sc.task for sc in c}}, per_scene, float(arm_noise), int(image_size),
             tuple(cameras), float(own_arm), float(own_noise)) for c in chunks]
    if workers == 1 or len(jobs) == 1:
        parts = [r for j in jobs for r in _render_scenes(j)]
    else:
        try:
            with spawn_pool(min(workers, len(jobs))) as pool:
                parts = [r for rs in pool.map(_render_scenes, jobs) for r in rs]
        except BrokenProcessPool:
            raise RsclvizError("a render worker process died (out of memory, or a script without an "
                               "`if __name__ == '__main__':` guard); try `workers=1`") from None
    return AnnotatedFrames(
        images=np.concatenate([p[0] for p in parts]),
        labels=np.concatenate([p[1] for p in parts]),
        mask=np.concatenate([np.broadcast_to(p[2], (per_scene, LABEL_DIM)) for p in parts]).astype(np.float32),
        episode=np.repeat(np.arange(n_scenes), per_scene),
        family=np.repeat([sc.family for sc in scenes], per_scene),
        task=np.repeat([sc.task for sc in scenes], per_scene),
        cameras=tuple(cameras),
        pixels=np.concatenate([p[3] for p in parts]))
