"""Which of the frozen backbone's tokens carry the task progress? The backbone row of the report
(mean over all tokens) split by token group: the text tokens, each view's tokens (and, for a
keypoint backbone, its cell tokens and its keypoint token apart), and both fixed views without
the wrist camera. Each group is mean-pooled and scored like the report's row: cross-episode KNN
(k 5) of the DTW task phase (neighbours from the same task) and of the scene family.

Issue 11, item 1 asks the pre-trained backbone's task progress to stay within twice its prior
chance; this says where the phase information that breaks it comes from.

Usage:
    python analyses/token_groups.py --run runs/paper_loc [--seed 0]
"""

from __future__ import annotations

import numpy as np
from common import parser, write_markdown


def token_groups(text: tuple[int, int], views: list[tuple[int, int]], cameras: list[str],
                 keypoint_token: bool, n_tokens: int) -> dict[str, list[int]]:
    """{group name: token indices} of a backbone's layout (`Backbone.layout`): text (start, stop),
    one (start, stop) per view in `cameras` order; a keypoint backbone's last token per view is
    its keypoint token; tokens after the views (`n_tokens` in all: a fused token) are a group of
    their own."""
    groups = {"all tokens (the report's row)": list(range(n_tokens)),
              "text tokens": list(range(*text))}
    for cam, (a, b) in zip(cameras, views):
        groups[f"{cam}: all its tokens"] = list(range(a, b))
        if keypoint_token:
            groups[f"{cam}: cell tokens"] = list(range(a, b - 1))
            groups[f"{cam}: keypoint token"] = [b - 1]
    fixed = [j for cam, (a, b) in zip(cameras, views) if cam != "wrist" for j in range(a, b)]
    if fixed and len(fixed) < views[-1][1] - views[0][0]:
        groups["the views without the wrist camera"] = fixed
    if n_tokens > views[-1][1]:
        groups["fused token(s)"] = list(range(views[-1][1], n_tokens))
    return groups


def group_accuracies(tokens: np.ndarray, groups: dict[str, list[int]], phase: np.ndarray,
                     scene: np.ndarray, episode: np.ndarray, task: np.ndarray, seed: int = 0) -> list[dict]:
    """tokens [N, T, d] -> per group: scene and task-progress KNN accuracy of its mean token (the
    report's protocol: k 5, euclidean, phase neighbours from the same task, 1000 bootstrap
    resamples over episodes drawn with `seed`)."""
    from rsclviz.metrics.knn import knn_accuracy
    from rsclviz.report import Protocol

    proto = Protocol()
    kw = dict(k=proto.k_knn, metric=proto.knn_metric, n_boot=proto.n_boot, seed=seed)
    out = []
    for name, idx in groups.items():
        x = tokens[:, idx].mean(1)
        p = knn_accuracy(x, phase, episode, group=task, **kw)
        s = knn_accuracy(x, scene, episode, **kw)
        out.append({"group": name, "tokens": len(idx), "scene": s.accuracy, "progress": p.accuracy,
                    "progress_ci95": p.ci95, "progress_prior": p.chance_prior})
    return out


def backbone_tokens(ref, ds, bb) -> np.ndarray:
    """The backbone's tokens [N, T, d] of a backbone bundle's rows (`ref`, made by the pipeline
    from dataset `ds` and backbone `bb`), in the bundle's row order (its mean-pooled embeddings
    are checked against them)."""
    import torch

    from rsclviz.errors import RsclvizError

    cams = list(bb.cameras)
    tokens = None
    with torch.inference_mode():
        for i in np.unique(ref.episode):
            at = np.flatnonzero(ref.episode == i)
            e = ds.load_episode(int(i), frames=ref.frame[at], images=True, cameras=cams)
            t = bb.encode(np.stack([e.images[c] for c in cams], 1), [e.task] * len(at)).tokens.float().numpy()
            if tokens is None:
                tokens = np.empty((len(ref.episode), *t.shape[1:]), np.float32)
            tokens[at] = t
    pooled = tokens.mean(1)
    if pooled.shape != ref.embeddings.shape or not np.allclose(pooled, ref.embeddings, atol=1e-4):
        raise RsclvizError("the backbone's mean-pooled tokens differ from the bundle's rows "
                           "(another backbone or dataset than the bundle's)")
    return tokens


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--seed", type=int, default=0, help="the training seed whose bundles give the rows")
    args = ap.parse_args()
    import torch

    from rsclviz.bundle import Bundle
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.errors import RsclvizError
    from rsclviz.model.backbone import load_backbone
    from rsclviz.report import bundle_phases

    torch.set_num_threads(1)
    bb_path, prop_path = args.run / "bundles" / f"backbone-seed{args.seed}.npz", args.run / "bundles" / "proprio.npz"
    try:
        for path in (bb_path, prop_path):
            if not path.is_file():
                raise RsclvizError(f"{path}: not found; run `rsclviz pipeline --out {args.run}` first")
        ref, prop = Bundle.load(bb_path), Bundle.load(prop_path)
        if not (np.array_equal(prop.episode, ref.episode) and np.array_equal(prop.frame, ref.frame)):
            raise RsclvizError(f"{bb_path} and {prop_path}: their rows differ (bundles of different runs)")
        if prop.scene is None:
            raise RsclvizError(f"{prop_path}: no scene labels (a dataset without rsclviz scene families)")
        ds, bb = open_dataset(args.run / "data"), load_backbone(args.run / "backbone")
        tokens = backbone_tokens(ref, ds, bb)
    except RsclvizError as e:
        raise SystemExit(f"token_groups: {e}") from None
    phase = bundle_phases([prop])[0].labels
    cams = list(bb.cameras)
    text, views = bb.layout(len(cams))
    keypoint_token = getattr(getattr(bb, "cfg", None), "keypoints", 0) > 0
    rows = group_accuracies(tokens, token_groups(text, views, cams, keypoint_token, tokens.shape[1]), phase,
                            prop.scene, prop.episode, prop.groups, seed=args.seed)
    table = [[r["group"], str(r["tokens"]), f"{100 * r['scene']:.1f}",
              f"{100 * r['progress']:.1f} [{100 * r['progress_ci95'][0]:.1f}, {100 * r['progress_ci95'][1]:.1f}]"]
             for r in rows]
    write_markdown(args.out / "token_groups.md", "The backbone row by token group (KNN accuracy, %)",
                   ["token group (mean-pooled)", "tokens", "scene acc.", "task-progress acc."], table,
                   [f"backbone {args.run / 'backbone'}, the rows of {bb_path} ({len(tokens)} samples)",
                    f"prior chance of task progress {100 * rows[0]['progress_prior']:.1f}% (issue 11 item 1's bar: twice it); "
                    "95% bootstrap intervals over episodes (1000 resamples, the report's)"])


if __name__ == "__main__":
    main()
