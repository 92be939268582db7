"""Wall time of `rsclviz analyze` on a 4415-sample bundle (the paper's analysis size), with each
stage's share. Targets: <= 90 s on 2 cores with figures, <= 10 s without the t-SNE/UMAP figures.

The bundle is synthetic but shaped like the paper's: 240 trajectories of 16-20 samples (stride 16
over ~300-frame episodes), 3 tasks, 4 scene families, embeddings d = 2048, states d = 10.
Each variant runs the real CLI in a fresh process (imports, numba JIT and a cold projection
cache included), then the stages are timed one by one in this process.

Usage: python benchmarks/bench_analyze.py [--d 2048]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_bundle(path: Path, d: int, seed: int = 0) -> None:
    from rsclviz.bundle import Bundle

    rng = np.random.default_rng(seed)
    lens = rng.integers(16, 21, size=240)
    lens[-1] += 4415 - lens.sum()
    emb, states, ep, fr, scene, task = [], [], [], [], [], []
    mix = rng.normal(size=(10, d)) / np.sqrt(10)
    looks = rng.normal(size=(4, d))
    for e, t in enumerate(lens):
        u = np.linspace(0, 1, t) ** rng.uniform(0.7, 1.4)
        k = e % 3
        s = np.stack([np.sin(u * (k + 1) + j) for j in range(10)], 1) + 0.02 * rng.normal(size=(t, 10))
        fam = e % 4
        emb.append(s @ mix + 0.5 * looks[fam] + 0.3 * rng.normal(size=(t, d)))
        states.append(s)
        ep.append(np.full(t, e))
        fr.append(np.arange(t) * 16)
        scene.append(np.full(t, f"G{fam + 1}"))
        task.append(np.full(t, ["open the door", "pick and place", "reach"][k]))
    Bundle(np.concatenate(emb).astype(np.float32), np.concatenate(states).astype(np.float32),
           np.concatenate(ep), np.concatenate(fr), scene=np.concatenate(scene),
           task=np.concatenate(task), meta={"name": "synthetic"}).save(path)


def cli(bundle: Path, out: Path, extra: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "rsclviz", "analyze", str(bundle), "--out", str(out), *extra],
                   check=True, capture_output=True, env=env)
    return time.perf_counter() - t0


def stages(bundle_path: Path, cache: Path) -> list[tuple[str, float]]:
    from rsclviz.bundle import Bundle
    from rsclviz.metrics.cknna import cka, cknna_from_graphs, null_from_graphs
    from rsclviz.metrics.knn import knn_accuracy
    from rsclviz.metrics.neighbors import knn_graph
    from rsclviz.metrics.phase import phase_labels
    from rsclviz.viz.projection import project

    out = []

    def timed(name, fn):
        t0 = time.perf_counter()
        r = fn()
        out.append((name, time.perf_counter() - t0))
        return r

    b = timed("load bundle", lambda: Bundle.load(bundle_path))
    for label, excl in (("CKNNA graphs (all)", None), ("CKNNA graphs (cross-episode)", b.episode)):
        ga, gb = timed(label, lambda: (knn_graph(b.embeddings, 10, exclude=excl),
                                       knn_graph(b.states, 10, exclude=excl)))
        timed(label.replace("graphs", "value + 200-perm null"),
              lambda: (cknna_from_graphs(ga, gb), null_from_graphs(ga, gb, b.episode)))
    timed("CKA", lambda: cka(b.embeddings, b.states))
    ph = timed("phase labels (DTW, incl. numba JIT)", lambda: phase_labels(b.states, b.episode, b.groups))
    timed("phase KNN + bootstrap", lambda: knn_accuracy(b.embeddings, ph.labels, b.episode, group=b.groups))
    timed("scene KNN + bootstrap", lambda: knn_accuracy(b.embeddings, b.scene, b.episode))
    rows = np.flatnonzero(b.task == "open the door")
    os.environ["RSCLVIZ_CACHE"] = str(cache)
    timed(f"t-SNE of the door task ({len(rows)} samples)", lambda: project(b.embeddings[rows], "tsne", cache=False))
    timed(f"UMAP of the door task ({len(rows)} samples)", lambda: project(b.embeddings[rows], "umap", cache=False))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--d", type=int, default=2048)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bundle = tmp / "b.npz"
        synthetic_bundle(bundle, args.d)
        env = dict(os.environ, RSCLVIZ_CACHE=str(tmp / "cache"))
        print(f"bundle: 4415 samples, 240 episodes, d={args.d}, states 10-d")
        t_plain = cli(bundle, tmp / "r1", ["--no-figures"], env)
        print(f"rsclviz analyze --no-figures:               {t_plain:6.1f} s (target <= 10 s)")
        t_bars = cli(bundle, tmp / "r2", ["--projections", "none"], env)
        print(f"rsclviz analyze (bar figures, no t-SNE/UMAP): {t_bars:6.1f} s")
        t_full = cli(bundle, tmp / "r3", [], env)
        print(f"rsclviz analyze (all figures, cold caches):   {t_full:6.1f} s (target <= 90 s)")
        t_warm = cli(bundle, tmp / "r4", [], env)
        print(f"rsclviz analyze (all figures, warm caches):   {t_warm:6.1f} s")
        print("stages (in one process):")
        parts = stages(bundle, tmp / "cache2")
        total = sum(t for _, t in parts)
        for name, t in parts:
            print(f"  {name:45s} {t:6.2f} s  {100 * t / total:5.1f}%")


if __name__ == "__main__":
    main()
