"""analyses/token_groups.py: the token groups of a backbone's layout (against a real tiny
backbone with keypoint and fused tokens), per-group KNN accuracy that finds the group carrying
the phase, and the token extraction's row order against a backbone bundle."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from token_groups import backbone_tokens, group_accuracies, token_groups  # noqa: E402


def test_groups_follow_a_real_backbone_layout_fused_token_included():
    import torch

    from rsclviz.model.backbone import Backbone, BackboneConfig

    torch.manual_seed(0)
    cams = ["left", "wrist"]
    bb = Backbone(BackboneConfig.for_size("tiny", cameras=cams, keypoints=2, fuse=True)).eval()
    images = np.random.default_rng(0).integers(0, 256, (3, 2, 32, 32, 3), dtype=np.uint8)
    with torch.no_grad():
        out = bb.encode(images, ["open the door"] * 3)
    tok = out.tokens.numpy()
    text, views = bb.layout(len(cams))
    g = token_groups(text, views, cams, keypoint_token=True, n_tokens=tok.shape[1])
    # "all tokens" is the mean the report pools, the fused token included
    np.testing.assert_allclose(tok[:, g["all tokens (the report's row)"]].mean(1), tok.mean(1), rtol=1e-6)
    assert g["fused token(s)"] == [tok.shape[1] - 1]
    assert g["text tokens"] == list(range(bb.cfg.text_tokens))
    # a view's slice is where that view's image goes: redrawing one view changes its own tokens
    # (and the fused token, which reads every view) and no other view's
    for v, cam in enumerate(cams):
        other = images.copy()
        other[:, v] = 255 - other[:, v]
        with torch.no_grad():
            changed = np.abs(bb.encode(other, ["open the door"] * 3).tokens.numpy() - tok).max((0, 2)) > 1e-6
        assert set(np.flatnonzero(changed)) == set(g[f"{cam}: all its tokens"] + g["fused token(s)"])
    assert g["left: cell tokens"] + g["left: keypoint token"] == g["left: all its tokens"]
    assert g["the views without the wrist camera"] == g["left: all its tokens"]
    assert len(g["left: cell tokens"]) == bb.cfg.grid ** 2


def test_the_group_that_holds_the_phase_is_found_within_each_task():
    # 12 episodes of 16 frames, two tasks; token 1 carries the phase, token 0 the scene, token 2 noise
    rng = np.random.default_rng(0)
    n_ep, T = 12, 16
    episode = np.repeat(np.arange(n_ep), T)
    task = np.repeat(np.arange(n_ep) % 2, T)
    phase = np.tile(np.arange(T) // 2, n_ep)                # 8 phases
    scene = np.repeat(np.arange(n_ep) % 3, T)
    tokens = rng.normal(size=(n_ep * T, 3, 8))
    # the phase code is shifted per task: neighbours from the other task would vote wrongly
    tokens[:, 1] += 10 * np.eye(8)[(phase + 3 * task) % 8]
    tokens[:, 0] += 10 * np.eye(8)[scene]
    groups = {"scene": [0], "phase": [1], "noise": [2]}
    r = {x["group"]: x for x in group_accuracies(tokens, groups, phase, scene, episode, task)}
    assert r["phase"]["progress"] > 0.9 and r["scene"]["scene"] > 0.9
    prior = r["noise"]["progress_prior"]
    assert abs(prior - 1 / 8) < 1e-9
    assert r["noise"]["progress"] < 3 * prior and r["scene"]["progress"] < 3 * prior
    assert r["noise"]["scene"] < 0.6 and r["phase"]["scene"] < 0.6
    # without the task grouping the shifted codes mislead: the grouping is what makes it work
    r_all = {x["group"]: x for x in group_accuracies(tokens, groups, phase, scene, episode, np.zeros_like(task))}
    assert r_all["phase"]["progress"] < 0.6


def test_tokens_follow_the_bundle_rows_and_a_foreign_bundle_is_refused(tmp_path, make_dataset, make_backbone):
    from rsclviz.bundle import Bundle
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.errors import RsclvizError
    from rsclviz.extract import strided_episodes
    from rsclviz.model.backbone import load_backbone

    data = make_dataset(tmp_path / "d", episodes=3, length=20)
    ds, bb = open_dataset(data), load_backbone(make_backbone(tmp_path / "bb", data))
    cams = list(bb.cameras)
    emb, eps, frames = [], [], []
    for i, rows, ep in strided_episodes(ds, 4, images=True, cameras=cams):
        emb.append(bb.encode(np.stack([ep.images[c] for c in cams], 1), [ep.task] * len(rows)).tokens.mean(1).numpy())
        eps.append(np.full(len(rows), i))
        frames.append(rows)
    emb, eps, frames = np.concatenate(emb), np.concatenate(eps), np.concatenate(frames)
    perm = np.lexsort((frames, -eps))          # episodes in reverse order, frames increasing
    ref = Bundle(embeddings=emb[perm], states=np.zeros((len(emb), 2), np.float32), episode=eps[perm],
                 frame=frames[perm])
    tokens = backbone_tokens(ref, ds, bb)
    np.testing.assert_allclose(tokens.mean(1), ref.embeddings, atol=1e-5)   # in the bundle's row order
    wrong = Bundle(embeddings=emb[perm] + 1, states=ref.states, episode=ref.episode, frame=ref.frame)
    with pytest.raises(RsclvizError, match="differ from the bundle"):
        backbone_tokens(wrong, ds, bb)
