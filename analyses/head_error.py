"""Where a grounding backbone's own head misses: its object-position error on a dataset's frames,
per object and per fifth of the episode (no fitting: the head saved by `pretrain-backbone
--objective grounding`).

Each object is scored on the frames of its own task's episodes (every `--stride`-th frame)
against its current position (the cube's from `observation.environment_state`, the handle's
from the door angle): 3-d error for the reach target, cube and handle, x-y for the place target.
Reported in cm: RMSE, median, 90th percentile, and the RMSE of each fifth of the episode (frame
t of T in fifth floor(5 t / T)): a head that loses the object when the gripper covers it has
small medians and a last fifths' tail.

With `--wrist` (a backbone pre-trained with located keypoints and a wrist camera, so that its
`wrist_head.safetensors` exists) the same frames are also scored with the perceived objects'
input of `perceived_wrist` (`rsclviz.model.wrist`: the head's estimate moved to the wrist view's
near the object; world position = that estimate + the frame's TCP), and both are split by the
TCP's true distance to the object (where the gripper covers it, the head's tail lives).

Usage:
    python analyses/head_error.py --backbone BB --data DATA [--stride 4] [--name head_error] [--wrist]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import parser, write_markdown

FIFTHS = 5
BANDS = (0, 3, 6, 10, 20, float("inf"))   # cm: the TCP's true distance to the object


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


def band_rows(pred: np.ndarray, labels: np.ndarray, mask: np.ndarray, tcp: np.ndarray,
              slices: dict[str, slice]) -> dict[str, list[tuple[int, float]]]:
    """Per object: (frames, RMSE cm) in each band of the TCP's true distance to it (BANDS; the
    place target's distance in x-y), over the rows whose mask has it; tcp [M, 3] (m)."""
    out = {}
    for name, sl in slices.items():
        r = mask[:, sl.start] > 0
        if not r.any():
            continue
        n = sl.stop - sl.start
        e = 100 * np.linalg.norm(pred[r][:, sl] - labels[r][:, sl], axis=1)
        dist = 100 * np.linalg.norm(labels[r][:, sl] - tcp[r][:, :n], axis=1)
        out[name] = [(int(b.sum()), float(np.sqrt((e[b] ** 2).mean())) if b.any() else float("nan"))
                     for b in ((dist >= lo) & (dist < hi) for lo, hi in zip(BANDS[:-1], BANDS[1:]))]
    return out


def episode_states(ds, stride: int) -> np.ndarray:
    """observation.state [M, S] of the frames `object_probe.episode_frames` returns, in its order."""
    from rsclviz.sim.annotated import TASKS

    out = []
    for i in ds.episode_indices:
        if ds.episode_meta(i).get("task_name") not in TASKS:
            continue
        e = ds.load_episode(i)
        out.append(np.asarray(e.features["observation.state"], np.float32)[::stride])
    return np.concatenate(out)


def wrist_predictions(bb_dir: Path, bb, images: np.ndarray, texts: list[str], states: np.ndarray) -> np.ndarray:
    """The `perceived_wrist` readout's world positions [M, L]: its object - TCP estimates + TCP."""
    import torch
    from object_probe import backbone_tokens

    from rsclviz.train.trainer import object_readout

    ro = object_readout(bb_dir, bb, len(bb.cameras), wrist=True)
    out = []
    with torch.inference_mode():
        for s in range(0, len(images), 256):
            tok = torch.from_numpy(backbone_tokens(bb, images[s:s + 256], texts[s:s + 256]))
            st = torch.from_numpy(states[s:s + 256])
            out.append((ro(tok, st) + st[:, ro.tcp_dim]).numpy())
    return np.concatenate(out)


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
    ap.add_argument("--wrist", action="store_true", help="also score the perceived_wrist input (see above)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    ds = open_dataset(args.data)
    bb = load_backbone(args.backbone)
    ims, texts, y, m, _, prog = episode_frames(ds, bb.cameras, args.stride)
    preds = {"head": head_predictions(args.backbone, bb, ims)}
    if preds["head"] is None:
        raise RsclvizError(f"{args.backbone}: no grounding head (pre-train it with --objective grounding)")
    tcp = episode_states(ds, args.stride)
    if args.wrist:
        preds["head + wrist"] = wrist_predictions(args.backbone, bb, ims, texts, tcp)
    rows = {k: error_rows(p, y, m, prog, label_slices()) for k, p in preds.items()}
    bands = {k: band_rows(p, y, m, tcp[:, :3], label_slices()) for k, p in preds.items()}
    header = (["estimate", "object", "frames", "RMSE", "median", "p90"] + [f"fifth {k + 1}" for k in range(FIFTHS)]
              + [f"{lo:g}-{hi:g} cm" for lo, hi in zip(BANDS[:-1], BANDS[1:])])
    table = [[est, name, str(r["n"])] + [f"{r[k]:.2f}" for k in ("rmse", "median", "p90")]
             + [f"{r[f'fifth_{k + 1}']:.2f}" for k in range(FIFTHS)]
             + [f"{e:.2f} ({n})" for n, e in bands[est][name]]
             for est, per in rows.items() for name, r in per.items()]
    notes = [f"backbone {args.backbone}, dataset {ds.root}, every {args.stride}th frame; errors in cm",
             "place target: x-y; the others 3-d; fifth k: RMSE over frames t of T with floor(5 t / T) = k - 1",
             "a-b cm: RMSE (frames) where the TCP's true distance to the object is in [a, b)"]
    write_markdown(args.out / f"{args.name}.md", "Grounding head error on the dataset's frames (cm)", header, table, notes)
    write_json(args.out / f"{args.name}.json", {"backbone": str(args.backbone), "data": str(ds.root),
                                                "rows": rows["head"], "estimates": rows, "bands_cm": [b if np.isfinite(b) else None for b in BANDS],
                                                "by_distance": bands})


if __name__ == "__main__":
    main()
