"""Demonstration generation: expert success, frames/s and the `paper` preset's wall time and memory.

Prints, in one run:
1. expert success per task on `--success-seeds` seeds each (physics only, no rendering) of the
   `--expert` (scripted or feedback);
2. single-process throughput at 96x96 with 3 cameras: simulation and rendering per frame,
   with and without shadows (the default is off);
3. the `paper` preset (240 episodes, 3 tasks x 4 families, 3 views, 96x96) with `--workers`
   worker processes: wall time (target <= 6 min on 2 cores), its split into episodes and dataset
   writing, frames/s, peak resident memory of the largest worker (target < 2 GB) and of the
   parent (which streams the dataset writer), dataset size.
`--contact-sheet PNG` also saves the 3 cameras x 4 families of a mid-episode frame per task.

Usage: python benchmarks/bench_generate.py [--success-seeds 100] [--expert scripted] [--workers 2] [--preset paper]
       [--skip-preset] [--contact-sheet /tmp/sim_contact_sheet.png] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import rsclviz.sim  # noqa: F401  (EGL before mujoco)
from rsclviz.sim.generate import generate
from rsclviz.sim.model import CAMERAS
from rsclviz.sim.plan import PRESETS, make_args
from rsclviz.sim.rollout import EXPERTS, simulate
from rsclviz.sim.scene_view import SceneView
from rsclviz.sim.scenes import FAMILIES
from rsclviz.sim.tasks import TASK_NAMES


def expert_success(seeds: int, expert: str = "scripted") -> dict:
    out = {}
    for task in TASK_NAMES:
        t0 = time.perf_counter()
        runs = [simulate(task, s, expert) for s in range(seeds)]
        ok = [r.success for r in runs]
        lengths = [len(r.features["action"]) for r in runs]
        out[task] = {"successes": int(sum(ok)), "seeds": seeds, "rate": sum(ok) / seeds,
                     "failed_seeds": [s for s, k in enumerate(ok) if not k],
                     "frames_min": min(lengths), "frames_mean": float(np.mean(lengths)),
                     "frames_max": max(lengths), "sim_s_per_episode": (time.perf_counter() - t0) / seeds}
        info = {k: [round(min(r.success_info[k] for r in runs), 2), round(max(r.success_info[k] for r in runs), 2)]
                for k in runs[0].success_info}
        out[task]["measured_range"] = info
    return out


def throughput(size: int = 96) -> dict:
    out = {}
    for shadows in (False, True):
        sim_s = render_s = frames = 0.0
        for task in TASK_NAMES:
            t0 = time.perf_counter()
            traj = simulate(task, 0)
            t1 = time.perf_counter()
            view = SceneView(task, traj.layout, 1, 0, image_size=size, shadows=shadows)
            view.render_trajectory(traj.features["observation.joints"], traj.features["observation.environment_state"])
            view.close()
            t2 = time.perf_counter()
            sim_s, render_s, frames = sim_s + t1 - t0, render_s + t2 - t1, frames + len(traj.features["action"])
        out["shadows" if shadows else "no_shadows"] = {
            "sim_ms_per_frame": 1000 * sim_s / frames,
            "render_ms_per_view": 1000 * render_s / frames / len(CAMERAS),
            "frames_per_s_one_process": frames / (sim_s + render_s)}
    return out


def preset_run(preset: str, workers: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench_generate_"))
    try:
        args = make_args(preset=preset, episodes=None, tasks=None, families=None, image_size=96,
                         seed=0, replay_from=None)
        res = generate(tmp / preset, args, workers=workers, progress=sys.stderr.isatty())
        size = sum(p.stat().st_size for p in (tmp / preset).rglob("*") if p.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"preset": preset, "episodes": res.episodes, "frames": res.frames, "workers": workers,
            "wall_s": res.seconds, "episodes_s": res.seconds_episodes, "write_s": res.seconds_write,
            "frames_per_s": res.frames / res.seconds,
            "frames_per_s_episodes_phase": res.frames / res.seconds_episodes,
            "peak_rss_worker_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
            "peak_rss_parent_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "dataset_mb": size / 2**20, "success": res.success}


def contact_sheet(path: str, size: int = 96, zoom: int = 2) -> None:
    """Rows: the 4 families; columns: the 3 cameras of open_door | pick_place | reach."""
    from PIL import Image

    rows = []
    for family in range(len(FAMILIES)):
        row = []
        for task in TASK_NAMES:
            traj = simulate(task, 2)
            t = int(0.45 * len(traj.features["action"]))
            view = SceneView(task, traj.layout, family, 10 + family, image_size=size)
            view.set_state(traj.features["observation.joints"][t], traj.features["observation.environment_state"][t])
            imgs = view.render()
            view.close()
            row += [imgs[c] for c in CAMERAS] + [np.full((size, 4, 3), 255, np.uint8)]
        rows.append(np.concatenate(row[:-1], axis=1))
    sheet = np.concatenate(rows, axis=0)
    Image.fromarray(sheet).resize((sheet.shape[1] * zoom, sheet.shape[0] * zoom), Image.NEAREST).save(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--success-seeds", type=int, default=100)
    ap.add_argument("--expert", default="scripted", choices=sorted(EXPERTS),
                    help="the expert whose success is counted")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    ap.add_argument("--skip-preset", action="store_true")
    ap.add_argument("--contact-sheet", default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    report: dict = {"cpus": os.cpu_count()}

    if a.success_seeds:
        report["expert_success"] = expert_success(a.success_seeds, a.expert)
        print(f"{a.expert} expert success ({a.success_seeds} seeds per task, physics only):")
        for task, r in report["expert_success"].items():
            print(f"  {task:<11} {r['successes']}/{r['seeds']} ({100 * r['rate']:.1f}%)  frames "
                  f"{r['frames_min']}-{r['frames_max']} (mean {r['frames_mean']:.0f})  "
                  f"{r['measured_range']}  failed seeds {r['failed_seeds']}")
    report["throughput"] = throughput()
    print("one process, 96x96, 3 cameras:")
    for k, r in report["throughput"].items():
        print(f"  {k:<11} sim {r['sim_ms_per_frame']:.2f} ms/frame, render {r['render_ms_per_view']:.2f} ms/view "
              f"-> {r['frames_per_s_one_process']:.0f} frames/s")
    if a.contact_sheet:
        contact_sheet(a.contact_sheet)
        print(f"contact sheet: {a.contact_sheet}")
    if not a.skip_preset:
        r = report["preset"] = preset_run(a.preset, a.workers)
        print(f"preset {r['preset']}: {r['episodes']} episodes, {r['frames']} frames, {r['workers']} workers: "
              f"wall {r['wall_s']:.1f} s (episodes {r['episodes_s']:.1f} s + writing {r['write_s']:.1f} s), "
              f"{r['frames_per_s']:.0f} frames/s overall ({r['frames_per_s_episodes_phase']:.0f} in the pool)")
        print(f"  peak memory: worker {r['peak_rss_worker_mb']:.0f} MB, parent {r['peak_rss_parent_mb']:.0f} MB; "
              f"dataset {r['dataset_mb']:.0f} MB; expert success {r['success']}")
        print(f"  targets: wall <= 360 s: {'ok' if r['wall_s'] <= 360 else 'MISSED'}; "
              f"worker < 2048 MB: {'ok' if r['peak_rss_worker_mb'] < 2048 else 'MISSED'}")
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
