"""Where a grounding backbone's own head misses: its object-position error on a dataset's frames,
per object and per fifth of the episode (no fitting: the head saved by `pretrain-backbone
--objective grounding`).

Each object is scored on the frames of its own task's episodes (every `--stride`-th frame)
against its current position (the cube's from `observation.environment_state`, the handle's
from the door angle): 3-d error for the reach target, cube and handle, x-y for the place target.
Reported in cm: RMSE, median, 90th percentile, and the RMSE of each fifth of the episode (frame
t of T in fifth floor(5 t / T)): a head that loses the object when the gripper covers it has
small medians and a last fifths' tail.

Usage:
    python analyses/head_error.py --backbone BB --data DATA [--stride 4] [--name head_error]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import parser, write_markdown

FIFTHS = 5


def error_rows(pred: np.ndarray, labels: np.ndarray, mask: np.ndarray, progress: np.ndarray,
               slices: dict[str, slice]) -> dict[str, dict[str, float]]:
    """Per object: {"n", "rmse", "median", "p90", "fifth_1".."fifth_5"} of the Euclidean error over
    the object's coordinates, on the rows whose mask has it; pred, labels, mask [M, L] (metres),
    progress [M] in [0, 1) (t / T); errors in cm. A fifth without rows is NaN."""
    out = {}
    for name, sl in slices.items():
        r = mask[:, sl.start] > 0
        if not r.any():
            continue
        e = 100 * np.linalg.norm(pred[r][:, sl] - labels[r][:, sl], axis=1)
        f = np.minimum((progress[r] * FIFTHS).astype(int), FIFTHS - 1)
        row = {"n": int(r.sum()), "rmse": float(np.sqrt((e ** 2).mean())), "median": float(np.median(e)),
               "p90": float(np.percentile(e, 90))}
        for k in range(FIFTHS):
            row[f"fifth_{k + 1}"] = float(np.sqrt((e[f == k] ** 2).mean())) if (f == k).any() else float("nan")
        out[name] = row
    return out


def main() -> None:
    import torch
    from object_probe import episode_frames, head_predictions

    from rsclviz.datasets.reader import open_dataset
    from rsclviz.errors import RsclvizError
    from rsclviz.io import write_json
    from rsclviz.model.backbone import load_backbone
    from rsclviz.sim.annotated import label_slices

    ap = parser(__doc__)
    ap.add_argument("--backbone", type=Path, required=True, help="grounding backbone directory")
    ap.add_argument("--data", type=Path, required=True, help="rsclviz-generated dataset")
    ap.add_argument("--stride", type=int, default=4, help="every STRIDE-th frame of the episodes")
    ap.add_argument("--name", default="head_error", help="output file stem")
    args = ap.parse_args()
    torch.set_num_threads(2)
    ds = open_dataset(args.data)
    bb = load_backbone(args.backbone)
    ims, _, y, m, _, prog = episode_frames(ds, bb.cameras, args.stride)
    pred = head_predictions(args.backbone, bb, ims)
    if pred is None:
        raise RsclvizError(f"{args.backbone}: no grounding head (pre-train it with --objective grounding)")
    rows = error_rows(pred, y, m, prog, label_slices())
    header = ["object", "frames", "RMSE", "median", "p90"] + [f"fifth {k + 1}" for k in range(FIFTHS)]
    table = [[name, str(r["n"])] + [f"{r[k]:.2f}" for k in ("rmse", "median", "p90")]
             + [f"{r[f'fifth_{k + 1}']:.2f}" for k in range(FIFTHS)] for name, r in rows.items()]
    notes = [f"backbone {args.backbone}, dataset {ds.root}, every {args.stride}th frame; errors in cm",
             "place target: x-y; the others 3-d; fifth k: RMSE over frames t of T with floor(5 t / T) = k - 1"]
    write_markdown(args.out / f"{args.name}.md", "Grounding head error on the dataset's frames (cm)", header, table, notes)
    write_json(args.out / f"{args.name}.json", {"backbone": str(args.backbone), "data": str(ds.root), "rows": rows})


if __name__ == "__main__":
    main()
