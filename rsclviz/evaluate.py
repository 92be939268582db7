"""Closed-loop evaluation: run a policy in the MuJoCo tasks and score it with the generator's
success criteria.

Episodes. Evaluation episode i of (task, seed) has a randomized initial state from its own seed
stream (`SeedSequence([seed, i, EVAL_STREAM])`, disjoint from the generator's training seeds),
so two checkpoints are always scored on the identical set of initial states. Scene families
cycle over `families`; the scene variant is the generator's variant of episode i for generator
seed 0 (the scenes of the default datasets) or, with `held_out`, a variant from a range the
generator never uses (new textures, lighting, distractors).

Policy. GR00T-N1.5-style action chunking: at each re-plan the policy sees the camera views and
the state, predicts a chunk of H = 16 actions with 4 Euler flow-matching steps, and the first
`execute` actions (default all 16) are executed before it re-plans. An episode ends at the
first step where the task's success criterion holds, or at the task's time limit. The flow
noise of re-plan k of an episode is seeded by (seed, episode seed, k), and each worker steps
fixed groups of `batch` episodes in lockstep with one batched policy call per round, so the
outcomes depend on the episodes and `batch`, never on the number of workers or their timing.

With `states_from` (a dataset made by `rsclviz generate`), the episodes are instead the
initial states and scenes of that dataset's episodes of the task: a policy evaluated on its own
training data's initial states shows whether it can reproduce its demonstrations (the closed loop
works end to end), apart from whether it generalizes to new initial states.

Reported (eval.json): success rate with a 95% Wilson interval, per scene family, and per
episode: seed, family, variant, success, length.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path, check_output_file, write_json
from rsclviz.policy import load_policy
from rsclviz.progress import make_progress
from rsclviz.sim.env import TaskEnv
from rsclviz.sim.model import CAMERAS
from rsclviz.sim.plan import episode_variant
from rsclviz.sim.rollout import FEATURE_NAMES
from rsclviz.sim.scenes import FAMILIES
from rsclviz.sim.tasks import TASK_NAMES
from rsclviz.validate import MAX_SEED, MAX_WORKERS, check_int
from rsclviz.viz import require_rerun
from rsclviz.viz.viewer_data import encode_jpeg

EVAL_STREAM = 7_919  # an entropy word of the evaluation seed stream (the generator uses none)
HELD_OUT_BASE = 10 ** 12  # held-out variants start here; generated ones are < seed * 1e6 + E
EVAL_PROTOCOL = 2  # bump when the same checkpoint and episodes can give other outcomes (2: noise per
#                    (episode, re-plan) key, lockstep batches; 1 drew noise from a per-process counter)
TIME_LIMIT = {"open_door": 180, "pick_place": 180, "reach": 140}  # control steps (20 Hz)


@dataclass(frozen=True)
class EvalEpisode:
    index: int
    task: str
    family: int
    variant: int
    seed: int


def wilson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (default 95%) of a binomial proportion (scipy's binomtest);
    (0, 1) when there are no trials."""
    if n == 0:
        return (0.0, 1.0)
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def _check_request(task: str, episodes: int) -> None:
    """One-line errors for an unknown task or a non-positive episode count."""
    if task not in TASK_NAMES:
        raise RsclvizError(f"task: unknown task {task!r} (choose from {', '.join(TASK_NAMES)})")
    if episodes < 1:
        raise RsclvizError(f"episodes must be >= 1, got {episodes}")


def eval_episodes(task: str, episodes: int, families: tuple[int, ...], seed: int = 0,
                  held_out: bool = False) -> list[EvalEpisode]:
    """The evaluation episodes (see module doc); identical for every checkpoint."""
    _check_request(task, episodes)
    out = []
    for i in range(episodes):
        s = int(np.random.SeedSequence([int(seed), i, EVAL_STREAM]).generate_state(1)[0])
        variant = HELD_OUT_BASE + int(seed) * 10 ** 6 + i if held_out else episode_variant(0, i)
        out.append(EvalEpisode(i, task, int(families[i % len(families)]), int(variant), s))
    return out


def dataset_episodes(data: str | os.PathLike, task: str, episodes: int, families: tuple[int, ...],
                     held_out: bool = False, seed: int = 0) -> list[EvalEpisode]:
    """The initial states (seed, scene family, variant) of the first `episodes` episodes of `task`
    in a generated dataset whose family is in `families` (all of them when there are fewer);
    `held_out` swaps each scene variant for one the generator never uses (same physics)."""
    _check_request(task, episodes)
    ds = open_dataset(data)
    out: list[EvalEpisode] = []
    for i in ds.episode_indices:
        m = ds.episode_meta(i)
        if any(k not in m for k in ("task_name", "seed", "family", "variant")):
            raise RsclvizError(f"{ds.root}: episode {i} has no generator metadata (task_name, seed, family, "
                               "variant); `states_from` needs a dataset made by `rsclviz generate`")
        bad = [k for k in ("seed", "family", "variant") if isinstance(m[k], bool)
               or not isinstance(m[k], int) or m[k] < 0]
        if bad:
            raise RsclvizError(f"{ds.root}: episode {i} generator metadata {bad[0]!r} must be a "
                               f"non-negative integer, got {m[bad[0]]!r}")
        if m["task_name"] != task or m["family"] not in families:
            continue
        k = len(out)
        variant = HELD_OUT_BASE + int(seed) * 10 ** 6 + k if held_out else m["variant"]
        out.append(EvalEpisode(k, task, m["family"], variant, m["seed"]))
        if len(out) == episodes:
            break
    if not out:
        raise RsclvizError(f"{ds.root}: no {task} episodes in scene families {list(families)}")
    return out


Policy = Callable[[dict[str, np.ndarray], dict[str, np.ndarray], str], np.ndarray]
"""A policy maps (images {camera: uint8 [H, W, 3]}, observation, instruction) -> actions [K, 7]."""

BatchPolicy = Callable[[list, list, list, list], Sequence[np.ndarray]]
"""A batch policy maps lists of B (images, observation, instruction, key) -> B action chunks [K, 7].
key = (episode seed, re-plan index): a sampling policy draws its noise from it, so an episode's
noise does not depend on the other episodes of its batch or on its worker process (its actions
still may, in the last float32 bits: batched products round differently)."""

BATCH = 8  # episodes stepped in lockstep per worker: their policy calls are batched


def batched(policy: Policy) -> BatchPolicy:
    """A per-episode `Policy` as a `BatchPolicy` (one call per episode of the batch)."""
    return lambda images, obs, texts, keys: [policy(i, o, t) for i, o, t in zip(images, obs, texts)]


def rollout(policy: Policy, ep: EvalEpisode, image_size: int = 96, time_limit: int | None = None,
            cameras: tuple[str, ...] | None = None, record: bool = False) -> dict[str, Any]:
    """Run one episode of a per-episode `Policy`; returns {success, length, ...} (+ the trajectory
    when `record`). A `BatchPolicy` (e.g. `checkpoint_policy(run)`) goes to `rollout_batch`."""
    return rollout_batch(batched(policy), [ep], image_size, time_limit, cameras, record)[0]


def rollout_batch(policy: BatchPolicy, eps: Sequence[EvalEpisode], image_size: int = 96,
                  time_limit: int | None = None, cameras: tuple[str, ...] | None = None,
                  record: bool = False) -> list[dict[str, Any]]:
    """Run episodes in lockstep: at each round every unfinished episode renders its cameras, one
    policy call returns all their chunks, and each episode executes its chunk (stopping at success
    or its time limit). Returns one result per episode, as `rollout`."""
    cams = tuple(cameras or CAMERAS)
    envs: list[TaskEnv] = []
    try:
        for ep in eps:
            envs.append(TaskEnv(ep.task, ep.family, ep.variant, ep.seed, image_size=image_size, cameras=cams))
        n = len(eps)
        limit = [time_limit or TIME_LIMIT[ep.task] for ep in eps]
        obs = [env.reset() for env in envs]
        success, t = [False] * n, [0] * n
        states = [[o["state"]] for o in obs]
        actions: list[list[np.ndarray]] = [[] for _ in eps]
        frames: list[list[dict]] = [[] for _ in eps]
        replan: list[list[int]] = [[] for _ in eps]
        while active := [j for j in range(n) if t[j] < limit[j] and not success[j]]:
            images = [envs[j].render() for j in active]
            keys = [(eps[j].seed, len(replan[j])) for j in active]
            for j, im in zip(active, images):
                replan[j].append(t[j])
                if record:
                    frames[j].append(im)
            chunks = policy(images, [obs[j] for j in active], [envs[j].instruction for j in active], keys)
            if len(chunks) != len(active):
                raise RsclvizError(f"the policy returned {len(chunks)} action chunks for {len(active)} episodes")
            for j, chunk in zip(active, chunks):
                chunk = np.asarray(chunk, dtype=np.float64)
                if chunk.ndim != 2 or chunk.shape[1] != 7 or len(chunk) == 0:
                    raise RsclvizError(f"policy returned actions of shape {chunk.shape}, expected [K, 7]")
                for act in chunk:
                    obs[j] = envs[j].step(act)
                    t[j] += 1
                    actions[j].append(act)
                    states[j].append(obs[j]["state"])
                    success[j] = bool(envs[j].success()[0])
                    if success[j] or t[j] >= limit[j]:
                        break
        finals = [{k: float(v) for k, v in env.success()[1].items()} for env in envs]
    finally:
        for env in envs:
            env.close()
    out = []
    for j, ep in enumerate(eps):
        r = {**asdict(ep), "success": success[j], "length": t[j], "final": finals[j]}
        if record:
            r["trajectory"] = {"states": np.array(states[j]), "actions": np.array(actions[j]).reshape(-1, 7),
                               "frames": frames[j], "replan_steps": replan[j]}
        out.append(r)
    return out


def noise_seed(seed: int, key: tuple[int, int]) -> int:
    """The flow-matching noise seed of re-plan key[1] of the episode with seed key[0]."""
    return int(np.random.SeedSequence([int(seed), int(key[0]), int(key[1]), EVAL_STREAM]).generate_state(1)[0])


def checkpoint_policy(run: str | os.PathLike, execute: int = 16, seed: int = 0) -> BatchPolicy:
    """A `BatchPolicy` from a trained rsclviz checkpoint: one batched forward pass per call,
    noise from each request's key, the first `execute` actions of each chunk."""
    return loaded_policy(load_policy(run), execute, seed)


def loaded_policy(pol: Any, execute: int = 16, seed: int = 0) -> BatchPolicy:
    """`checkpoint_policy` of an already loaded `rsclviz.policy.Policy`."""
    cams = list(pol.backbone.cameras)
    horizon, adim = pol.config.horizon, pol.vla.action_dim
    parts = ("state", "objects") if pol.config.oracle_objects else ("state",)   # see TrainConfig.oracle_objects

    def act(images, obs, texts, keys):
        missing = sorted({c for im in images for c in cams if c not in im})
        if missing:
            raise RsclvizError(f"the environment does not render the camera(s) {missing}")
        img = np.stack([np.stack([im[c] for c in cams]) for im in images])  # [B, V, H, W, 3]
        noise = torch.stack([torch.randn(horizon, adim, generator=torch.Generator().manual_seed(noise_seed(seed, k)))
                             for k in keys])
        with torch.inference_mode():
            tokens = pol.encode(img, list(texts))
            state = torch.as_tensor(np.stack([np.concatenate([o[k] for k in parts]) for o in obs]),
                                    dtype=torch.float32)
            chunks = pol.predict(tokens, state, noise=noise, instructions=list(texts))
        return list(chunks[:, :execute].numpy())

    return act


def zero_policy(images, obs, instruction) -> np.ndarray:
    """Holds still with the gripper open (the floor any trained policy must beat)."""
    return np.zeros((16, 7))


_WORKER: dict[str, Any] = {}


def _init_worker(run: str, execute: int, seed: int, record: bool = False) -> None:
    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER["policy"] = batched(zero_policy) if run == "zero" else checkpoint_policy(run, execute, seed)
    _WORKER["record"] = record


def _work(args: tuple[list[EvalEpisode], int]) -> list[dict[str, Any]]:
    eps, image_size = args
    return rollout_batch(_WORKER["policy"], eps, image_size=image_size, record=_WORKER.get("record", False))


# episodes stepped together (their renders and policy inputs are held at once) and episodes
# per call: bounds with a message rather than an exhausted machine
MAX_BATCH = 256
MAX_EPISODES = 100_000


def evaluate(run: str | os.PathLike, task: str, episodes: int = 50, families: tuple[int, ...] = (0, 1, 2, 3),
             held_out: bool = False, seed: int = 0, workers: int = 2, image_size: int | None = None,
             execute: int = 16, progress: bool = True, record_rrd: str | os.PathLike | None = None,
             states_from: str | os.PathLike | None = None, batch: int = BATCH) -> dict[str, Any]:
    """Score a checkpoint (or `run="zero"`, the zero-action policy) on `episodes` episodes (of
    the evaluation seed stream, or of the dataset `states_from`: see the module doc); with
    `record_rrd`, also write a Rerun recording of the rollouts (see `save_rollouts_rrd`).

    Episodes run in fixed consecutive groups of `batch` (stepped in lockstep, policy calls
    batched), whatever the number of workers: batched float32 products differ from unbatched
    ones in the last bits, so outcomes are a function of (episodes, batch) only."""
    check_int("workers", workers, 1, MAX_WORKERS)
    check_int("batch", batch, 1, MAX_BATCH)
    check_int("episodes", episodes, 1, MAX_EPISODES)
    check_int("seed", seed, 0, MAX_SEED)
    if not 1 <= execute <= 16:
        raise RsclvizError(f"execute must be in 1..16, got {execute}")
    if record_rrd is not None:
        check_output_file(record_rrd)
    if run != "zero":
        pol = load_policy(run)  # fail fast on a bad checkpoint, and learn its camera size
        size = image_size or _trained_image_size(pol.info)
    else:
        size = image_size or 96
    if states_from is None:
        specs = eval_episodes(task, episodes, tuple(families), seed, held_out)
    else:
        specs = dataset_episodes(states_from, task, episodes, tuple(families), held_out, seed)
    jobs = [(specs[i:i + batch], size) for i in range(0, len(specs), batch)]
    record = record_rrd is not None
    if record:
        require_rerun("`record_rrd`")  # before any rollout
    results: list[dict[str, Any]] = []

    def collect(groups) -> None:
        with make_progress() if progress else contextlib.nullcontext() as bar:
            tid = bar.add_task(f"evaluate {task}", total=len(specs), info="") if progress else None
            for group in groups:
                results.extend(group)
                if progress:
                    bar.update(tid, advance=len(group),
                               info=f"{sum(r['success'] for r in results)} successes")

    if workers <= 1:
        _init_worker(str(run), execute, seed, record)
        collect(_work(j) for j in jobs)
    else:
        # an executor (not mp.Pool): a worker that dies raises BrokenProcessPool instead of
        # being respawned forever (e.g. when the calling script cannot be re-imported by spawn)
        try:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                     initargs=(str(run), execute, seed, record)) as pool:
                collect(pool.map(_work, jobs))
        except BrokenProcessPool:
            raise RsclvizError("an evaluation worker process died (out of memory, or a script without "
                               "an `if __name__ == '__main__':` guard); try `workers=1`") from None
    if record:
        save_rollouts_rrd(results, record_rrd)
        for r in results:
            r.pop("trajectory", None)
    return summarize(results, run=str(run), task=task, held_out=held_out, seed=seed, execute=execute,
                     image_size=size, states_from=None if states_from is None else os.fspath(states_from),
                     batch=batch, version=EVAL_PROTOCOL)


def _trained_image_size(info: dict) -> int:
    """The camera resolution of the training dataset (96 when it cannot be read)."""
    try:
        ds = open_dataset(info["dataset"]["path"])
        return int(ds.camera_resolution(ds.cameras[0])[0])
    except (KeyError, IndexError, RsclvizError):
        return 96


def summarize(results: list[dict[str, Any]], **protocol: Any) -> dict[str, Any]:
    """eval.json content from per-episode results."""
    n = len(results)
    k = sum(r["success"] for r in results)
    per_family = {}
    for f in sorted({r["family"] for r in results}):
        rs = [r for r in results if r["family"] == f]
        kf = sum(r["success"] for r in rs)
        per_family[FAMILIES[f]] = {"episodes": len(rs), "successes": kf, "success_rate": kf / len(rs),
                                   "ci95": list(wilson(kf, len(rs)))}
    return {"protocol": {**protocol, "time_limit": TIME_LIMIT[protocol["task"]], "horizon": 16,
                         "euler_steps": 4},
            "episodes": n, "successes": k, "success_rate": k / n if n else float("nan"),
            "ci95": list(wilson(k, n)), "per_family": per_family,
            "mean_length": float(np.mean([r["length"] for r in results])) if n else None,
            "per_episode": results}


def write_eval(out: str | os.PathLike, result: dict[str, Any]) -> Path:
    path = Path(out) / "eval.json"
    write_json(path, result)
    return path


def save_rollouts_rrd(results: list[dict[str, Any]], path: str | os.PathLike) -> Path:
    """Rerun recording of recorded rollouts (`rollout(..., record=True)` results), atomically.

    Per episode i, on the timeline `step` (control steps): `/rollouts/ep_i/camera/<cam>` (JPEG
    frames at every re-plan), `/rollouts/ep_i/state/<dim>` and `/rollouts/ep_i/action/<dim>`
    (Scalars), `/rollouts/ep_i/info` (task, scene, success) — all bulk-logged with send_columns.
    """
    # lazy: rerun-sdk is the optional `viewer` extra (require_rerun checked it before any rollout)
    import rerun as rr

    path = Path(path)
    if path.suffix != ".rrd":
        raise RsclvizError(f"{path}: the recording file must end in .rrd")
    state_names = FEATURE_NAMES["observation.state"]
    action_names = FEATURE_NAMES["action"]
    with atomic_path(path, suffix=".rrd") as tmp:
        rec = rr.RecordingStream("rsclviz-evaluate")
        rec.save(tmp)
        try:
            for r in results:
                traj = r.get("trajectory")
                if traj is None:
                    raise RsclvizError("save_rollouts_rrd needs results recorded with record=True")
                base = f"/rollouts/ep_{r['index']:03d}"
                steps = np.arange(len(traj["states"]))
                for j, name in enumerate(state_names):
                    rec.send_columns(f"{base}/state/{name}", indexes=[rr.TimeColumn("step", sequence=steps)],
                                     columns=rr.Scalars.columns(scalars=traj["states"][:, j].astype(np.float64)))
                if len(traj["actions"]):
                    a_steps = np.arange(1, len(traj["actions"]) + 1)
                    for j, name in enumerate(action_names):
                        rec.send_columns(f"{base}/action/{name}", indexes=[rr.TimeColumn("step", sequence=a_steps)],
                                         columns=rr.Scalars.columns(scalars=traj["actions"][:, j].astype(np.float64)))
                replan = np.asarray(traj["replan_steps"])
                for cam in (traj["frames"][0] if traj["frames"] else {}):
                    rec.log(f"{base}/camera/{cam}", rr.EncodedImage.from_fields(media_type="image/jpeg"),
                            static=True)
                    blobs = encode_jpeg(np.stack([f[cam] for f in traj["frames"]]), 80)
                    rec.send_columns(f"{base}/camera/{cam}", indexes=[rr.TimeColumn("step", sequence=replan)],
                                     columns=rr.EncodedImage.columns(blob=blobs))
                rec.log(f"{base}/info", rr.TextDocument(
                    f"task {r['task']}, family {r['family']}, variant {r['variant']}, seed {r['seed']}: "
                    f"{'success' if r['success'] else 'failure'} after {r['length']} steps"), static=True)
            rec.flush()
        finally:
            rec.disconnect()
    return path
