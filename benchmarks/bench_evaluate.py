"""Closed-loop evaluation throughput: episodes per minute of `rsclviz evaluate` for a trained
checkpoint (default: the small RS-CL model of a quick pipeline) and for the zero-action policy,
with 1 and 2 worker processes, and for the checkpoint with batched (8 episodes in lockstep, one
policy call per round) and unbatched (batch 1) rollouts.

Usage: python benchmarks/bench_evaluate.py [--run runs/quick/runs/rscl-seed0] [--task reach] [--episodes 16]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path, default=Path("runs/quick/runs/rscl-seed0"))
    ap.add_argument("--task", default="reach")
    ap.add_argument("--episodes", type=int, default=16)
    args = ap.parse_args()

    from rsclviz.evaluate import evaluate

    if not (args.run / "config.json").is_file():
        raise SystemExit(f"{args.run}: no checkpoint; run `rsclviz pipeline --preset quick --out runs/quick` first")
    for name, run, batch in (("zero policy", "zero", 8), ("checkpoint", str(args.run), 1),
                             ("checkpoint", str(args.run), 8)):
        for workers in (1, 2):
            t0 = time.perf_counter()
            r = evaluate(run, args.task, episodes=args.episodes, workers=workers, batch=batch, progress=False)
            dt = time.perf_counter() - t0
            steps = sum(e["length"] for e in r["per_episode"])
            print(f"{name:12s} batch={batch} workers={workers}: {args.episodes} episodes in {dt:6.1f} s = "
                  f"{60 * args.episodes / dt:6.1f} episodes/min, {steps / dt:6.1f} control steps/s, "
                  f"success {r['successes']}/{r['episodes']}")


if __name__ == "__main__":
    main()
