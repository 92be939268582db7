"""Embeddings from a dataset into an embedding bundle.

`reference_bundle` builds the two references every report compares a model against, straight
from a LeRobot dataset (no model needed):
- "proprio": the ground-truth proprioceptive state itself (the paper's upper-bound reference for
  task progress);
- "pixels": the raw camera frames, each view downsampled to `pixel_size` x `pixel_size` RGB and
  concatenated (a purely visual-appearance representation: a floor for scene dominance, the role
  the pre-trained VLM plays in the paper).

Samples are every `stride`-th frame of each episode (stride 16 is the paper's window size).

`checkpoint_bundle` extracts a trained rsclviz policy's representations from the same frames:
`layer="adapter"` (default) the adapter output h that the action decoder cross-attends to (the
paper's conditioning representation), `"backbone"` the frozen backbone tokens (the pre-trained
VLM reference), `"summary"` the summary token w, `"projector"` z; token sequences are pooled
(`pool="mean"` over tokens, `"flatten"`, or `"summary"` = w for the adapter).

`capture(module, layer_name, batches)` is the generic path for models rsclviz did not train:
a forward hook on any `torch.nn.Module` by dotted name (see README for GR00T / LeRobot recipes).
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from rsclviz.bundle import Bundle
from rsclviz.checkpoints import checkpoint_kind
from rsclviz.errors import RsclvizError
from rsclviz.io import file_sha256
from rsclviz.lerobot_policy import lerobot_bundle
from rsclviz.policy import load_policy
from rsclviz.progress import track
from rsclviz.validate import check_int

REFERENCES = ("proprio", "pixels")
LAYERS = ("adapter", "backbone", "summary", "projector")
POOLS = ("mean", "summary", "flatten")
STATE_KEY = "observation.state"


def _downsample(images: np.ndarray, size: int) -> np.ndarray:
    """Area-average uint8 [T, H, W, 3] to float32 [T, size, size, 3] in [0, 1] (H, W divisible)."""
    t, h, w, c = images.shape
    if h % size or w % size:
        raise RsclvizError(f"camera images {h}x{w} are not divisible by pixel_size={size}")
    x = images.reshape(t, size, h // size, size, w // size, c).astype(np.float32)
    return x.mean(axis=(2, 4)) / 255.0


def strided_episodes(dataset, stride: int, episodes: Iterable[int] | None = None, label: str = "",
                     progress: bool = False, **load):
    """(episode index, sample rows, its Episode with only those frames loaded) for every selected
    episode (default: all), rows = every `stride`-th frame: the loop each extraction shares.
    `load`: `Dataset.load_episode` keywords (images, cameras)."""
    eps = list(dataset.episode_indices if episodes is None else episodes)
    for i in track(eps, label, enabled=progress):
        rows = np.arange(0, dataset.episode_length(i), stride)
        yield i, rows, dataset.load_episode(i, frames=rows, **load)


def reference_bundle(dataset, kind: str, stride: int = 16, episodes: Iterable[int] | None = None,
                     pixel_size: int = 8, progress: bool = False) -> Bundle:
    """A bundle of reference embeddings ("proprio" or "pixels") from an opened dataset.

    dataset: `rsclviz.datasets.reader.Dataset`. Returns embeddings [N, d] (proprio: d = state dim;
    pixels: d = views * pixel_size^2 * 3), states [N, s], episode, frame, scene (family name
    when the dataset has rsclviz metadata), task, group (by task name) and provenance.
    """
    if kind not in REFERENCES:
        raise RsclvizError(f"unknown reference {kind!r}; expected one of {REFERENCES}")
    if stride < 1:
        raise RsclvizError(f"stride must be >= 1, got {stride}")
    if STATE_KEY not in dataset.feature_keys:
        raise RsclvizError(f"{dataset.root}: no {STATE_KEY!r} feature (found {dataset.feature_keys})")
    want_images = kind == "pixels"
    if want_images and not dataset.cameras:
        raise RsclvizError(f"{dataset.root}: no camera features for the pixels reference")
    acc = SampleRows(dataset)
    for i, rows, ep in strided_episodes(dataset, stride, episodes, f"{kind} bundle", progress,
                                        images=want_images):
        if want_images:
            views = [_downsample(ep.images[c], pixel_size).reshape(len(rows), -1)
                     for c in dataset.cameras]
            acc.add(i, rows, ep, np.concatenate(views, axis=1))
        else:
            acc.add(i, rows, ep, np.asarray(ep.features[STATE_KEY], dtype=np.float32)[rows])
    name = {"proprio": "ground-truth proprioceptive state",
            "pixels": f"raw pixels ({pixel_size}x{pixel_size} RGB x {len(dataset.cameras)} views)"}[kind]
    return acc.bundle({"name": name, "source": f"reference:{kind}", "dataset": os.path.abspath(dataset.root),
                       "stride": stride, "pixel_size": pixel_size if want_images else None})


class SampleRows:
    """The per-episode sample rows of one extraction, assembled into a Bundle (the columns every
    extraction shares: states, episode, frame, scene, task, group)."""

    def __init__(self, dataset):
        self.dataset = dataset
        self.has_family = False  # any episode's rsclviz metadata names its scene family
        self.cols: dict[str, list[np.ndarray]] = {k: [] for k in
                                                  ("emb", "states", "episode", "frame", "scene", "task", "group")}

    def add(self, i: int, rows: np.ndarray, ep, embeddings: np.ndarray) -> None:
        """Episode i's samples at frame `rows` (ep: its loaded Episode), embeddings [len(rows), d]."""
        meta = self.dataset.episode_meta(i)
        self.has_family |= "family" in meta or "family_name" in meta
        n = len(rows)
        c = self.cols
        c["emb"].append(np.asarray(embeddings, dtype=np.float32))
        c["states"].append(np.asarray(ep.features[STATE_KEY], dtype=np.float32)[rows])  # raw states
        c["episode"].append(np.full(n, i, dtype=np.int64))
        c["frame"].append(np.asarray(rows, dtype=np.int64))
        c["scene"].append(np.full(n, str(meta.get("family_name", meta.get("family", "unknown")))))
        c["task"].append(np.full(n, ep.task))
        c["group"].append(np.full(n, str(meta.get("task_name", ep.task))))

    def bundle(self, meta: dict) -> Bundle:
        """The Bundle of all added samples (scene labels only when the dataset's rsclviz metadata
        names the episodes' families); RsclvizError when no episode was added."""
        if not self.cols["emb"]:
            raise RsclvizError(f"{self.dataset.root}: no episodes selected")
        cat = {k: np.concatenate(v) for k, v in self.cols.items()}
        return Bundle(embeddings=cat["emb"], states=cat["states"], episode=cat["episode"],
                      frame=cat["frame"], scene=cat["scene"] if self.has_family else None, task=cat["task"],
                      group=np.unique(cat["group"], return_inverse=True)[1].astype(np.int64),
                      meta=meta)


LAYOUTS = ("batch-first", "sequence-first")


class _Captured(BaseException):  # not Exception: a model's own `except Exception` must not eat it
    """Raised by the hook of `capture(..., stop=True)` to end a forward pass once it has what it needs."""


def _batch_size(batch) -> int | None:
    """The number of samples in a batch when it can be read off: a tensor/array's first dim, or
    the first dim shared by all tensors/arrays among a dict's values; None otherwise (e.g. an
    observation dict whose action chunk is longer than its one-frame video)."""
    if isinstance(batch, (torch.Tensor, np.ndarray)):
        return int(batch.shape[0]) if batch.ndim else None
    if isinstance(batch, dict):
        dims = {int(v.shape[0]) for v in batch.values()
                if isinstance(v, (torch.Tensor, np.ndarray)) and v.ndim}
        return dims.pop() if len(dims) == 1 else None
    return None


def require_module(module, layer_name: str):
    """The submodule `layer_name` of `module`; RsclvizError naming the closest submodule names
    when there is none."""
    names = dict(module.named_modules())
    if not layer_name or layer_name not in names:
        close = difflib.get_close_matches(layer_name, [n for n in names if n], n=5, cutoff=0.4)
        hint = f"; close matches: {', '.join(close)}" if close else ""
        raise RsclvizError(f"no module named {layer_name!r} in {type(module).__name__}{hint}")
    return names[layer_name]


def capture(module, layer_name: str, batches, run=None, layout="batch-first", argument=None,
            stop: bool = False):
    """Stack what the submodule `layer_name` of `module` computes while `run(batch)` is called
    for each batch (default: `module(batch)`, or `module(**batch)` for dicts).

    - What is captured: the submodule's output (a tuple/list keeps its first tensor, a dict its
      "last_hidden_state" or first tensor), or with `argument=` one input of its forward: a
      keyword name (e.g. "global_cond") or a positional index.
    - `layout` of the captured tensor: "batch-first" [B, ...] (default), "sequence-first"
      [S, B, ...] (e.g. ACT's encoder, `nn.Transformer*` with batch_first=False; returned as
      [B, S, ...]), or a callable tensor -> [B, ...] for anything else.
    - `stop=True` ends each forward pass as soon as the layer has run (the rest of the model,
      e.g. a denoising loop, is skipped; the batch's outputs are then not computed).

    Runs in eval mode under `torch.inference_mode()`. Exactly one capture per batch is
    required: a module that never ran, ran for only some batches (a policy serving actions from
    a queue runs its model once per chunk) or ran several times per batch (a denoising loop)
    fails with what to do; so does a captured batch size that differs from the batch's.
    Returns the per-batch tensors concatenated along the batch dim (a torch.Tensor, on the CPU).
    A name that does not exist fails with the closest existing names.
    """
    target = require_module(module, layer_name)
    if not callable(layout) and layout not in LAYOUTS:
        raise RsclvizError(f"layout must be one of {LAYOUTS} or a callable, got {layout!r}")
    outputs = []

    def first_tensor(out):
        if isinstance(out, torch.Tensor):
            return out
        if isinstance(out, dict) and out:
            out = out.get("last_hidden_state", next(iter(out.values())))
            return first_tensor(out)
        if isinstance(out, (tuple, list)) and out:
            return first_tensor(out[0])
        raise RsclvizError(f"{layer_name!r} returned {type(out).__name__}, not a tensor")

    def to_batch_first(x):
        if callable(layout):
            x = layout(x)
            if not isinstance(x, torch.Tensor):
                raise RsclvizError(f"the layout callable returned {type(x).__name__}, not a tensor")
            return x
        if layout == "sequence-first":
            if x.ndim < 2:
                raise RsclvizError(f"{layer_name!r}: a sequence-first output needs >= 2 dims, "
                                   f"got shape {tuple(x.shape)}")
            return x.transpose(0, 1)
        return x

    def keep(x):
        outputs.append(to_batch_first(first_tensor(x)).detach().float().cpu())
        if stop:
            raise _Captured

    def output_hook(_mod, _inp, out):
        keep(out)

    def input_hook(_mod, args, kwargs):
        if isinstance(argument, int):
            if argument >= len(args):
                raise RsclvizError(f"{layer_name!r} was called with {len(args)} positional "
                                   f"argument(s); argument={argument} does not exist")
            keep(args[argument])
        elif argument in kwargs:
            keep(kwargs[argument])
        else:
            raise RsclvizError(f"{layer_name!r} was called without the keyword argument "
                               f"{argument!r} (got {sorted(kwargs)})")

    handle = (target.register_forward_hook(output_hook) if argument is None
              else target.register_forward_pre_hook(input_hook, with_kwargs=True))
    was_training = module.training
    module.eval()
    n_batches = 0
    try:
        with torch.inference_mode():
            for batch in batches:
                before = len(outputs)
                try:
                    if run is not None:
                        run(batch)
                    elif isinstance(batch, dict):
                        module(**batch)
                    else:
                        module(batch)
                except _Captured:
                    pass
                n_batches += 1
                _check_one_capture(layer_name, len(outputs) - before, n_batches, len(outputs),
                                   stop)
                size = _batch_size(batch)
                got = outputs[-1].shape[0] if outputs[-1].ndim else None
                if size is not None and got != size:
                    raise RsclvizError(
                        f"{layer_name!r}: captured a tensor of shape {tuple(outputs[-1].shape)} for "
                        f"a batch of {size} samples: its batch dimension is not first; pass "
                        "layout='sequence-first' (e.g. ACT's encoder) or a callable returning [B, ...]")
    finally:
        handle.remove()
        module.train(was_training)
    if not outputs:
        raise RsclvizError(f"{layer_name!r} produced no output (no batches given)")
    return torch.cat(outputs, dim=0)


def _check_one_capture(layer_name: str, got: int, n_batches: int, total: int, stop: bool) -> None:
    """One capture per batch, or an error that says why not and what to do."""
    if got == 1:
        return
    if got == 0:
        raise RsclvizError(
            f"{layer_name!r} did not run for batch {n_batches} ({total} captures so far): `run` did "
            "not run the model on it. A policy that serves actions from a queue (LeRobot's "
            "select_action runs the model once per action chunk) must be run once per sample, e.g. "
            "run=lambda b: policy.predict_action_chunk(b); or the layer is not on the inference path")
    raise RsclvizError(
        f"{layer_name!r} ran {got} times for batch {n_batches}: the model calls it several times "
        "per forward pass (e.g. a denoising loop); pass stop=True to keep the first call and "
        "skip the rest of the forward pass" + ("" if not stop else " (stop was set: is `run` "
                                                "swallowing exceptions?)"))


def _pool(x, pool: str, w=None):
    """[B, N, d] -> [B, d'] by mean over tokens, flattening, or the summary token w [B, d]."""
    if x.ndim == 2:
        return x
    if pool == "mean":
        return x.mean(dim=1)
    if pool == "flatten":
        return x.reshape(x.shape[0], -1)
    if w is None:
        raise RsclvizError("`pool='summary'` applies to `layer='adapter'` (the summary token)")
    return w


def checkpoint_bundle(run, dataset, layer: str = "adapter", pool: str = "mean", stride: int = 16,
                      episodes: Iterable[int] | None = None, batch_size: int = 64,
                      progress: bool = False, backbone=None) -> Bundle:
    """Embeddings of a trained rsclviz policy (a run dir or checkpoint dir) on `dataset` frames.

    Returns a bundle with embeddings [N, d] (see module doc for layer/pool), states, episode,
    frame, scene, task, group and provenance (checkpoint hash, layer, pooling, dataset, stride).
    """
    if layer not in LAYERS:
        raise RsclvizError(f"layer must be one of {LAYERS}, got {layer!r}")
    if pool not in POOLS:
        raise RsclvizError(f"pool must be one of {POOLS}, got {pool!r}")
    if pool == "summary" and layer != "adapter":
        raise RsclvizError("`pool='summary'` applies to `layer='adapter'` (the summary token)")
    if stride < 1:
        raise RsclvizError(f"stride must be >= 1, got {stride}")
    policy = load_policy(run, backbone=backbone)
    cams = list(policy.backbone.cameras)
    missing = [c for c in cams if c not in dataset.cameras]
    if missing:
        raise RsclvizError(f"{dataset.root}: lacks the camera(s) {missing} the policy was trained on")
    acc = SampleRows(dataset)
    policy.vla.eval()
    with torch.inference_mode():
        for i, rows, ep in strided_episodes(dataset, stride, episodes, f"extract {layer}", progress,
                                            images=True, cameras=cams):
            chunks = []
            for s0 in range(0, len(rows), batch_size):
                r = rows[s0:s0 + batch_size]
                images = np.stack([ep.images[c][s0:s0 + batch_size] for c in cams], axis=1)  # [B, V, H, W, 3]
                tokens = policy.encode(images, [ep.task] * len(r))
                if layer == "backbone":
                    chunks.append(_pool(tokens, pool))
                    continue
                e = policy.embed(tokens)
                x = {"adapter": e["h"], "summary": e["w"], "projector": e["z"]}[layer]
                chunks.append(_pool(x, pool, e["w"]))
            acc.add(i, rows, ep, torch.cat(chunks).float().numpy())
    run_dir = Path(run)
    weights = run_dir / "model.safetensors" if run_dir.is_dir() else run_dir
    digest = file_sha256(weights)[:16] if weights.is_file() else None
    cfg = policy.config
    name = f"{run_dir.name}: {layer}" if layer != "adapter" else run_dir.name
    # the training settings a reader of the bundle needs to tell models apart: the objective and
    # what the decoder read beside the state (extraction itself uses none of them; the training
    # that produced the weights did)
    return acc.bundle({"name": name, "source": "checkpoint", "checkpoint": os.path.abspath(run),
                       "checkpoint_sha256": digest, "layer": layer, "pooling": pool,
                       "rscl": bool(cfg.rscl), "rscl_reduction": cfg.rscl_reduction,
                       "oracle_objects": bool(cfg.oracle_objects),
                       "perceived_objects": bool(cfg.perceived_objects),
                       "perceived_own_task": bool(cfg.perceived_own_task),
                       "perceived_wrist": bool(cfg.perceived_wrist),
                       "perceived_training": cfg.perceived_training,
                       "dataset": os.path.abspath(dataset.root), "stride": stride})


# frames per forward pass: 4096 keeps a batch of 224 x 224 x 3 views under ~2 GB of uint8
MAX_BATCH = 4096


def extract_checkpoint(path, dataset, layer: str | None = None, layout: str | None = None,
                       pool: str = "mean", stride: int = 16, episodes=None,
                       batch_size: int | None = None, progress: bool = False) -> Bundle:
    """The conditioning-embedding bundle of any supported checkpoint on `dataset`.

    rsclviz checkpoints: `checkpoint_bundle` (layer one of LAYERS, default adapter); LeRobot
    policies: `rsclviz.lerobot_policy.lerobot_bundle` (layer a module name, default per policy
    type; `layout` only applies there)."""
    if batch_size is not None:
        check_int("batch_size", batch_size, 1, MAX_BATCH)
    check_int("stride", stride, 1)
    kind = checkpoint_kind(path)
    if kind == "lerobot":
        return lerobot_bundle(path, dataset, layer=layer, layout=layout, pool=pool, stride=stride,
                              episodes=episodes, batch_size=batch_size or 32, progress=progress)
    if kind != "rsclviz":
        raise RsclvizError(f"{path}: not a checkpoint directory")
    if layout is not None:
        raise RsclvizError("layout applies to LeRobot checkpoints (rsclviz layers are batch-first)")
    return checkpoint_bundle(path, dataset, layer=layer or "adapter", pool=pool, stride=stride,
                             episodes=episodes, batch_size=batch_size or 64, progress=progress)
