"""Do the representations see the objects the policy must reach? A linear probe of each task
object's position (reach target, pick-place cube and target, door cabinet) from the
representations of a pipeline run: ridge regression on standardised features, evaluated on
held-out episodes (5-fold GroupKFold over episodes, ridge strength chosen by an inner GroupKFold
on the training folds only). Reported: RMSE in cm, next to the RMSE of predicting the training
folds' mean position (the "no information" baseline).

Two views of each learned representation:
- "all tokens": the N token vectors the action decoder cross-attends to, concatenated (the
  backbone's tokens; the adapter output h of each model), every 16th frame;
- "pooled": the bundle the report analyses (tokens averaged: where an object is, is averaged away).
The state row knows an object only through the arm's motion toward it.

Not a paper table: it explains the closed-loop results. A representation whose probe error is
close to the baseline carries (linearly) no information about where the object is, and a
policy conditioned on it can at best memorise its demonstrations.

Usage: python analyses/object_probe.py [--run runs/quick] [--out analyses/out] [--seed 0]
"""

from __future__ import annotations

import numpy as np
from common import parser, write_markdown

ALPHAS = np.logspace(-1, 5, 7)
STRIDE = 16
OBJECTS = {  # task -> (layout key, coordinates) per object
    "reach": (("target", 3),),
    "pick_place": (("cube_xy", 2), ("target_xy", 2)),
    "open_door": (("cabinet", 2),),
}


def position(layout: dict, key: str, n: int) -> np.ndarray:
    """One object's position [n] (m) from an episode's layout."""
    v = [layout["cabinet_x"], layout["cabinet_y"]] if key == "cabinet" else layout[key]
    return np.asarray(v[:n], float)


def probe_rmse(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5) -> tuple[float, float]:
    """(probe RMSE, mean-baseline RMSE) in the units of y [N, c]; episode-grouped nested CV."""
    from sklearn.linear_model import Ridge
    from sklearn.model_selection import GridSearchCV, GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    pred, base = np.empty_like(y), np.empty_like(y)
    for tr, te in GroupKFold(folds).split(x, y, groups):
        search = GridSearchCV(make_pipeline(StandardScaler(), Ridge()), {"ridge__alpha": ALPHAS},
                              cv=GroupKFold(folds - 1), scoring="neg_mean_squared_error")
        search.fit(x[tr], y[tr], groups=groups[tr])
        pred[te] = search.predict(x[te])
        base[te] = y[tr].mean(0)
    rms = lambda e: float(np.sqrt((e ** 2).sum(1).mean()))  # noqa: E731
    return rms(pred - y), rms(base - y)


def token_features(run, seed: int, ds) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (features [M, N*d], episode [M])} of every STRIDE-th frame: backbone tokens and
    each model's adapter output h, from the pipeline's feature cache."""
    import torch

    from rsclviz.train.cache import FeatureCache
    from rsclviz.train.checkpoint import load_policy
    from rsclviz.train.data import TrainData

    out = {}
    read: dict[str, tuple[torch.Tensor, np.ndarray]] = {}  # backbone fingerprint -> (tokens, episode)
    for name, key in (("action prediction only", "action_only"), ("RS-CL", "rscl")):
        pol = load_policy(run / "runs" / f"{key}-seed{seed}")
        if pol.backbone.fingerprint not in read:  # the pipeline's models share one backbone
            cache = FeatureCache.open_or_build(ds, pol.backbone, run / "cache")
            data = TrainData.from_cache(ds, cache, pol.config.horizon)
            rows = np.flatnonzero(data.frame % STRIDE == 0)
            read[pol.backbone.fingerprint] = (data.tokens_fn(rows), data.episode[rows])
        tokens, episode = read[pol.backbone.fingerprint]
        with torch.inference_mode():
            h = torch.cat([pol.vla.embed(tokens[s:s + 256])["h"] for s in range(0, len(tokens), 256)])
        out.setdefault("pre-trained backbone", (tokens.flatten(1).numpy(), episode))
        out[name] = (h.flatten(1).numpy(), episode)
    return out


def main() -> None:
    import warnings

    from rsclviz.bundle import Bundle
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.io import write_json

    ap = parser(__doc__)
    ap.add_argument("--seed", type=int, default=0, help="training seed of the models")
    args = ap.parse_args()
    files = {"pre-trained backbone": f"backbone-seed{args.seed}.npz",
             "action prediction only": f"action_only-seed{args.seed}.npz",
             "RS-CL": f"rscl-seed{args.seed}.npz", "ground-truth proprioceptive state": "proprio.npz"}
    paths = {name: args.run / "bundles" / f for name, f in files.items()}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise SystemExit(f"{missing[0]}: not found; run `rsclviz pipeline --out {args.run}` first")
    ds = open_dataset(args.run / "data")
    metas = {i: ds.episode_meta(i) for i in ds.episode_indices}
    reps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, (x, ep) in token_features(args.run, args.seed, ds).items():
        reps[f"{name}, all tokens"] = (x, ep)
    for name, p in paths.items():
        b = Bundle.load(p)
        reps[name if name.startswith("ground") else f"{name}, pooled"] = (b.embeddings, b.episode)

    warnings.filterwarnings("ignore", module="sklearn")  # ill-conditioned folds at small alphas
    header = ["Representation"]
    cells = {name: [name] for name in reps}
    for task, objects in OBJECTS.items():
        for key, n in objects:
            header.append(f"{task} {key.replace('_xy', '')}: probe (mean) cm")
            for name, (x, ep) in reps.items():
                rows = np.flatnonzero([metas[int(e)].get("task_name") == task for e in ep])
                if len(np.unique(ep[rows])) < 10:
                    cells[name].append("n/a")
                    continue
                y = np.stack([position(metas[int(e)]["layout"], key, n) for e in ep[rows]])
                err, base = probe_rmse(x[rows].astype(np.float64), y, ep[rows])
                cells[name].append(f"{100 * err:.1f} ({100 * base:.1f})")
    notes = ["RMSE of a ridge probe on held-out episodes (5-fold GroupKFold over episodes, ridge strength "
             "by an inner GroupKFold), in brackets the RMSE of predicting the training folds' mean on the "
             "same rows and folds",
             f"measured on {args.run} (models of training seed {args.seed}; all tokens every {STRIDE}th frame, "
             "pooled bundles at the pipeline's stride)",
             "the models were trained on every episode's actions, so the held-out episodes are held out "
             "from the probe, not from the representation: this can only flatter the learned rows"]
    write_markdown(args.out / "object_probe.md", "Object-position probe (RMSE, cm)", header,
                   [cells[name] for name in reps], notes)
    write_json(args.out / "object_probe.json", {"header": header, "rows": [cells[n] for n in reps],
                                                "notes": notes})


if __name__ == "__main__":
    main()
