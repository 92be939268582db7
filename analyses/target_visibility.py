"""Do reach policies fail where the cameras barely see the target?

Renders the first frame of each reach evaluation episode (the episodes of `rsclviz evaluate
--task reach --seed S`, at the policies' 96 x 96), counts the target sphere's pixels in each
camera, and splits the given runs' failures by what the first frame shows: how many shoulder
views hold at least `--min-pixels` target pixels, and whether the wrist camera does. Runs are
read from their evaluations (`RUN/<name>/eval.json` with task reach, evaluation seed S and `--execute`
actions per chunk, as `rsclviz evaluate RUN --task reach --seed S --execute E --out RUN/<name>`).

The target is the only magenta in every scene (`rsclviz.sim.tasks.reach.TARGET_RGBA`; no
palette, burner or prop has it), so its pixels are found by colour: red and blue both bright and
close, green low, under any of the scenes' lighting. A pixel mask rather than a segmentation
pass because the renderer draws RGB only and the count needs nothing more.

Usage:
    python analyses/target_visibility.py --runs RUN [RUN ...] [--episodes 100] [--seed 0]
        [--execute 16] [--out analyses/out]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from common import parser, write_markdown

SHOULDERS = ("left_shoulder", "right_shoulder")
WRIST = "wrist"


def target_mask(image: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] -> bool [H, W]: the reach target's magenta (R, B > 110-120, G < 80, R ~ B)."""
    a = np.asarray(image).astype(np.int32)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    return (r > 120) & (b > 110) & (g < 80) & (np.abs(r - b) < 80)


def first_frame_pixels(episodes: int, seed: int, image_size: int = 96) -> dict[int, dict[str, int]]:
    """{episode index: {camera: target pixels}} in the first frame of each reach evaluation episode."""
    from rsclviz.evaluate import eval_episodes
    from rsclviz.sim.env import TaskEnv

    out = {}
    for ep in eval_episodes("reach", episodes, (0, 1, 2, 3), seed):
        env = TaskEnv(ep.task, ep.family, ep.variant, ep.seed, image_size=image_size)
        try:
            env.reset()
            out[ep.index] = {cam: int(target_mask(im).sum()) for cam, im in env.render().items()}
        finally:
            env.close()
    return out


def visibility_rows(pixels: dict[int, dict[str, int]], failures: dict[int, int], n_runs: int,
                    min_pixels: int = 2) -> list[list[str]]:
    """Rows (shoulder views seeing the target, wrist sees it, episodes, failures of n_runs x
    episodes with %, episodes failed by every run), one per case that occurs; failures: {episode:
    number of runs that failed it}."""
    groups: dict[tuple[int, bool], list[int]] = {}
    for i, px in pixels.items():
        key = (sum(px[c] >= min_pixels for c in SHOULDERS), px[WRIST] >= min_pixels)
        groups.setdefault(key, []).append(failures.get(i, 0))
    rows = []
    for (views, wrist), f in sorted(groups.items(), key=lambda kv: (-kv[0][1], -kv[0][0])):
        f = np.asarray(f)
        total = n_runs * len(f)
        rows.append([f"{views} of 2", "yes" if wrist else "no", str(len(f)),
                     f"{int(f.sum())}/{total} = {100 * f.sum() / total:.1f}%", str(int((f == n_runs).sum()))])
    return rows


def run_failures(runs: list[Path], seed: int, execute: int, episodes: int) -> dict[int, int]:
    """{episode index: runs that failed it} from each run's reach evaluation with this protocol."""
    failures: dict[int, int] = {}
    for run in runs:
        found = [e for f in sorted(run.glob("*/eval.json")) for e in [json.loads(f.read_text())]
                 if e["protocol"].get("task") == "reach" and e["protocol"].get("seed") == seed
                 and e["protocol"].get("execute", 16) == execute and not e["protocol"].get("held_out")
                 and e["episodes"] >= episodes]
        if len(found) != 1:
            sys.exit(f"{run}: {len(found)} reach evaluations with seed {seed}, {execute} actions per chunk "
                     f"and >= {episodes} episodes; need exactly one")
        for ep in found[0]["per_episode"]:
            if ep["index"] < episodes:
                failures[ep["index"]] = failures.get(ep["index"], 0) + (not ep["success"])
    return failures


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--runs", type=Path, nargs="+", required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (as `rsclviz evaluate --seed`)")
    ap.add_argument("--execute", type=int, default=16)
    ap.add_argument("--min-pixels", type=int, default=2)
    args = ap.parse_args()
    from rsclviz.io import write_json

    failures = run_failures(args.runs, args.seed, args.execute, args.episodes)
    pixels = first_frame_pixels(args.episodes, args.seed)
    rows = visibility_rows(pixels, failures, len(args.runs), args.min_pixels)
    everyone = sorted(i for i, n in failures.items() if n == len(args.runs))
    write_markdown(args.out / "target_visibility.md", "Reach failures by the target's visibility in the first frame",
                   ["shoulder views seeing it", "wrist sees it", "episodes", "failures (runs x episodes)",
                    "failed by every run"], rows,
                   [f"{len(args.runs)} runs, {args.episodes} reach episodes of evaluation seed {args.seed}, "
                    f"{args.execute} actions per chunk; a view sees the target with >= {args.min_pixels} "
                    "target pixels at 96 x 96",
                    "episodes failed by every run (target pixels left / right / wrist): "
                    + (", ".join(f"{i} ({'/'.join(str(pixels[i][c]) for c in (*SHOULDERS, WRIST))})"
                                 for i in everyone) or "none")])
    write_json(args.out / "target_visibility.json", {"runs": [str(r) for r in args.runs], "pixels": pixels,
                                                     "failures": failures})


if __name__ == "__main__":
    main()
