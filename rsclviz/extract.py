"""Embeddings from a dataset into an embedding bundle.

`reference_bundle` builds the two references every report compares a model against, straight
from a LeRobot dataset (no model needed):
- "proprio": the ground-truth proprioceptive state itself (the paper's upper-bound reference for
  task progress);
- "pixels": the raw camera frames, each view downsampled to `pixel_size` x `pixel_size` RGB and
  concatenated (a purely visual-appearance representation: a floor for scene dominance, the role
  the pre-trained VLM plays in the paper).

Samples are every `stride`-th frame of each episode (stride 16 is the paper's window size).
Checkpoint extraction (the adapter output a policy's action decoder is conditioned on) arrives
with the trainer.
"""

from __future__ import annotations

import os
from typing import Iterable

import numpy as np

from rsclviz.bundle import Bundle
from rsclviz.errors import RsclvizError

REFERENCES = ("proprio", "pixels")
STATE_KEY = "observation.state"


def _downsample(images: np.ndarray, size: int) -> np.ndarray:
    """Area-average uint8 [T, H, W, 3] to float32 [T, size, size, 3] in [0, 1] (H, W divisible)."""
    t, h, w, c = images.shape
    if h % size or w % size:
        raise RsclvizError(f"camera images {h}x{w} are not divisible by --pixel-size {size}")
    x = images.reshape(t, size, h // size, size, w // size, c).astype(np.float32)
    return x.mean(axis=(2, 4)) / 255.0


def reference_bundle(dataset, kind: str, stride: int = 16, episodes: Iterable[int] | None = None,
                     pixel_size: int = 8, progress: bool = False) -> Bundle:
    """A bundle of reference embeddings ("proprio" or "pixels") from an opened dataset.

    dataset: `rsclviz.datasets.reader.Dataset`. Returns embeddings [N, d] (proprio: d = state dim;
    pixels: d = views * pixel_size^2 * 3), states [N, s], episode, frame, scene (family name
    when the dataset has rsclviz metadata), task, group (by task name) and provenance.
    """
    from rsclviz.progress import track

    if kind not in REFERENCES:
        raise RsclvizError(f"unknown reference {kind!r}; expected one of {REFERENCES}")
    if stride < 1:
        raise RsclvizError(f"--stride must be >= 1, got {stride}")
    if STATE_KEY not in dataset.feature_keys:
        raise RsclvizError(f"{dataset.root}: no {STATE_KEY!r} feature (found {dataset.feature_keys})")
    eps = list(dataset.episode_indices if episodes is None else episodes)
    want_images = kind == "pixels"
    if want_images and not dataset.cameras:
        raise RsclvizError(f"{dataset.root}: no camera features for the pixels reference")
    emb, states, episode, frame, scene, task, group = [], [], [], [], [], [], []
    for i in track(eps, f"{kind} bundle", enabled=progress):
        ep = dataset.load_episode(i, images=want_images)
        rows = np.arange(0, ep.length, stride)
        st = np.asarray(ep.features[STATE_KEY], dtype=np.float32)[rows]
        if want_images:
            views = [_downsample(ep.images[c][rows], pixel_size).reshape(len(rows), -1)
                     for c in dataset.cameras]
            emb.append(np.concatenate(views, axis=1))
        else:
            emb.append(st)
        meta = dataset.episode_meta(i)
        states.append(st)
        episode.append(np.full(len(rows), i, dtype=np.int64))
        frame.append(rows.astype(np.int64))
        scene.append(np.full(len(rows), str(meta.get("family_name", meta.get("family", "unknown")))))
        task.append(np.full(len(rows), ep.task))
        group.append(np.full(len(rows), str(meta.get("task_name", ep.task))))
    if not emb:
        raise RsclvizError(f"{dataset.root}: no episodes selected")
    groups = np.unique(np.concatenate(group), return_inverse=True)[1].astype(np.int64)
    has_scene = any("family" in dataset.episode_meta(i) or "family_name" in dataset.episode_meta(i)
                    for i in eps)
    name = {"proprio": "ground-truth proprioceptive state",
            "pixels": f"raw pixels ({pixel_size}x{pixel_size} RGB x {len(dataset.cameras)} views)"}[kind]
    return Bundle(
        embeddings=np.concatenate(emb), states=np.concatenate(states),
        episode=np.concatenate(episode), frame=np.concatenate(frame),
        scene=np.concatenate(scene) if has_scene else None, task=np.concatenate(task), group=groups,
        meta={"name": name, "source": f"reference:{kind}", "dataset": os.fspath(dataset.root),
              "stride": stride, "pixel_size": pixel_size if want_images else None},
    )
