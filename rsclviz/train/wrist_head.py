"""Fitting the wrist view's depth and visibility read-outs (`rsclviz.model.wrist.WristReadout`) on
the annotated frames of grounding pre-training; saved next to the backbone as `wrist_head.safetensors`.

    head = fit_wrist_head(features, pixels, present, cam_rot, cam_offset, tan_half)
    # features [M, T * d]: the wrist view's tokens (no position code), flattened
    # pixels [M, K, 3]: (u, v, depth) of each located object in the wrist view (SceneView.project)
    # present [M, K] bool: the frame's task has object k
    save_wrist_head(head, path, backbone_sha256); load_wrist_head(path) -> dict of tensors

The labels are image annotations only (where each object appears and how far along the optical
axis), like a VLM's grounding data; no robot state. sklearn's Ridge and LogisticRegression do the
fits; their standardisation is folded into the saved weights, so the readout is two matrix products.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path, check_safetensors

WRIST_HEAD = "wrist_head.safetensors"
KEYS = ("depth_weight", "depth_bias", "seen_weight", "seen_bias", "cam_rot", "cam_offset", "tan_half")
MIN_DEPTH = 0.02    # m: an object nearer than this (or behind the camera) is not in view
RIDGE_ALPHA = 100.0   # on standardised tokens; 1-1e4 give the same held-out error within 5% (issue 11)
LOGISTIC_C = 0.05


def in_view(pixels: np.ndarray) -> np.ndarray:
    """(u, v, depth) [..., 3] -> bool [...]: inside the image and in front of the camera (occlusion
    is not checked: the annotated frames' projection does not)."""
    u, v, d = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    return (d > MIN_DEPTH) & (u > 0) & (u < 1) & (v > 0) & (v < 1)


def _folded(coef: np.ndarray, intercept: np.ndarray, mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A linear model on (x - mean) / std as one on x: (coef / std, intercept - coef @ (mean / std))."""
    w = coef / std[None, :]
    return w, intercept - w @ mean


def fit_wrist_head(features: np.ndarray, pixels: np.ndarray, present: np.ndarray, cam_rot: np.ndarray,
                   cam_offset: np.ndarray, tan_half: float) -> dict[str, torch.Tensor]:
    """Per located object k: ridge of log depth on the frames where k is in view, logistic
    regression of "in view" on the frames where k is present (see the module doc for shapes)."""
    from sklearn.linear_model import LogisticRegression, Ridge

    x = np.asarray(features, np.float64)
    k = pixels.shape[1]
    mean, std = x.mean(0), x.std(0)
    std[std < 1e-8] = 1.0
    z = (x - mean) / std
    dw, db, sw, sb = (np.zeros((k, x.shape[1])), np.zeros(k), np.zeros((k, x.shape[1])), np.zeros(k))
    for j in range(k):
        vis = in_view(pixels[:, j]) & present[:, j]
        if vis.sum() < 10 or (present[:, j] & ~vis).sum() < 10:
            raise RsclvizError(f"wrist head: object {j} is in view in {int(vis.sum())} and out of view in "
                               f"{int((present[:, j] & ~vis).sum())} annotated frames; need >= 10 of each")
        r = Ridge(alpha=RIDGE_ALPHA).fit(z[vis], np.log(pixels[vis, j, 2]))
        w, b = _folded(r.coef_[None], np.atleast_1d(r.intercept_), mean, std)
        dw[j], db[j] = w[0], b[0]
        c = LogisticRegression(C=LOGISTIC_C, max_iter=2000).fit(z[present[:, j]], vis[present[:, j]])
        w, b = _folded(c.coef_, c.intercept_, mean, std)
        sw[j], sb[j] = w[0], b[0]
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32).contiguous()  # noqa: E731
    return {"depth_weight": t(dw), "depth_bias": t(db), "seen_weight": t(sw), "seen_bias": t(sb),
            "cam_rot": t(cam_rot), "cam_offset": t(cam_offset), "tan_half": t([tan_half])}


def save_wrist_head(head: dict[str, torch.Tensor], path: str | os.PathLike, backbone_sha256: str = "",
                    view: str = "wrist") -> None:
    with atomic_path(Path(path), suffix=".safetensors") as tmp:
        save_file({k: head[k] for k in KEYS}, str(tmp),
                  metadata={"format": "rsclviz-wrist-head", "backbone_sha256": backbone_sha256, "view": view})


def load_wrist_head(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata: backbone_sha256, view); a file that is not a wrist head is refused in one line."""
    check_safetensors(Path(path))
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata() or {})
    st = load_file(str(path))
    missing = [k for k in KEYS if k not in st]
    if meta.get("format") != "rsclviz-wrist-head" or missing:
        raise RsclvizError(f"{path}: not a wrist head (missing {', '.join(missing) or 'its format tag'})")
    return st, meta
