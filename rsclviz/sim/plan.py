"""What `rsclviz generate` makes: presets, validated arguments and the per-episode plan.

Spreading: `episodes` (the total) is split over the tasks as evenly as possible (task-major
order: all episodes of the first task, then the next, ...); episode k of the t-th task is in
scene family `families[(k + t) % len(families)]`. Episode i gets its own scene variant
`seed * 1_000_000 + i` and its own physics seed drawn from (seed, i), so every episode is in its
own scene and the whole dataset is a pure function of the arguments.

Replay (`replay_from`): episode i of the new dataset is episode i of the source re-drawn in a
scene chosen by the same rule (tasks taken from the source episodes).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.sim.model import CAMERAS
from rsclviz.sim.rollout import EXPERTS, EpisodeSpec
from rsclviz.sim.scenes import FAMILIES, family_id
from rsclviz.sim.tasks import TASK_NAMES
from rsclviz.sim.pushes import MAX_RATE
from rsclviz.validate import MAX_SEED, check_int, check_number

PRESETS: dict[str, dict[str, Any]] = {
    # a few dozen episodes: the demo pipeline and tests (each task in each family twice)
    "quick": {"episodes": 24},
    # RS-CL Appendix B.3 analysis setting scaled to 2 CPU cores: 240 episodes over the three
    # tasks and all four families (~100 frames each, 3 views, 96x96)
    "paper": {"episodes": 240},
}
FORMAT_VERSION = 3  # of the staging folder; bump when episode contents change (2: family-styled
                    # scenes; 3: a magenta reach target and half-saturated props)
MIN_IMAGE, MAX_IMAGE = 16, 1024
VARIANT_STRIDE = 1_000_000


@dataclass(frozen=True)
class GenerateArgs:
    """Everything that determines the dataset's contents (not how many workers build it)."""

    episodes: int | None
    tasks: tuple[str, ...]
    families: tuple[int, ...]
    image_size: int
    seed: int
    cameras: tuple[str, ...] = CAMERAS
    replay_from: str | None = None
    preset: str | None = None
    expert: str = "scripted"        # a key of rsclviz.sim.rollout.EXPERTS
    pushes: float = 0.0             # push rate of the feedback expert (rsclviz.sim.pushes)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["tasks"], d["families"], d["cameras"] = list(self.tasks), list(self.families), list(self.cameras)
        d["format_version"] = FORMAT_VERSION
        if self.expert == "scripted":
            # absent means scripted: staging folders and pipeline stages made before the
            # feedback expert existed keep their arguments and digests, and resume
            del d["expert"]
        if self.pushes == 0:
            del d["pushes"]   # absent means none: digests of earlier datasets are unchanged
        return d


def parse_list(text: str | None, what: str) -> list[str]:
    """'a,b, c' -> ['a', 'b', 'c']; RsclvizError for empty items or duplicates."""
    if text is None:
        return []
    items = [s.strip() for s in text.split(",")]
    if not all(items):
        raise RsclvizError(f"--{what}: empty item in {text!r}")
    dup = sorted({s for s in items if items.count(s) > 1})
    if dup:
        raise RsclvizError(f"--{what}: {dup[0]!r} is listed twice")
    return items


def make_args(*, preset: str | None, episodes: int | None, tasks: str | None, families: str | None,
              image_size: int, seed: int, replay_from: str | None, expert: str = "scripted",
              pushes: float = 0.0) -> GenerateArgs:
    """Validate the CLI options (RsclvizError, one line, for anything wrong)."""
    if expert not in EXPERTS:
        raise RsclvizError(f"expert: unknown expert {expert!r} (choose from {', '.join(EXPERTS)})")
    check_number("pushes", pushes, 0, MAX_RATE)
    if pushes > 0 and expert != "feedback":
        raise RsclvizError("pushes need the feedback expert (--expert feedback): a scripted expert "
                           "follows a fixed plan and does not correct a push")
    if replay_from is not None and expert != "scripted":
        raise RsclvizError("`expert` does not apply with `replay_from` (the motions come from the source dataset)")
    if preset is not None and preset not in PRESETS:
        raise RsclvizError(f"preset: unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    if replay_from is not None and (preset is not None or tasks is not None):
        raise RsclvizError("`preset` and `tasks` do not apply with `replay_from` "
                           "(the episodes and tasks come from the source dataset)")
    if episodes is not None and episodes < 1:
        raise RsclvizError(f"episodes must be >= 1, got {episodes}")
    if not MIN_IMAGE <= image_size <= MAX_IMAGE:
        raise RsclvizError(f"image_size must be in {MIN_IMAGE}..{MAX_IMAGE}, got {image_size}")
    check_int("seed", seed, 0, MAX_SEED)
    task_list = parse_list(tasks, "tasks") or list(TASK_NAMES)
    for t in task_list:
        if t not in TASK_NAMES:
            raise RsclvizError(f"tasks: unknown task {t!r} (choose from {', '.join(TASK_NAMES)})")
    try:
        fam_list = [family_id(f) for f in parse_list(families, "families")] or list(range(len(FAMILIES)))
    except RsclvizError as e:
        raise RsclvizError(f"families: {e}") from None
    if len(set(fam_list)) != len(fam_list):
        raise RsclvizError(f"families: a family is listed twice in {families!r}")
    if replay_from is None:
        preset = preset or "quick"
        episodes = episodes if episodes is not None else PRESETS[preset]["episodes"]
    else:
        replay_from = str(Path(replay_from))
    return GenerateArgs(episodes=episodes, tasks=tuple(task_list), families=tuple(fam_list),
                        image_size=int(image_size), seed=int(seed), replay_from=replay_from,
                        preset=preset, expert=expert, pushes=float(pushes))


def episode_seed(seed: int, index: int) -> int:
    """Physics seed of episode `index` (a 32-bit draw from (seed, index))."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def episode_variant(seed: int, index: int) -> int:
    """Scene variant of episode `index`: unique per episode and per seed."""
    return int(seed) * VARIANT_STRIDE + int(index)


def task_counts(episodes: int, n_tasks: int) -> list[int]:
    """Episodes per task, as even as possible (the first tasks get the remainder)."""
    return [episodes // n_tasks + (1 if t < episodes % n_tasks else 0) for t in range(n_tasks)]


def assign_families(task_of_episode: Sequence[str], families: Sequence[int]) -> list[int]:
    """Within each task, round-robin over `families` in episode order, the t-th task (in order
    of first appearance) starting at family t, so small runs also cover the families."""
    seen: dict[str, int] = {}
    offset: dict[str, int] = {}
    out = []
    for task in task_of_episode:
        offset.setdefault(task, len(offset))
        k = seen.get(task, 0)
        seen[task] = k + 1
        out.append(int(families[(k + offset[task]) % len(families)]))
    return out


def plan_generation(args: GenerateArgs) -> list[EpisodeSpec]:
    """The episode specs of a fresh generation run (indices 0..E-1)."""
    assert args.episodes is not None and args.replay_from is None
    tasks = [t for t, n in zip(args.tasks, task_counts(args.episodes, len(args.tasks))) for _ in range(n)]
    fams = assign_families(tasks, args.families)
    return [EpisodeSpec(index=i, task=t, family=f, variant=episode_variant(args.seed, i),
                        seed=episode_seed(args.seed, i), image_size=args.image_size, cameras=args.cameras,
                        expert=args.expert, pushes=args.pushes)
            for i, (t, f) in enumerate(zip(tasks, fams))]


@dataclass(frozen=True)
class ReplaySpec:
    """Episode `index` of the new dataset = `source_index` of `source` drawn in (family, variant)."""

    index: int
    source: str
    source_index: int
    task: str
    family: int
    variant: int
    image_size: int
    cameras: tuple[str, ...]


def plan_replay(args: GenerateArgs, source_tasks: Sequence[str], source_indices: Sequence[int]) -> list[ReplaySpec]:
    """Replay specs for the source's episodes (the first `args.episodes` of them if given)."""
    assert args.replay_from is not None
    n = len(source_indices) if args.episodes is None else args.episodes
    if n > len(source_indices):
        raise RsclvizError(f"episodes must be <= {len(source_indices)} ({args.replay_from} has only that many), got {n}")
    fams = assign_families(source_tasks[:n], args.families)
    return [ReplaySpec(index=i, source=args.replay_from, source_index=int(source_indices[i]),
                       task=source_tasks[i], family=fams[i], variant=episode_variant(args.seed, i),
                       image_size=args.image_size, cameras=args.cameras)
            for i in range(n)]
