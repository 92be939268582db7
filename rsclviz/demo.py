"""The demo job: generated MuJoCo data -> reference bundles -> report.

    rsclviz demo --out runs/demo

1. generate the `quick` dataset into OUT/data (skipped when a dataset made with the same
   arguments is already there; an interrupted generation resumes);
2. build the reference bundles (raw pixels, ground-truth proprioceptive state) from it into
   OUT/bundles/;
3. measure both and write OUT/report.json, OUT/report.md and the figures (measures bars, t-SNE
   trajectories of the door task coloured by task progress and by scene family).

Until the trainer lands this is the end-to-end main job: it exercises the generator, the LeRobot
writer and reader, the bundle format and every measure on data made on this machine.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.extract import reference_bundle
from rsclviz.io import check_output_dir
from rsclviz.report import Protocol, build_report, bundle_phases, write_report
from rsclviz.sim.generate import generate
from rsclviz.sim.plan import make_args
from rsclviz.validate import MAX_SEED, MAX_WORKERS, check_choice, check_int
from rsclviz.viz.figures import report_figures


def _dataset_matches(path: Path, args_json: dict) -> bool:
    meta = path / "meta" / "rsclviz.json"
    if not (path / "meta" / "info.json").exists() or not meta.exists():
        return False
    try:  # a damaged rsclviz.json (not JSON, not objects) means: regenerate
        stored = json.loads(meta.read_text()).get("dataset", {}).get("args")
    except (OSError, ValueError, AttributeError, RecursionError):
        return False
    return stored == args_json


def run_demo(out: str | os.PathLike, preset: str = "quick", workers: int = 2, stride: int = 4,
             seed: int = 0, image_size: int = 96, n_perm: int = 200, progress: bool = True,
             projections: tuple[str, ...] = ("tsne",)) -> dict:
    """Run the demo job (see module doc); returns the report dict."""
    out = Path(out)
    # every value first: a bad one never costs the generation
    check_int("stride", stride, 1)
    check_int("workers", workers, 1, MAX_WORKERS)
    check_int("n_perm", n_perm, 1)
    check_int("seed", seed, 0, MAX_SEED)   # also the measures' and projections' seed
    for m in projections:
        check_choice("projections", m, ("tsne", "umap", "pca"))
    args = make_args(preset=preset, episodes=None, tasks=None, families=None,
                     image_size=image_size, seed=seed, replay_from=None)
    check_output_dir(out)
    data = out / "data"
    if not _dataset_matches(data, args.to_json()):
        if data.exists() and (data / "meta").exists():
            raise RsclvizError(f"{data}: holds a dataset made with other arguments; "
                               "remove it or choose another `out`")
        generate(data, args, workers=workers, progress=progress)
    ds = open_dataset(data)
    bundles = []
    for kind in ("pixels", "proprio"):
        b = reference_bundle(ds, kind, stride=stride, progress=progress)
        b.save(out / "bundles" / f"{kind}.npz")
        bundles.append(b)
    protocol = Protocol(n_perm=n_perm, seed=seed)
    phases = bundle_phases(bundles, protocol.n_phases)  # once, for the report and the figures
    report = build_report(bundles, protocol, phases=phases)
    report["dataset"] = {"path": os.fspath(data), "episodes": ds.num_episodes,
                         "frames": ds.num_frames, "stride": stride, "generate_args": args.to_json()}
    write_report(out, report)
    report_figures(bundles, report, out, methods=projections, seed=seed, phases=phases)
    return report
