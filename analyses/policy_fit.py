"""Does a policy fit its own demonstrations, and how predictable are they? (issue 11, item 3)

Closed-loop failure has three candidate causes: the backbone does not show what the action
depends on, the model is not fit, or the demonstrations' actions are not a function of what a
policy observes. This script separates the last two, per task and action dimension, on the
dataset's own (training) frames:

- policy, one sample / mean of K: R^2 of the policy's predicted chunk (first `--steps` actions,
  flow noise of K seeds) against the demonstration's chunk at the same frame;
- k-NN on state + object positions, held-out episodes: R^2 of a k-nearest-neighbour regression
  of the demonstration's action from the proprioceptive state and the true task-object
  positions (`rsclviz.sim.annotated.object_labels`: everything a Markov expert would need),
  fit on the other episodes of the task (GroupKFold). It bounds what any policy that sees the
  present, perfectly, can reach across episodes: timing and via points drawn per episode and
  not visible in the frame keep it low.

R^2 = 1 - SSE / SST per action dimension, pooled over frames and chunk steps (0: no better
than the dimension's mean; negative: worse).

Usage:
    python analyses/policy_fit.py --run runs/quick [--seed 0]          # the pipeline's models
    python analyses/policy_fit.py --policy RUN --data DATA              # one training run
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import parser, write_markdown

ACTION_NAMES = ("dx", "dy", "dz", "rx", "ry", "rz", "grip")


def r2_per_dim(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """R^2 per last-axis dimension of predictions against targets (any leading shape) -> [A]."""
    p = pred.reshape(-1, pred.shape[-1]).astype(np.float64)
    t = true.reshape(-1, true.shape[-1]).astype(np.float64)
    sst = ((t - t.mean(0)) ** 2).sum(0)
    return 1.0 - ((p - t) ** 2).sum(0) / np.where(sst > 0, sst, np.nan)


def knn_r2(x: np.ndarray, y: np.ndarray, groups: np.ndarray, k: int = 5) -> np.ndarray:
    """Held-out-group R^2 per dimension of y [N, A] from a k-NN regression on standardised
    x [N, F] (GroupKFold over `groups`, at most 5 folds)."""
    from sklearn.model_selection import GroupKFold, cross_val_predict
    from sklearn.neighbors import KNeighborsRegressor
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    folds = GroupKFold(min(5, len(np.unique(groups))))
    model = make_pipeline(StandardScaler(), KNeighborsRegressor(n_neighbors=k))
    return r2_per_dim(cross_val_predict(model, x, y, groups=groups, cv=folds), y)


def task_frames(ds, task: str, stride: int, steps: int):
    """Frames of `task`'s episodes (every `stride`-th with a full chunk ahead): episode ids [n],
    frame ids [n], states [n, S], object labels [n, L], action chunks [n, steps, A]."""
    from rsclviz.sim.annotated import object_labels

    ep_ids, frames, states, objects, chunks = [], [], [], [], []
    for i in ds.episode_indices:
        meta = ds.episode_meta(i)
        if meta.get("task_name") != task:
            continue
        e = ds.load_episode(i, images=False)
        st = np.asarray(e.features["observation.state"], np.float32).reshape(e.length, -1)
        ac = np.asarray(e.features["action"], np.float32).reshape(e.length, -1)
        env = np.asarray(e.features["observation.environment_state"], np.float32).reshape(e.length, -1)
        rows = np.arange(0, e.length - steps + 1, stride)
        y, _ = object_labels(task, meta["layout"], env)
        ep_ids.append(np.full(len(rows), i))
        frames.append(rows)
        states.append(st[rows])
        objects.append(y[rows])
        chunks.append(np.stack([ac[r:r + steps] for r in rows]))
    return tuple(np.concatenate(a) for a in (ep_ids, frames, states, objects, chunks))


def policy_chunks(pol, ds, ep_ids: np.ndarray, frames: np.ndarray, states: np.ndarray, samples: int,
                  steps: int) -> np.ndarray:
    """The policy's first `steps` actions at each frame, for flow-noise seeds 0..samples-1 ->
    [samples, n, steps, A] (raw units)."""
    import torch

    cams = pol.backbone.cameras
    out = np.empty((samples, len(frames), steps, pol.vla.action_dim), np.float32)
    for i in np.unique(ep_ids):
        sel = np.flatnonzero(ep_ids == i)
        e = ds.load_episode(int(i), images=True, cameras=cams)
        imgs = np.stack([e.images[c] for c in cams], 1)[frames[sel]]
        with torch.inference_mode():
            tok = pol.encode(torch.from_numpy(imgs), [e.task] * len(sel))
            st = torch.from_numpy(states[sel])
            for s in range(samples):
                out[s, sel] = pol.predict(tok, st, seed=s, instructions=[e.task] * len(sel))[:, :steps].numpy()
    return out


def fmt(v: float) -> str:
    return "n/a" if not np.isfinite(v) else f"{v:.2f}"


def main() -> None:
    import torch

    from rsclviz.datasets.reader import open_dataset
    from rsclviz.sim.annotated import label_mask, oracle_objects
    from rsclviz.io import write_json
    from rsclviz.policy import load_policy

    ap = parser(__doc__)
    ap.add_argument("--seed", type=int, default=0, help="training seed of the pipeline's models")
    ap.add_argument("--policy", type=Path, action="append", help="a training run (repeatable) instead of a pipeline's")
    ap.add_argument("--data", type=Path, help="dataset for --policy (default: the pipeline's)")
    ap.add_argument("--stride", type=int, default=3, help="every STRIDE-th frame of each episode")
    ap.add_argument("--steps", type=int, default=8, help="chunk steps compared")
    ap.add_argument("--samples", type=int, default=4, help="flow-noise samples per frame")
    ap.add_argument("--name", default="policy_fit", help="output file stem")
    args = ap.parse_args()
    torch.set_num_threads(2)
    ds = open_dataset(args.data or args.run / "data")
    runs = ({p.name: p for p in args.policy} if args.policy else
            {k: args.run / "runs" / f"{k}-seed{args.seed}" for k in ("action_only", "rscl")})
    pols = {name: load_policy(p) for name, p in runs.items()}
    tasks = sorted({ds.episode_meta(i).get("task_name") for i in ds.episode_indices})
    header = ["task", "estimator", *ACTION_NAMES]
    rows, out = [], {}
    for task in tasks:
        ep, fr, st, obj, true = task_frames(ds, task, args.stride, args.steps)
        res = {"k-NN on state + object positions, held-out episodes":
               knn_r2(np.concatenate([st, obj], 1), true[:, 0], ep)}
        for name, pol in pols.items():
            seen = np.concatenate([st, oracle_objects(obj, label_mask(task), st)], 1) if pol.config.oracle_objects else st
            pred = policy_chunks(pol, ds, ep, fr, seen, args.samples, args.steps)
            res[f"{name}: one sample"] = r2_per_dim(pred[0], true)
            res[f"{name}: mean of {args.samples}"] = r2_per_dim(pred.mean(0), true)
        for est, r2 in res.items():
            rows.append([task, est, *map(fmt, r2)])
        out[task] = {k: [float(x) if np.isfinite(x) else None for x in v] for k, v in res.items()}
    notes = [f"R^2 per action dimension on the training frames of {ds.root} (one frame in {args.stride}; "
             f"policies: the first {args.steps} actions of the chunk; k-NN: the next action)",
             "runs: " + ", ".join(f"{k} = {v}" for k, v in runs.items())]
    write_markdown(args.out / f"{args.name}.md", "Policy fit to its demonstrations (R^2)", header, rows, notes)
    write_json(args.out / f"{args.name}.json", {"header": header, "rows": rows, "r2": out, "notes": notes})


if __name__ == "__main__":
    main()
