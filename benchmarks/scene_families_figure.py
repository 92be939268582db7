"""One frame per scene family, camera and variant: the picture of docs/scene_families.png.

    MUJOCO_GL=egl python benchmarks/scene_families_figure.py [--out docs/scene_families.png]
        [--variants 0,1] [--size 96] [--task pick_place] [--seed 0]

Rows: family x variant; columns: the three cameras. Every frame shows the same task state (the
task's initial layout for `--seed`, arm at its start pose), so only the scene changes.
"""

from __future__ import annotations

import argparse

import numpy as np

import rsclviz.sim  # noqa: F401  (selects EGL before mujoco renders)
from rsclviz.sim.env import TaskEnv
from rsclviz.sim.model import CAMERAS
from rsclviz.sim.scenes import FAMILIES


def frames(task: str, seed: int, variants: list[int], size: int) -> dict[tuple[int, int], dict[str, np.ndarray]]:
    out = {}
    for fam in range(len(FAMILIES)):
        for v in variants:
            env = TaskEnv(task, family=fam, variant=v, seed=seed, image_size=size)
            try:
                out[(fam, v)] = env.render()
            finally:
                env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/scene_families.png")
    ap.add_argument("--variants", default="0,1")
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--task", default="pick_place")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    variants = [int(s) for s in a.variants.split(",")]
    imgs = frames(a.task, a.seed, variants, a.size)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(f, v) for f in range(len(FAMILIES)) for v in variants]
    fig, axes = plt.subplots(len(rows), len(CAMERAS), figsize=(1.9 * len(CAMERAS), 1.9 * len(rows)),
                             squeeze=False)
    for r, (f, v) in enumerate(rows):
        for c, cam in enumerate(CAMERAS):
            ax = axes[r, c]
            ax.imshow(imgs[(f, v)][cam], interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(cam, fontsize=9)
            if c == 0:
                ax.set_ylabel(f"{f} {FAMILIES[f]}\nvariant {v}", fontsize=7)
    fig.suptitle(f"rsclviz scene families ({a.task}, seed {a.seed}, {a.size}x{a.size})", fontsize=10)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
