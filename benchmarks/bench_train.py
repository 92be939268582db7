"""Training speed: action-only vs RS-CL steps/s (and their ratio), feature cache vs re-encoding.

    python benchmarks/bench_train.py --data data/quick --backbone backbones/quick [--size small]
        [--steps 15] [--repeats 2] [--batch-size 64]

Runs the real trainer (`rsclviz.train.trainer.train`) in temporary run directories, alternating
action-only and RS-CL runs `--repeats` times on the same data so that load from other processes
hits both alike, and reports the median per-step wall time of each (the first step of every run,
warm-up, is dropped). Then one run re-encodes every batch through the frozen backbone instead of
reading the feature cache (decoded frames held in memory, so PNG decoding is not counted), and
samples/s of both are printed, for whole training steps and for the token data path alone. Without --backbone a backbone is
pre-trained first (small: the default 300 SimCLR steps; pass --backbone-steps to shorten).
Numbers are printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path


def step_times(run: Path) -> list[float]:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    t = [r["time_s"] for r in rows]
    return [b - a for a, b in zip(t[:-1], t[1:])][1:]   # drop the warm-up step


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--backbone", default=None)
    ap.add_argument("--backbone-steps", type=int, default=None)
    ap.add_argument("--size", default="small")
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=64)
    args = ap.parse_args(argv)

    import torch

    from rsclviz.train.pretrain import pretrain_backbone
    from rsclviz.model.config import TrainConfig
    from rsclviz.train.trainer import train

    with tempfile.TemporaryDirectory(prefix="bench_train.") as tmp:
        tmp = Path(tmp)
        backbone = args.backbone
        if backbone is None:
            backbone = tmp / "backbone"
            t0 = time.perf_counter()
            s = pretrain_backbone(args.data, backbone, size=args.size, steps=args.backbone_steps,
                                  progress=False)
            print(f"backbone pre-training: {s['steps']} steps in {time.perf_counter() - t0:.1f} s, "
                  f"final SimCLR loss {s['final_loss']:.3f}")
        base = TrainConfig.for_size(args.size, steps=args.steps, batch_size=args.batch_size,
                                    log_every=1, ckpt_every=10**9)
        # build the feature cache once, outside the timings
        train(args.data, backbone, tmp / "warm", base.replace(steps=2, rscl=False), progress=False)
        times: dict[str, list[float]] = {"action-only": [], "rs-cl": []}
        for rep in range(args.repeats):
            for name, rscl in (("action-only", False), ("rs-cl", True)):
                run = tmp / f"{name}-{rep}"
                train(args.data, backbone, run, base.replace(rscl=rscl), progress=False)
                times[name] += step_times(run)
        run = tmp / "reencode"
        train(args.data, backbone, run, base.replace(rscl=True, steps=max(4, args.steps // 2)),
              progress=False, use_cache=False)
        times["rs-cl, re-encoding"] = step_times(run)

        # the data path alone: a batch of tokens from the cache vs through the backbone
        import numpy as np

        from rsclviz.datasets.reader import open_dataset
        from rsclviz.model.backbone import load_backbone
        from rsclviz.train.cache import FeatureCache
        from rsclviz.train.data import TrainData

        torch.set_num_threads(base.threads)
        ds, bb = open_dataset(args.data), load_backbone(backbone)
        root = Path(backbone) / "cache"
        cached = TrainData.from_cache(ds, FeatureCache.open_or_build(ds, bb, root), base.horizon)
        encoded = TrainData.from_backbone(ds, bb, base.horizon)
        rng = np.random.default_rng(0)
        fetch: dict[str, float] = {}
        for name, td in (("cache", cached), ("re-encode", encoded)):
            ts = []
            for _ in range(10):
                rows = rng.choice(len(td), args.batch_size, replace=False)
                t0 = time.perf_counter()
                td.batch(rows)
                ts.append(time.perf_counter() - t0)
            fetch[name] = statistics.median(ts)

    med = {k: statistics.median(v) for k, v in times.items()}
    b = args.batch_size
    print(f"size {args.size}, batch {b}, {base.threads} torch thread(s), "
          f"{args.repeats} x {args.steps} steps per mode (median step time)")
    print(f"action-only      : {1 / med['action-only']:7.3f} steps/s  ({med['action-only'] * 1e3:.0f} ms/step)")
    print(f"RS-CL            : {1 / med['rs-cl']:7.3f} steps/s  ({med['rs-cl'] * 1e3:.0f} ms/step)")
    ratio = med["rs-cl"] / med["action-only"]
    print(f"RS-CL / action-only step time: {ratio:.3f}x (target <= 1.15x)")
    print(f"samples/s, feature cache     : {b / med['rs-cl']:8.1f}")
    print(f"samples/s, re-encoding frames: {b / med['rs-cl, re-encoding']:8.1f} "
          f"({med['rs-cl, re-encoding'] / med['rs-cl']:.2f}x the step time)")
    print(f"data path only (tokens of one batch): cache {b / fetch['cache']:9.0f} samples/s, "
          f"re-encoding {b / fetch['re-encode']:7.0f} samples/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
