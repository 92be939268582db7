"""Benchmark: write the viewer's recording of a 4415-sample bundle with 3 camera views at 96x96.

    python benchmarks/bench_view.py [--samples 4415] [--episodes 24] [--keep DIR]

Synthesizes, in a temporary directory, a LeRobot dataset (one frame per sample, 3 cameras of
smooth rendered-looking 96x96 frames: shaded floor, a moving arm, a cube, mild sensor noise)
and a bundle (embeddings 4415 x 128, states 4415 x 10), then times
- prepare: PCA 3-D projection, DTW task phases, reading + JPEG-encoding the camera frames;
- logging: building the recording and writing the .rrd (`save_recording`; target <= 10 s);
and prints the file size (target <= 25 MB). Projection and phase caches go to the temporary
directory, so every run is cold (except numba/tslearn JIT, which is per process anyway).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _frames(rng: np.random.Generator, t: int, cam: int, e: int, size: int = 96) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    floor = np.stack([60 + 80 * yy, 70 + 60 * yy, 80 + 40 * xx], -1)
    base = floor[None].repeat(t, 0)
    ph = np.linspace(0, 1, t)
    cube = np.array([150 + 20 * (e % 5), 60 + 30 * cam, 50], np.float32)
    for i in range(t):
        img = base[i]
        cx, cy = 0.3 + 0.4 * ph[i], 0.6 - 0.3 * np.sin(np.pi * ph[i])
        arm = (np.abs((xx - cx) * 0.8 - (yy - cy) * 0.6) < 0.04) & (yy > cy - 0.05)
        img[arm] = (210, 210, 215)
        box = (np.abs(xx - 0.65 - 0.02 * cam) < 0.08) & (np.abs(yy - 0.55) < 0.08)
        img[box] = cube
    noise = rng.normal(0, 2.0, size=base.shape)
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=4415)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--keep", type=Path, default=None, help="keep the .rrd here")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        os.environ["RSCLVIZ_CACHE"] = str(tmp / "cache")
        from rsclviz.bundle import Bundle
        from rsclviz.datasets.episode import Episode
        from rsclviz.datasets.lerobot_v3 import write_dataset
        from rsclviz.datasets.reader import open_dataset
        from rsclviz.viz import viewer

        rng = np.random.default_rng(0)
        n, e_n = args.samples, args.episodes
        lengths = np.full(e_n, n // e_n)
        lengths[: n - lengths.sum()] += 1
        t0 = time.perf_counter()
        eps, emb, states, episode, frame, scene, task = [], [], [], [], [], [], []
        for e, t in enumerate(lengths):
            st = np.cumsum(rng.normal(0, 0.02, size=(t, 10)), 0).astype(np.float32)
            cams = {c: _frames(rng, int(t), k, e) for k, c in enumerate(("left", "right", "wrist"))}
            eps.append(Episode(index=e, task=f"task {e % 3}", features={"observation.state": st},
                               images=cams, meta={"family_name": f"family {e % 4}", "variant": e}))
            emb.append(np.cumsum(rng.normal(0, 0.1, size=(t, 128)), 0).astype(np.float32))
            states.append(st)
            episode.append(np.full(t, e))
            frame.append(np.arange(t))
            scene.append(np.full(t, f"family {e % 4}"))
            task.append(np.full(t, f"task {e % 3}"))
        write_dataset(tmp / "data", eps, fps=20, progress=False)
        b = Bundle(np.concatenate(emb), np.concatenate(states), np.concatenate(episode),
                   np.concatenate(frame), scene=np.concatenate(scene), task=np.concatenate(task),
                   meta={"name": "synthetic"}, source=str(tmp / "synthetic.npz"))
        setup = time.perf_counter() - t0
        ds = open_dataset(tmp / "data")

        times: dict[str, float] = {}
        t = time.perf_counter()
        status_t = [t]

        def status(msg: str) -> None:
            now = time.perf_counter()
            times[status.last] = now - status_t[0]
            status.last, status_t[0] = msg.split(": ")[-1], now

        status.last = "start"
        data = viewer.prepare([b], dataset=ds, status=status)
        times[status.last] = time.perf_counter() - status_t[0]
        prep = time.perf_counter() - t
        out = (args.keep or tmp) / "bench_view.rrd"
        t = time.perf_counter()
        viewer.save_recording(data, out)
        logging = time.perf_counter() - t
        size = out.stat().st_size
        jpeg = np.mean([len(x) for blobs in data.cameras.values() for x in blobs])

        print(f"bundle: N={b.n} samples, d={b.embeddings.shape[1]}, s={b.states.shape[1]}, "
              f"{e_n} episodes; dataset: {ds.num_frames} frames, 3 cameras 96x96 "
              f"(synthesized in {setup:.1f} s)")
        print("prepare: " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items() if k != "start")
              + f" (total {prep:.1f} s)")
        print(f"logging + writing the .rrd: {logging:.2f} s (target <= 10 s)")
        print(f"file size: {size / 1e6:.1f} MB (target <= 25 MB); mean JPEG {jpeg / 1e3:.2f} kB "
              f"x {sum(len(v) for v in data.cameras.values())} camera frames")


if __name__ == "__main__":
    main()
