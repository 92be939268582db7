"""Which of the frozen backbone's tokens carry the task progress? The backbone row of the report
(mean over all tokens) split by token group: the text tokens, each view's tokens (and, for a
keypoint backbone, its cell tokens and its keypoint token apart), and both fixed views without
the wrist camera. Each group is mean-pooled and scored like the report's row: cross-episode KNN
(k 5) of the DTW task phase (neighbours from the same task) and of the scene family.

Issue 11, item 1 asks the pre-trained backbone's task progress to stay within twice its prior
chance; this says where the phase information that breaks it comes from.

Usage:
    python analyses/token_groups.py --run runs/paper_loc [--seed 0] [--stride 16]
"""

from __future__ import annotations

import numpy as np
from common import parser, write_markdown


def token_groups(text: tuple[int, int], views: list[tuple[int, int]], cameras: list[str],
                 keypoint_token: bool) -> dict[str, list[int]]:
    """{group name: token indices} of a backbone's layout (`Backbone.layout`): text (start, stop),
    one (start, stop) per view in `cameras` order; a keypoint backbone's last token per view is
    its keypoint token."""
    groups = {"all tokens (the report's row)": list(range(text[0], views[-1][1])),
              "text tokens": list(range(*text))}
    for cam, (a, b) in zip(cameras, views):
        groups[f"{cam}: all its tokens"] = list(range(a, b))
        if keypoint_token:
            groups[f"{cam}: cell tokens"] = list(range(a, b - 1))
            groups[f"{cam}: keypoint token"] = [b - 1]
    fixed = [j for cam, (a, b) in zip(cameras, views) if cam != "wrist" for j in range(a, b)]
    if fixed and len(fixed) < views[-1][1] - views[0][0]:
        groups["the views without the wrist camera"] = fixed
    return groups


def group_accuracies(tokens: np.ndarray, groups: dict[str, list[int]], phase: np.ndarray,
                     scene: np.ndarray, episode: np.ndarray, task: np.ndarray) -> list[dict]:
    """tokens [N, T, d] -> per group: scene and task-progress KNN accuracy of its mean token."""
    from rsclviz.metrics.knn import knn_accuracy

    out = []
    for name, idx in groups.items():
        x = tokens[:, idx].mean(1)
        p = knn_accuracy(x, phase, episode, group=task, n_boot=200)
        s = knn_accuracy(x, scene, episode, n_boot=200)
        out.append({"group": name, "tokens": len(idx), "scene": s.accuracy, "progress": p.accuracy,
                    "progress_ci95": p.ci95, "progress_prior": p.chance_prior})
    return out


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--seed", type=int, default=0, help="the training seed whose bundles give the rows")
    args = ap.parse_args()
    import torch

    from rsclviz.bundle import Bundle
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.model.backbone import load_backbone
    from rsclviz.report import bundle_phases

    torch.set_num_threads(1)
    bb_path = args.run / "bundles" / f"backbone-seed{args.seed}.npz"
    if not bb_path.is_file():
        raise SystemExit(f"{bb_path}: not found; run `rsclviz pipeline --out {args.run}` first")
    ref, prop = Bundle.load(bb_path), Bundle.load(args.run / "bundles" / "proprio.npz")
    ds, bb = open_dataset(args.run / "data"), load_backbone(args.run / "backbone")
    cams = list(bb.cfg.cameras)
    chunks = []
    with torch.inference_mode():
        for i in np.unique(ref.episode):
            rows = ref.frame[ref.episode == i]
            e = ds.load_episode(int(i), frames=rows, images=True, cameras=cams)
            chunks.append(bb.encode(np.stack([e.images[c] for c in cams], 1), [e.task] * len(rows)).tokens.numpy())
    tokens = np.concatenate(chunks)
    order = np.concatenate([np.flatnonzero(ref.episode == i) for i in np.unique(ref.episode)])
    if not np.allclose(tokens.mean(1), ref.embeddings[order], atol=1e-4):
        raise SystemExit(f"{bb_path}: the backbone's pooled tokens differ from the bundle's rows")
    phase = bundle_phases([prop])[0].labels[order]
    text, views = bb.layout(len(cams))
    rows = group_accuracies(tokens, token_groups(text, views, cams, bb.cfg.keypoints > 0), phase,
                            prop.scene[order], prop.episode[order], prop.groups[order])
    table = [[r["group"], str(r["tokens"]), f"{100 * r['scene']:.1f}",
              f"{100 * r['progress']:.1f} [{100 * r['progress_ci95'][0]:.1f}, {100 * r['progress_ci95'][1]:.1f}]"]
             for r in rows]
    write_markdown(args.out / "token_groups.md", "The backbone row by token group (KNN accuracy, %)",
                   ["token group (mean-pooled)", "tokens", "scene acc.", "task-progress acc."], table,
                   [f"backbone {args.run / 'backbone'}, the rows of {bb_path} ({len(tokens)} samples)",
                    f"prior chance of task progress {100 * rows[0]['progress_prior']:.1f}% (issue 11 item 1's bar: twice it); "
                    "95% bootstrap intervals over episodes (200 resamples)"])


if __name__ == "__main__":
    main()
