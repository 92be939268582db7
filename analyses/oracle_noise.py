"""How precise must perception be? An oracle model's success when the object positions it reads
are noisy.

An `oracle_objects` model (`TrainConfig.oracle_objects`: the true object positions relative to
the TCP appended to the state) is evaluated on the evaluation episodes of `rsclviz evaluate`
(same episodes, chunks, flow noise and batch of 8) while the positions it reads at every
re-plan get Gaussian noise of `--noise` metres per present coordinate (drawn per episode and
re-plan, independent of the flow noise). With `--noise 0` the outcomes equal `rsclviz evaluate`'s.
Train the model with `oracle_noise = S` in its config to see what noisy *training* inputs do.

Usage:
    python analyses/oracle_noise.py --checkpoint RUN --noise 0.0115 [--tasks reach,open_door,pick_place]
        [--episodes 100] [--seed 0] [--out analyses/out]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import evaluation_rollouts, parser, write_markdown

STREAM = 0x0B5E


def noisy(objects: np.ndarray, std: float, seed: int, key: tuple[int, int]) -> np.ndarray:
    """objects [O] (0 = an absent object's coordinate) + N(0, std^2) on the present ones, drawn
    from (seed, the episode's seed, the re-plan index)."""
    g = np.random.default_rng([int(seed), int(key[0]), int(key[1]), STREAM])
    o = np.asarray(objects, np.float64)
    return o + std * g.standard_normal(o.shape) * (o != 0)


def evaluate_noisy(checkpoint: Path, task: str, episodes: int, seed: int, std: float) -> list[dict]:
    from rsclviz.errors import RsclvizError
    from rsclviz.evaluate import checkpoint_policy
    from rsclviz.policy import load_policy

    pol = load_policy(checkpoint)
    if not pol.config.oracle_objects:
        raise RsclvizError(f"{checkpoint}: not an oracle_objects model")
    act = checkpoint_policy(checkpoint, execute=16, seed=seed)

    def with_noise(images, obs, texts, keys):
        obs = [dict(o, objects=noisy(o["objects"], std, seed, k)) for o, k in zip(obs, keys)]
        return act(images, obs, texts, keys)

    return evaluation_rollouts(pol, with_noise, task, episodes, seed)[1]


def main() -> None:
    import torch

    from rsclviz.evaluate import wilson
    from rsclviz.io import write_json

    ap = parser(__doc__)
    ap.add_argument("--checkpoint", type=Path, required=True, help="an oracle_objects training run")
    ap.add_argument("--noise", type=float, required=True, help="std (m) per present object coordinate")
    ap.add_argument("--tasks", default="reach,open_door,pick_place")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default="oracle_noise")
    args = ap.parse_args()
    torch.set_num_threads(2)
    rows, res = [], {}
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        r = evaluate_noisy(args.checkpoint, task, args.episodes, args.seed, args.noise)
        k = sum(x["success"] for x in r)
        lo, hi = wilson(k, len(r))
        res[task] = {"successes": k, "episodes": len(r), "ci95": [lo, hi],
                     "success": [bool(x["success"]) for x in r]}
        rows.append([task, f"{k}/{len(r)} = {100 * k / len(r):.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"])
    notes = [f"checkpoint {args.checkpoint}, evaluation seed {args.seed}; noise std {100 * args.noise:.2f} cm per "
             f"present coordinate ({100 * args.noise * np.sqrt(3):.2f} cm RMS in 3-d), fresh at every re-plan"]
    write_markdown(args.out / f"{args.name}.md", "Oracle model with noisy object positions", ["task", "success"], rows, notes)
    write_json(args.out / f"{args.name}.json", {"checkpoint": str(args.checkpoint), "noise": args.noise,
                                                 "seed": args.seed, "tasks": res})


if __name__ == "__main__":
    main()
