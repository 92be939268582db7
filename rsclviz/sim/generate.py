"""`generate`: the episodes of a plan, made by a pool of worker processes, assembled into a
LeRobot v3.0 dataset.

- Workers are spawned (`rsclviz.workers`) and each creates its own GL context on its first episode.
  Each worker writes its finished episode straight to the staging folder (`rsclviz.sim.staging`)
  and reports back only a few numbers, so the parent never holds images.
- Resumable: a killed run restarted with the same arguments makes only the missing episodes;
  since every episode is a pure function of its spec, the result equals an uninterrupted run.
- Assembly streams the staged episodes, in index order, through `write_dataset` (atomic), then
  removes the staging folder.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

from rsclviz.datasets.lerobot_v3 import write_dataset
from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.io import check_output_dir
from rsclviz.progress import make_progress
from rsclviz.sim import staging
from rsclviz.sim.plan import GenerateArgs, ReplaySpec, plan_generation, plan_replay
from rsclviz.sim.rollout import (FEATURE_DOCS, FEATURE_NAMES, FPS, ROBOT_TYPE, EpisodeSpec,
                                 check_replayable, generate_episode, replay_episode)
from rsclviz.sim.scenes import FAMILIES
from rsclviz.sim.tasks import TASKS
from rsclviz.validate import MAX_WORKERS, check_int
from rsclviz.workers import spawn_pool


@dataclass
class GenerateResult:
    out: Path
    episodes: int
    frames: int
    made: int                      # episodes made by this run (the rest were staged before)
    seconds: float                 # wall time of the whole run
    seconds_episodes: float = 0.0  # ... of simulating + rendering (the worker pool)
    seconds_write: float = 0.0     # ... of assembling the dataset (PNG encoding, parquet)
    success: dict[str, list[int]] = field(default_factory=dict)  # task -> [successes, episodes]


def generate(out: str | os.PathLike, args: GenerateArgs, *, workers: int = 2, progress: bool = True,
             overwrite: bool = False) -> GenerateResult:
    """Make (or finish) the dataset `out` described by `args`."""
    out = Path(out)
    t0 = time.perf_counter()
    check_int("workers", workers, 1, MAX_WORKERS)
    check_output_dir(out)
    if out.is_file() or (out.is_dir() and any(out.iterdir()) and not overwrite):
        raise RsclvizError(f"{out}: already exists (pass `overwrite=True` to replace it)")
    specs: Sequence[EpisodeSpec | ReplaySpec]
    if args.replay_from is None:
        specs = plan_generation(args)
    else:
        specs = _replay_specs(out, args)
    stage = staging.staging_dir(out)
    done = set(staging.open_stage(stage, args.to_json()))
    todo = [s for s in specs if s.index not in done]
    _run(todo, stage, workers=workers, progress=progress, total=len(specs), already=len(done))
    t1 = time.perf_counter()

    missing = sorted(set(range(len(specs))) - set(staging.finished(stage)))
    if missing:
        raise RsclvizError(f"{stage}: episodes {missing[:5]} were not made; rerun to finish them")
    result = GenerateResult(out, len(specs), 0, len(todo), 0.0)
    for i in range(len(specs)):
        meta = staging.load_meta(stage, i)
        ok = result.success.setdefault(meta["task_name"], [0, 0])
        ok[0] += bool(meta["success"])
        ok[1] += 1
        result.frames += int(meta["length"])

    t2 = time.perf_counter()
    write_dataset(out, staging.StagedEpisodes(stage, len(specs)), fps=FPS, robot_type=ROBOT_TYPE,
                  feature_names=FEATURE_NAMES, dataset_meta=dataset_meta(args), progress=progress,
                  overwrite=overwrite)
    staging.remove_stage(stage)
    t3 = time.perf_counter()
    result.seconds, result.seconds_episodes, result.seconds_write = t3 - t0, t1 - t0, t3 - t2
    return result


def dataset_meta(args: GenerateArgs) -> dict[str, Any]:
    """Dataset-level metadata (meta/rsclviz.json "dataset"); deterministic in `args`."""
    return {
        "generator": "rsclviz generate",
        "args": args.to_json(),
        "fps": FPS,
        "cameras": list(args.cameras),
        "families": list(FAMILIES),
        "tasks": {name: {"instruction": t.instruction, "success_criterion": t.success_criterion}
                  for name, t in TASKS.items() if name in args.tasks or args.replay_from},
        "features": FEATURE_DOCS,
        "control": "20 Hz; action = TCP delta pose + gripper command, tracked by damped-least-"
                   "squares IK and joint position servos (see rsclviz.sim.env)",
    }


def _replay_specs(out: Path, args: GenerateArgs) -> list[ReplaySpec]:
    src = Path(args.replay_from)
    if src.resolve() == out.resolve():
        raise RsclvizError(f"{out}: `out` must differ from `replay_from`")
    ds = open_dataset(src)
    indices = ds.episode_indices
    if not indices:
        raise RsclvizError(f"{src}: has no episodes to replay")
    tasks = []
    for i in indices:
        meta = ds.episode_meta(i)
        check_replayable(meta, {"observation.joints": _Shape(ds, "observation.joints"),
                                "observation.environment_state": _Shape(ds, "observation.environment_state")},
                         f"{src} episode {i}")
        tasks.append(meta["task_name"])
    return plan_replay(args, tasks, indices)


class _Shape:
    """Stands in for a feature array in `check_replayable` (only .ndim/.shape are used)."""

    def __init__(self, ds: Any, key: str):
        if key not in ds.features:
            raise RsclvizError(f"{ds.root}: cannot replay, no feature {key!r} (not an rsclviz-generated dataset)")
        self.shape = (0, *ds.features[key]["shape"])
        self.ndim = len(self.shape)


# -- running the jobs -------------------------------------------------------------------------
def _run(todo: list, stage: Path, *, workers: int, progress: bool, total: int, already: int) -> None:
    jobs = [(spec, str(stage)) for spec in todo]
    with _bar(progress, total, already) as advance:
        if not jobs:
            return
        if workers == 1 or len(jobs) == 1:
            for job in jobs:
                advance(*work(job))
            return
        # spawn_pool cancels the queued jobs and stops the workers on any exception (Ctrl-C too)
        with spawn_pool(min(workers, len(jobs))) as pool:
            try:
                futures = [pool.submit(work, job) for job in jobs]
                for fut in as_completed(futures):
                    advance(*fut.result())
            except BrokenProcessPool:
                raise RsclvizError(f"{stage}: a worker process died (out of memory or a crash); "
                                   f"rerun to resume the missing episodes") from None


def work(job: tuple[EpisodeSpec | ReplaySpec, str]) -> tuple[int, bool]:
    """Make one episode and stage it (runs in a worker process); returns (index, success)."""
    spec, stage = job
    if isinstance(spec, ReplaySpec):
        source = _open_source(spec.source).load_episode(spec.source_index, images=False)
        ep = replay_episode(source, index=spec.index, family=spec.family, variant=spec.variant,
                            image_size=spec.image_size, cameras=spec.cameras, source_name=spec.source)
    else:
        ep = generate_episode(spec)
    staging.save_episode(Path(stage), ep)
    return ep.index, bool(ep.meta["success"])


_SOURCES: dict[str, Any] = {}


def _open_source(path: str) -> Any:
    if path not in _SOURCES:
        _SOURCES[path] = open_dataset(path)
    return _SOURCES[path]


@contextmanager
def _bar(enabled: bool, total: int, already: int) -> Iterator[Any]:
    """advance(index, success) callback, with a rich progress bar when enabled."""
    counts = {"ok": 0, "n": 0}

    def note(index: int, success: bool) -> None:
        counts["n"] += 1
        counts["ok"] += bool(success)

    if not enabled:
        yield note
        return
    with make_progress() as bar:
        task = bar.add_task("simulating + rendering", total=total, completed=already,
                            info=f"{already} resumed" if already else "")

        def advance(index: int, success: bool) -> None:
            note(index, success)
            info = f"expert success {counts['ok']}/{counts['n']}"
            if already:
                info += f", {already} resumed"
            bar.update(task, advance=1, info=info)

        yield advance
