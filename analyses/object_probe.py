"""Do the representations see the objects the policy must reach? A linear read-out of each task
object's position (reach target, pick-place cube and target, door handle) from frozen tokens, on
episodes of the dataset, which neither the backbone nor the read-out saw.

Protocol: the read-out (ridge on standardised features, strength chosen by GroupKFold over
scenes) is fit on annotated frames of fresh scenes (`rsclviz.sim.annotated`, a seed of their
own: not the backbone's pre-training renders), in the dataset's cameras, tasks and
scene families, and evaluated on every `--stride`-th frame of the dataset's episodes against the
objects' current positions (the cube's from `observation.environment_state`, the handle's from
the door angle). Reported: RMSE in cm, next to the RMSE of predicting the fit set's mean
position (the "no information" baseline). Fitting on the dataset's own episodes instead (grouped
cross-validation) needs many distinct object positions per fold: with the quick preset's 8
episodes per task the probe could only learn 6-7 positions and did no better than the mean,
whatever the features.

Rows: the backbone's tokens (what the action decoder cross-attends to, text and position code
included), each pipeline model's adapter output h on those tokens, and, for a grounding
backbone, its own pre-training head (no fitting at all).

Usage:
    python analyses/object_probe.py --run runs/quick [--seed 0]        # a pipeline's backbone and models
    python analyses/object_probe.py --backbone BB --data DATA           # one backbone on one dataset
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import parser, write_markdown

ALPHAS = np.logspace(-1, 5, 7)


def readout_rmse(x_fit: np.ndarray, y_fit: np.ndarray, groups: np.ndarray, x_eval: np.ndarray,
                 y_eval: np.ndarray) -> tuple[float, float]:
    """(read-out RMSE, fit-mean RMSE) on the evaluation rows, in the units of y [N, c]: ridge fit on
    (x_fit, y_fit), its strength chosen by GroupKFold over `groups` of the fit rows only."""
    from sklearn.linear_model import Ridge
    from sklearn.model_selection import GridSearchCV, GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    search = GridSearchCV(make_pipeline(StandardScaler(), Ridge()), {"ridge__alpha": ALPHAS},
                          cv=GroupKFold(min(5, len(np.unique(groups)))), scoring="neg_mean_squared_error")
    search.fit(x_fit, y_fit, groups=groups)
    rms = lambda e: float(np.sqrt((e ** 2).sum(1).mean()))  # noqa: E731
    return rms(search.predict(x_eval) - y_eval), rms(y_fit.mean(0) - y_eval)


def backbone_tokens(bb, images: np.ndarray, texts: list[str], batch: int = 128) -> np.ndarray:
    """images uint8 [M, V, H, W, 3] -> the backbone's tokens float32 [M, N, d]."""
    import torch

    with torch.inference_mode():
        return torch.cat([bb.encode(images[s:s + batch], texts[s:s + batch]).tokens
                          for s in range(0, len(images), batch)]).numpy()


def episode_frames(ds, cameras, stride: int):
    """Every `stride`-th frame of the dataset's episodes whose task has annotated objects:
    (images [M, V, H, W, 3], texts, labels [M, L], mask [M, L], episode [M], progress [M] = t / T)."""
    from rsclviz.sim.annotated import TASKS, object_labels

    ims, texts, ys, ms, eps, prog = [], [], [], [], [], []
    for i in ds.episode_indices:
        meta = ds.episode_meta(i)
        if meta.get("task_name") not in TASKS:
            continue
        e = ds.load_episode(i, images=True, cameras=cameras)
        rows = np.arange(0, ds.episode_length(i), stride)
        y, m = object_labels(meta["task_name"], meta["layout"], e.features["observation.environment_state"][rows])
        ims.append(np.stack([e.images[c][rows] for c in cameras], 1))
        texts += [meta.get("instruction", e.task)] * len(rows)
        ys.append(y)
        ms.append(np.broadcast_to(m, y.shape))
        eps.append(np.full(len(rows), i))
        prog.append(rows / ds.episode_length(i))
    return (np.concatenate(ims), texts, np.concatenate(ys), np.concatenate(ms), np.concatenate(eps),
            np.concatenate(prog))


def fit_frames(ds, cameras, scenes: int, seed: int):
    """Annotated frames of `scenes` fresh scenes in the dataset's tasks and families."""
    from rsclviz.sim.annotated import annotated_frames
    from rsclviz.sim.tasks import get_task
    from rsclviz.train.pretrain import _dataset_scenes

    tasks, fams = _dataset_scenes(ds)
    size = int(ds.camera_resolution(cameras[0])[0])
    fr = annotated_frames(scenes, cameras=cameras, image_size=size, tasks=tasks, families=fams, seed=seed)
    return fr, [get_task(t).instruction for t in fr.task]


def probe_table(reps_fit: dict, reps_eval: dict, fit, ev, heads: dict) -> tuple[list[str], list[list[str]]]:
    """Markdown header and rows: per object, read-out RMSE (mean-baseline RMSE) in cm."""
    from rsclviz.sim.annotated import label_slices

    (y_f, m_f, g_f), (y_e, m_e) = fit, ev
    header = ["Representation"] + [f"{name}: read-out (mean) cm" for name in label_slices()]
    rows = []
    for name in reps_fit:
        cells = [name]
        for obj, sl in label_slices().items():
            rf, re = m_f[:, sl.start] > 0, m_e[:, sl.start] > 0
            if rf.sum() < 10 or re.sum() == 0:
                cells.append("n/a")
                continue
            err, base = readout_rmse(reps_fit[name][rf], y_f[rf][:, sl], g_f[rf], reps_eval[name][re], y_e[re][:, sl])
            cells.append(f"{100 * err:.1f} ({100 * base:.1f})")
        rows.append(cells)
    for name, pred in heads.items():
        cells = [name]
        for obj, sl in label_slices().items():
            re = m_e[:, sl.start] > 0
            rf = m_f[:, sl.start] > 0
            if re.sum() == 0:
                cells.append("n/a")
                continue
            err = np.sqrt(((pred[re][:, sl] - y_e[re][:, sl]) ** 2).sum(1).mean())
            base = np.sqrt(((y_f[rf][:, sl].mean(0) - y_e[re][:, sl]) ** 2).sum(1).mean())
            cells.append(f"{100 * err:.1f} ({100 * base:.1f})")
        rows.append(cells)
    return header, rows


def head_predictions(bb_dir: Path, bb, images: np.ndarray) -> np.ndarray | None:
    """A grounding backbone's own head on the frames' image tokens -> positions [M, L] (None if it has none)."""
    import torch

    from rsclviz.model.backbone import preprocess
    from rsclviz.train.pretrain import HEAD, image_features, load_head

    if not (bb_dir / HEAD).is_file():
        return None
    head, mean, scale = load_head(bb_dir / HEAD)
    out = []
    with torch.inference_mode():
        for s in range(0, len(images), 128):
            x = torch.from_numpy(images[s:s + 128])
            b, v = x.shape[:2]
            x = preprocess(x.flatten(0, 1), bb.cfg.image_size).reshape(b, v, 3, bb.cfg.image_size, bb.cfg.image_size)
            out.append(head(image_features(bb, x)) * scale + mean)
    return torch.cat(out).numpy()


def main() -> None:
    import warnings

    import torch

    from rsclviz.datasets.reader import open_dataset
    from rsclviz.io import write_json
    from rsclviz.model.backbone import load_backbone

    ap = parser(__doc__)
    ap.add_argument("--seed", type=int, default=0, help="training seed of the pipeline's models")
    ap.add_argument("--backbone", type=Path, help="probe this backbone on --data instead of a pipeline run")
    ap.add_argument("--data", type=Path, help="dataset for --backbone")
    ap.add_argument("--scenes", type=int, default=600, help="annotated scenes the read-out is fit on")
    ap.add_argument("--stride", type=int, default=4, help="every STRIDE-th frame of the dataset's episodes")
    ap.add_argument("--name", default="object_probe", help="output file stem")
    args = ap.parse_args()
    torch.set_num_threads(2)
    warnings.filterwarnings("ignore", module="sklearn")  # ill-conditioned folds at small alphas
    bb_dir = args.backbone or args.run / "backbone"
    ds = open_dataset(args.data or args.run / "data")
    bb = load_backbone(bb_dir)
    fr, fit_texts = fit_frames(ds, bb.cameras, args.scenes, seed=10_000 + bb.cfg.seed)
    ims, texts, y_e, m_e, ep, _ = episode_frames(ds, bb.cameras, args.stride)
    tok_f, tok_e = backbone_tokens(bb, fr.images, fit_texts), backbone_tokens(bb, ims, texts)
    reps_fit = {"pre-trained backbone, all tokens": tok_f.reshape(len(tok_f), -1)}
    reps_eval = {"pre-trained backbone, all tokens": tok_e.reshape(len(tok_e), -1)}
    if args.backbone is None:
        from rsclviz.train.checkpoint import load_policy

        for name, key in (("action prediction only", "action_only"), ("RS-CL", "rscl")):
            pol = load_policy(args.run / "runs" / f"{key}-seed{args.seed}")
            with torch.inference_mode():
                h = lambda t: torch.cat([pol.vla.embed(torch.from_numpy(t[s:s + 256]))["h"]  # noqa: E731
                                         for s in range(0, len(t), 256)]).flatten(1).numpy()
                reps_fit[f"{name}, adapter output h"], reps_eval[f"{name}, adapter output h"] = h(tok_f), h(tok_e)
    heads = {}
    pred = head_predictions(Path(bb_dir), bb, ims)
    if pred is not None:
        heads["grounding head (no fitting)"] = pred
    header, rows = probe_table({k: v.astype(np.float64) for k, v in reps_fit.items()},
                               {k: v.astype(np.float64) for k, v in reps_eval.items()},
                               (fr.labels, fr.mask, fr.episode), (y_e, m_e), heads)
    notes = [f"read-out fit on {len(fr)} annotated frames of {args.scenes} fresh scenes (seed "
             f"{10_000 + bb.cfg.seed}), evaluated on {len(y_e)} frames (every {args.stride}th) of "
             f"{len(np.unique(ep))} dataset episodes; in brackets: predicting the fit set's mean",
             f"backbone {bb_dir} (objective {getattr(bb.cfg, 'objective', 'simclr')}), dataset {ds.root}",
             "cube: its current position (it moves once grasped); handle: swings with the door"]
    write_markdown(args.out / f"{args.name}.md", "Object-position read-out (RMSE, cm)", header, rows, notes)
    write_json(args.out / f"{args.name}.json", {"header": header, "rows": rows, "notes": notes})


if __name__ == "__main__":
    main()
