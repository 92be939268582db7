"""Pre-training the frozen backbone without robot states or actions: two objectives.

- `simclr`: contrastive on single camera frames of the dataset (random resized crop, flip, colour
  jitter, grayscale; NT-Xent). Its augmentations make the features invariant to exactly the
  colour and position of the task objects (measured: a ridge probe of the reach target from
  its tokens does no better than the mean position). `positives="episode"` pairs two frames of
  one episode and camera (colour-jittered only) instead of two augmentations of one frame, as
  time-contrastive video pre-training does: what changes within an episode (the arm's pose,
  hence the task phase) is what the features learn to ignore, while the scene stays.
- `grounding`: the way VLMs learn where things are: separately rendered, annotated frames
  (`rsclviz.sim.annotated`: fresh scenes in the dataset's cameras, tasks and scene families, the
  arm in expert-rollout poses; layouts and variants no dataset uses) and a linear head on the flattened image tokens that
  regresses each task object's world position (masked MSE). Linear, so that the positions are
  linear in the frozen tokens, as a probe or the adapter reads them. The head is saved next to
  the backbone (`grounding_head.safetensors`) so the tokens' object read-out can be checked.
  Optional colour-only augmentation (`jitter`, `photometric_jitter`): pixels stay in place, so
  the position labels stay true.

    summary = pretrain_backbone("data/quick", "backbones/quick", objective="grounding")
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from safetensors.torch import load_file, save_file

from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path, check_output_dir, removed_on_failure, write_json, write_text
from rsclviz.model.backbone import (META, N_OBJECTS, Backbone, BackboneConfig, preprocess, save_backbone,
                                    sinusoid, spatial_soft_argmax)
from rsclviz.model.wrist import WristReadout, unproject
from rsclviz.progress import make_progress
from rsclviz.train.wrist_head import WRIST_HEAD, fit_wrist_head, in_view, save_wrist_head
from rsclviz.validate import MAX_THREADS, MAX_WORKERS, check_int

# rsclviz.sim (mujoco, the EGL setup) is imported inside the grounding functions: SimCLR
# pre-training, and every import of this module, need no renderer.

OBJECTIVES = ("simclr", "grounding")
HEAD = "grounding_head.safetensors"
LABEL_SCALE = 0.1   # m: positions are regressed as (y - mean) / LABEL_SCALE
VAL_FRACTION = 0.1  # of the scenes, held out to report the head's error


def pretrain_backbone(data: str | os.PathLike, out: str | os.PathLike, size: str = "small",
                      steps: int | None = None, batch_size: int | None = None, seed: int = 0,
                      frame_stride: int = 1, progress: bool = True, threads: int = 1,
                      max_frame_bytes: int = 2 << 30, objective: str = "simclr",
                      scenes: int | None = None, workers: int = 2, coords: bool = False,
                      jitter: float = 0.0, positives: str | None = None, detect: float = 0.0,
                      keypoints: int = 0, locate: float = 0.0, fuse: bool = False,
                      image_size: int | None = None, own_arm: float = 0.0, own_noise: float = 0.0) -> dict[str, Any]:
    """Pre-train a backbone for the dataset's cameras and save it to `out`; returns a summary.

    simclr: on the dataset's frames, held in memory as uint8: every `frame_stride`-th frame of
    every camera, the stride raised (and reported) until they fit in `max_frame_bytes`.
    grounding: on annotated frames of `scenes` fresh scenes (default: the size's
    preset) in the dataset's scene families and tasks, rendered with `workers` processes at the
    dataset's resolution; the dataset's own frames are not used.
    `threads`: torch threads (1: steadier than 2 on a shared 2-core machine); `coords`: the
    CoordConv input (see `BackboneConfig.coords`); `jitter`: grounding's colour-only augmentation
    strength (`photometric_jitter`); `positives`: SimCLR's pairs, "frame" or "episode" (default:
    the config's, see `BackboneConfig.positives`); `detect`: grounding's per-view detection
    weight (`BackboneConfig.detect`); `keypoints`: soft-argmax keypoints per view, one more
    token (`BackboneConfig.keypoints`); `locate`: grounding's keypoint localisation weight
    (`BackboneConfig.locate`); `fuse`: one more token from every view's keypoints
    (`BackboneConfig.fuse`); `image_size`: the square size frames are resized to (default: the
    size's preset, 64 for small; the keypoint maps are half of it); `own_arm`: grounding's fraction
    of annotated scenes drawn with the arm of an expert rollout in their own layout
    (`BackboneConfig.own_arm`); `own_noise`: half of those frames with the arm's joints moved
    (`BackboneConfig.own_noise`)."""

    if objective not in OBJECTIVES:
        raise RsclvizError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    kw: dict[str, Any] = {"seed": seed, "objective": objective, "coords": coords, "jitter": jitter,
                          "detect": detect, "keypoints": keypoints, "locate": locate, "fuse": fuse, "own_arm": own_arm,
                          "own_noise": own_noise}
    if steps is not None:
        kw["steps"] = steps
    if batch_size is not None:
        kw["batch_size"] = batch_size
    if scenes is not None:
        kw["scenes"] = scenes
    if positives is not None:
        kw["positives"] = positives
    if image_size is not None:
        kw["image_size"] = image_size
    cfg = BackboneConfig.for_size(size, **kw)      # validated before any work
    check_int("threads", threads, 1, MAX_THREADS)
    check_int("workers", workers, 1, MAX_WORKERS)
    check_int("frame_stride", frame_stride, 1)
    check_output_dir(out)
    if (Path(out) / META).exists():
        raise RsclvizError(f"{out}: a backbone already exists there")
    ds = open_dataset(data)
    if not ds.cameras:
        raise RsclvizError(f"{ds.root}: no camera features to pre-train a backbone on")
    cfg.cameras = list(ds.cameras)
    torch.manual_seed(seed)
    torch.set_flush_denormal(True)   # see rsclviz.train.trainer.train; reset below
    n_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        stride = _fit_stride(ds, cfg.cameras, frame_stride, max_frame_bytes) if objective == "simclr" else 1
        with removed_on_failure(out):   # a failure leaves no backbone-looking directory behind
            if objective == "simclr":
                return _pretrain_simclr(ds, cfg, out, seed, stride, progress)
            return _pretrain_grounding(ds, cfg, out, seed, progress, workers)
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(n_threads)


# ------------------------------------------------------------------------------------------------
# SimCLR

def simclr_augment(images: torch.Tensor, out_size: int, g: torch.Generator) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> one random view float32 [B, 3, out, out] in [-1, 1]."""
    x = images.permute(0, 3, 1, 2).float().div_(255.0)
    b = x.shape[0]
    u = lambda *s: torch.rand(*s, generator=g)  # noqa: E731
    area = 0.3 + 0.7 * u(b)
    logr = (u(b) * 2 - 1) * math.log(4 / 3)
    w = torch.sqrt(area * torch.exp(logr)).clamp(max=1.0)
    h = torch.sqrt(area / torch.exp(logr)).clamp(max=1.0)
    cx = (u(b) * 2 - 1) * (1 - w)
    cy = (u(b) * 2 - 1) * (1 - h)
    flip = torch.where(u(b) < 0.5, -1.0, 1.0)
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 0, 2] = w * flip, cx
    theta[:, 1, 1], theta[:, 1, 2] = h, cy
    grid = F.affine_grid(theta, [b, 3, out_size, out_size], align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    jitter = (u(b) < 0.8).float()[:, None, None, None]
    bright = 1 + (u(b) * 0.8 - 0.4)[:, None, None, None] * jitter
    contrast = 1 + (u(b) * 0.8 - 0.4)[:, None, None, None] * jitter
    sat = 1 + (u(b) * 0.8 - 0.4)[:, None, None, None] * jitter
    x = x * bright
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * contrast + mean
    gray = (0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])
    x = (x - gray) * sat + gray
    to_gray = (u(b) < 0.2).float()[:, None, None, None]
    x = x * (1 - to_gray) + gray * to_gray
    return x.clamp(0, 1).mul(2).sub(1)


EPISODE_JITTER = 1.0   # colour-only jitter strength of episode positives (see episode_view)


def episode_view(images: torch.Tensor, out_size: int, g: torch.Generator) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> float32 [B, 3, out, out] in [-1, 1]: the view of an episode positive,
    colour-only jitter (`photometric_jitter`, pixels stay in place). The pair's other frame is
    the augmentation; crops and flips on top (SimCLR's) gave task progress 7.2 / 9.4% on the
    quick dataset's backbone row against 7.1 / 6.0% without them (seeds 0 / 1)."""
    return photometric_jitter(preprocess(images, out_size)[:, None], EPISODE_JITTER, g)[:, 0]


def nt_xent(z1: torch.Tensor, z2: torch.Tensor, temperature: float) -> torch.Tensor:
    """SimCLR loss for paired views z1, z2 [B, p]."""
    z = F.normalize(torch.cat([z1, z2]), dim=1)
    b = z1.shape[0]
    logits = z @ z.T / temperature
    logits = logits.masked_fill(torch.eye(2 * b, dtype=torch.bool), float("-inf"))
    target = torch.cat([torch.arange(b, 2 * b), torch.arange(0, b)])
    return F.cross_entropy(logits, target)


def _load_frames(ds, cameras: list[str], stride: int) -> torch.Tensor:
    """Every `stride`-th frame of every camera, uint8 [M, H, W, 3], decoded episode by episode
    into one preallocated array (concatenating per-episode arrays peaked at twice the frames'
    size: 4.0 GB for 1.8 GB of frames on the paper preset; now 2.5 GB in all)."""
    counts = [len(range(0, ds.episode_length(i), stride)) * len(cameras) for i in ds.episode_indices]
    out: np.ndarray | None = None
    at = 0
    for i, n in zip(ds.episode_indices, counts):
        ep = ds.load_episode(i, images=True, cameras=cameras)
        for c in cameras:
            f = ep.images[c][::stride]
            if out is None:
                out = np.empty((sum(counts), *f.shape[1:]), np.uint8)
            if f.shape[1:] != out.shape[1:]:
                raise RsclvizError(f"{ds.root}: camera {c!r} frames are {f.shape[1:3]}, other frames "
                                   f"{out.shape[1:3]}; pre-training needs one resolution")
            out[at:at + len(f)] = f
            at += len(f)
    if out is None or at != len(out):
        raise RsclvizError(f"{ds.root}: episode lengths disagree with the decoded frames")
    return torch.from_numpy(out)


def _frame_groups(ds, cameras: list[str], stride: int) -> torch.Tensor:
    """(start, count) [G, 2] of each (episode, camera) run of `_load_frames`' rows, in its order."""
    runs, at = [], 0
    for i in ds.episode_indices:
        n = len(range(0, ds.episode_length(i), stride))
        for _ in cameras:
            runs.append((at, n))
            at += n
    return torch.tensor(runs, dtype=torch.int64).reshape(-1, 2)


def episode_partners(idx: torch.Tensor, runs: torch.Tensor, run_of: torch.Tensor,
                     g: torch.Generator) -> torch.Tensor:
    """Rows idx [B] -> for each, a uniformly drawn row of its own (episode, camera) run (itself
    possible). runs [G, 2] = (start, count) from `_frame_groups`; run_of [M] = each row's run."""
    start, count = runs[run_of[idx]].unbind(1)
    return start + (torch.rand(len(idx), generator=g) * count).long().clamp(max=count - 1)


def _fit_stride(ds, cameras: list[str], stride: int, max_bytes: int) -> int:
    """The smallest stride >= `stride` whose frames fit in `max_bytes`."""
    if stride < 1:
        raise RsclvizError(f"frame stride must be >= 1, got {stride}")
    px = sum(int(np.prod(ds.camera_resolution(c))) * 3 for c in cameras)  # bytes per time step
    lengths = [ds.episode_length(i) for i in ds.episode_indices]
    if not lengths:
        raise RsclvizError(f"{ds.root}: no episodes to pre-train on")
    size = lambda s: sum(len(range(0, n, s)) for n in lengths) * px  # noqa: E731
    while stride < max(lengths) and size(stride) > max_bytes:
        stride += 1
    if size(stride) > max_bytes:
        raise RsclvizError(f"{ds.root}: even one frame per episode ({size(stride) / 2**30:.1f} GiB) exceeds "
                           f"the {max_bytes / 2**30:.1f} GiB frame budget")
    return stride


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _schedule(step: int, cfg: BackboneConfig) -> float:
    """Linear warmup over the first 5% of steps, then cosine."""
    warm = max(1, cfg.steps // 20)
    return cfg.lr * min(1.0, step / warm) * 0.5 * (1 + math.cos(math.pi * (step - 1) / cfg.steps))


def _optimize(params: list[nn.Parameter], cfg: BackboneConfig, loss_fn, label: str,
              progress: bool) -> tuple[list[dict[str, Any]], float]:
    """`cfg.steps` AdamW steps (weight decay 1e-4, `_schedule`) on `loss_fn()`; returns the
    per-step log and the seconds it took."""
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=1e-4)
    t0 = time.perf_counter()
    log: list[dict[str, Any]] = []
    with make_progress(transient=False) if progress else _Null() as bar:
        task = bar.add_task(label, total=cfg.steps, info="") if progress else None
        for step in range(1, cfg.steps + 1):
            lr = _schedule(step, cfg)
            for grp in opt.param_groups:
                grp["lr"] = lr
            loss = loss_fn()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            log.append({"step": step, "loss": float(loss.detach()), "lr": lr,
                        "time_s": round(time.perf_counter() - t0, 3)})
            if progress:
                bar.update(task, advance=1, info=f"loss {float(loss.detach()):.4f}")
    return log, time.perf_counter() - t0


def _pretrain_simclr(ds, cfg: BackboneConfig, out, seed: int, frame_stride: int, progress: bool) -> dict[str, Any]:
    model = Backbone(cfg)
    head = nn.Sequential(nn.Linear(cfg.d, cfg.d), nn.GELU(), nn.Linear(cfg.d, cfg.proj_dim))
    params = list(model.encoder.parameters()) + list(head.parameters())
    frames = _load_frames(ds, cfg.cameras, frame_stride)
    runs = _frame_groups(ds, cfg.cameras, frame_stride)
    run_of = torch.repeat_interleave(torch.arange(len(runs)), runs[:, 1])     # [M] row -> its run
    g = torch.Generator().manual_seed(seed)

    def loss_fn() -> torch.Tensor:
        idx = torch.randint(0, frames.shape[0], (cfg.batch_size,), generator=g)
        if cfg.positives == "episode":
            other = episode_partners(idx, runs, run_of, g)
            v1, v2 = (episode_view(frames[i], cfg.image_size, g) for i in (idx, other))
        else:
            imgs = frames[idx]
            v1 = simclr_augment(imgs, cfg.image_size, g)
            v2 = simclr_augment(imgs, cfg.image_size, g)
        p = head(model.encoder(torch.cat([v1, v2])).mean(dim=1))
        return nt_xent(p[: cfg.batch_size], p[cfg.batch_size:], cfg.temperature)

    log, elapsed = _optimize(params, cfg, loss_fn, "pretrain-backbone (SimCLR)", progress)
    return _finish(model, out, log, elapsed, ds, {"frames": int(frames.shape[0]), "frame_stride": frame_stride,
                                                  "positives": cfg.positives})


def _finish(model: Backbone, out, log: list[dict[str, Any]], elapsed: float, ds, extra: dict[str, Any]) -> dict[str, Any]:
    out = Path(out)
    save_backbone(model, out)
    write_text(out / "pretrain_metrics.jsonl", "".join(json.dumps(r) + "\n" for r in log))
    cfg = model.cfg
    summary = {"objective": cfg.objective, "steps": cfg.steps, "batch_size": cfg.batch_size,
               "time_s": round(elapsed, 1), "first_loss": log[0]["loss"],
               "final_loss": float(np.mean([r["loss"] for r in log[-10:]])),
               "params": sum(p.numel() for p in model.encoder.parameters()), **extra,
               "dataset": os.fspath(ds.root)}
    write_json(out / "pretrain_summary.json", summary)
    return summary


# ------------------------------------------------------------------------------------------------
# grounding

def grounding_head(cfg: BackboneConfig, n_views: int) -> nn.Linear:
    """The read-out: flattened image tokens [B, (V * tokens_per_view (+1 fused)) * d] -> object
    positions [B, LABEL_DIM]."""
    from rsclviz.sim.annotated import LABEL_DIM

    return nn.Linear((n_views * cfg.tokens_per_view() + int(cfg.fuse)) * cfg.d, LABEL_DIM)


def cell_targets(pixels: torch.Tensor, grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Where objects appear, as distributions over a view's grid cells.

    pixels [..., 3] (u, v, depth; `SceneView.project`) -> (target [..., grid^2], visible [...]):
    bilinear weights on the (up to) four cells whose centres surround (u, v), in the tokens' order
    (row v, then column u), so the target's mean cell centre is (u, v) itself (clamped at the
    border half-cells); visible: in front of the camera and inside the image."""
    u, v, depth = pixels.unbind(-1)
    visible = (depth > 0) & (u >= 0) & (u < 1) & (v >= 0) & (v < 1)

    def axis(c: torch.Tensor) -> torch.Tensor:          # [...] -> [..., grid] weights
        x = (c.clamp(0, 1) * grid - 0.5).clamp(0, grid - 1)
        i0 = x.floor().clamp(max=grid - 2) if grid > 1 else torch.zeros_like(x)
        frac = (x - i0).unsqueeze(-1)
        cells = torch.arange(grid, dtype=c.dtype)
        w = (1 - frac) * (cells == i0.unsqueeze(-1)) + frac * (cells == i0.unsqueeze(-1) + 1)
        return w if grid > 1 else torch.ones_like(w)

    target = (axis(v).unsqueeze(-1) * axis(u).unsqueeze(-2)).flatten(-2)
    return target, visible


def detection_loss(logits: torch.Tensor, target: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of per-cell object scores against `cell_targets`, over the visible (frame,
    view, object) triples. logits [B, V, G, O] (G cells, O objects), target [B, V, O, G], visible
    [B, V, O] bool; 0 when nothing is visible."""
    logp = logits.transpose(-1, -2).log_softmax(-1)              # [B, V, O, G]
    ce = -(target * logp).sum(-1)
    n = visible.sum()
    return (ce * visible).sum() / n.clamp(min=1)


def cell_tokens(tok: torch.Tensor, v: int, cfg: BackboneConfig) -> torch.Tensor:
    """Image tokens [B, N_img, d] (each view's, then a fused token) -> the views' cell tokens
    [B, V, grid^2, d] (without keypoint or fused tokens)."""
    per_view = tok[:, :v * cfg.tokens_per_view()].reshape(len(tok), v, cfg.tokens_per_view(), -1)
    return per_view[:, :, :cfg.grid ** 2]


def keypoint_maps(logits: torch.Tensor, b: int, v: int) -> torch.Tensor:
    """The first N_OBJECTS keypoints' score maps [B * V, K, h, w] -> [B, V, h * w, N_OBJECTS]
    (`detection_loss`'s layout: cells in row-major order, as `cell_targets` on an h x h grid)."""
    return logits[:, :N_OBJECTS].flatten(2).transpose(1, 2).reshape(b, v, -1, N_OBJECTS)


def photometric_jitter(x: torch.Tensor, strength: float, g: torch.Generator) -> torch.Tensor:
    """Colour-only augmentation of views [B, V, 3, S, S] in [-1, 1] (every pixel stays where it
    is, so object positions keep their labels): per view a brightness offset and contrast
    (+-0.2 strength), a gain per channel (+-0.1 strength), pixel noise (0.03 strength)."""
    if strength <= 0:
        return x
    u = lambda *s: torch.rand(*s, generator=g) * 2 - 1  # noqa: E731
    b, v = x.shape[:2]
    bright = 0.2 * strength * u(b, v, 1, 1, 1)
    contrast = 1 + 0.2 * strength * u(b, v, 1, 1, 1)
    gain = 1 + 0.1 * strength * u(b, v, 3, 1, 1)
    mean = x.mean(dim=(2, 3, 4), keepdim=True)
    y = ((x - mean) * contrast + mean) * gain + bright
    y = y + 0.03 * strength * torch.randn(y.shape, generator=g)
    return y.clamp(-1, 1)


def image_features(model: Backbone, x: torch.Tensor) -> torch.Tensor:
    """Preprocessed views [B, V, 3, S, S] -> flattened image tokens [B, N_img * d] (no text, no
    position code: what the head reads)."""
    return model.image_tokens(x)[0].flatten(1)


def _dataset_scenes(ds) -> tuple[list[str], list[int]]:
    """The tasks (that have annotated objects) and scene families of a generated dataset."""
    from rsclviz.sim.annotated import TASKS
    from rsclviz.sim.scenes import N_FAMILIES

    metas = [ds.episode_meta(i) for i in ds.episode_indices]
    tasks = sorted({m.get("task_name") for m in metas} & set(TASKS))
    fams = sorted({int(m["family"]) for m in metas if isinstance(m.get("family"), int)})
    if not tasks:
        raise RsclvizError(f"{ds.root}: objective 'grounding' renders rsclviz scenes and needs an "
                           f"rsclviz-generated dataset (tasks {', '.join(TASKS)}); use objective 'simclr'")
    return tasks, fams or list(range(N_FAMILIES))


def _pretrain_grounding(ds, cfg: BackboneConfig, out, seed: int, progress: bool, workers: int) -> dict[str, Any]:
    from rsclviz.sim.annotated import annotated_frames, label_slices

    tasks, fams = _dataset_scenes(ds)
    res = {tuple(ds.camera_resolution(c)) for c in cfg.cameras}
    if len(res) != 1 or len(set(next(iter(res)))) != 1:
        raise RsclvizError(f"{ds.root}: grounding renders square views of one resolution; cameras have {sorted(res)}")
    t_render = time.perf_counter()
    fr = annotated_frames(cfg.scenes, cameras=cfg.cameras, image_size=int(next(iter(res))[0]),
                          tasks=tasks, families=fams, seed=seed, workers=workers, own_arm=cfg.own_arm,
                          own_noise=cfg.own_noise)
    t_render = time.perf_counter() - t_render
    n, v = fr.images.shape[:2]
    # views resized once and kept as uint8 at the backbone's resolution (a quarter of float16's bytes)
    x = torch.cat([((preprocess(torch.from_numpy(fr.images[i:i + 256].reshape(-1, *fr.images.shape[2:])),
                                cfg.image_size) + 1) * 127.5).round().to(torch.uint8)
                   for i in range(0, n, 256)]).reshape(n, v, 3, cfg.image_size, cfg.image_size)
    val = fr.episode >= round(cfg.scenes * (1 - VAL_FRACTION))
    if val.all() or not val.any():
        val = np.zeros(n, bool)
    tr = np.flatnonzero(~val)
    y, m = torch.from_numpy(fr.labels), torch.from_numpy(fr.mask)
    mu = (y[tr] * m[tr]).sum(0) / m[tr].sum(0).clamp(min=1)
    target = (y - mu) / LABEL_SCALE * m

    model = Backbone(cfg)
    head = grounding_head(cfg, v)
    g = np.random.default_rng(seed)
    as_input = lambda idx: x[idx].float().div_(127.5).sub_(1.0)  # noqa: E731

    gj = torch.Generator().manual_seed(seed + 0x717)

    # the detection term: one score per image token and object (a linear layer shared by every
    # cell and view), trained towards where the object is in that view
    pixels = torch.from_numpy(fr.pixels).double()
    cells, seen = cell_targets(pixels, cfg.grid)
    cells = cells.float()
    seen &= torch.from_numpy(fr.mask[:, [sl.start for sl in label_slices().values()]] > 0)[:, None, :]
    scorer = nn.Linear(cfg.d, cells.shape[2]) if cfg.detect > 0 else None
    fused_head = nn.Linear(cfg.d, target.shape[1]) if cfg.fuse else None

    def loss_fn() -> torch.Tensor:
        idx = g.choice(tr, cfg.batch_size)
        tok, kp_logits = model.image_tokens(photometric_jitter(as_input(idx), cfg.jitter, gj))
        p = head(tok.flatten(1))                                                     # tok [B, N_img, d]
        loss = ((p - target[idx]) ** 2 * m[idx]).sum() / m[idx].sum()
        if fused_head is not None:   # the fused token alone must say where the objects are
            pf = fused_head(tok[:, -1])
            loss = loss + ((pf - target[idx]) ** 2 * m[idx]).sum() / m[idx].sum()
        if scorer is not None:   # the cell tokens (a keypoint token, last, has no cell)
            logits = scorer(cell_tokens(tok, v, cfg))                                  # [B, V, G, O]
            loss = loss + cfg.detect * detection_loss(logits, cells[idx], seen[idx])
        if cfg.locate > 0:       # keypoint k's map against where object k is, on the map's own grid
            maps = keypoint_maps(kp_logits, len(idx), v)                                # [B, V, G', O]
            fine, _ = cell_targets(pixels[idx], kp_logits.shape[-1])
            loss = loss + cfg.locate * detection_loss(maps, fine.float(), seen[idx])
        return loss

    # the encoder and the fusion MLP (the frozen word embedding has no gradient), the heads
    params = [q for q in model.parameters() if q.requires_grad] + list(head.parameters())
    for extra in (scorer, fused_head):
        if extra is not None:
            params += list(extra.parameters())
    log, elapsed = _optimize(params, cfg, loss_fn, "pretrain-backbone (grounding)", progress)
    errors, detection, keypoint_px = {}, {}, {}
    if val.any():  # the head on held-out scenes: RMSE per object (cm), and predicting the mean
        vi = np.flatnonzero(val)
        model.eval()
        with torch.no_grad():
            # one pass: each chunk's tokens and, located, its first N_OBJECTS keypoints (the maps
            # themselves are not kept: [n * V, K, h, w] would be large)
            enc = [(t, spatial_soft_argmax(lg[:, :N_OBJECTS]) if cfg.locate > 0 else None)
                   for t, lg in (model.image_tokens(as_input(vi[s:s + 256])) for s in range(0, len(vi), 256))]
            toks = torch.cat([t for t, _ in enc])                                        # [n, N_img, d]
            pv = head(toks.flatten(1))
            pf = fused_head(toks[:, -1]) * LABEL_SCALE + mu if fused_head is not None else None
            if cfg.locate > 0:       # the supervised keypoints' soft-argmax vs (u, v), in pixels
                kp = torch.cat([k for _, k in enc]).reshape(len(vi), v, N_OBJECTS, 2)
                err = ((kp + 1) / 2 - torch.from_numpy(fr.pixels[vi][..., :2])).norm(dim=-1) * cfg.image_size
                ok = seen[vi]
                keypoint_px = {name: round(float(err[..., k][ok[..., k]].mean()), 2)
                               for k, name in enumerate(label_slices()) if ok[..., k].any()}
            if scorer is not None:   # detection: mean cell centre under the scores vs (u, v), in pixels
                centre = (torch.arange(cfg.grid, dtype=torch.float32) + 0.5) / cfg.grid
                cu, cv = centre.repeat(cfg.grid), centre.repeat_interleave(cfg.grid)   # token order
                prob = scorer(cell_tokens(toks, v, cfg)).transpose(-1, -2).softmax(-1)     # [n, V, O, G]
                guess = torch.stack([prob @ cu, prob @ cv], -1)
                truth = torch.from_numpy(fr.pixels[vi][..., :2])
                err = (guess - truth).norm(dim=-1) * cfg.image_size
                ok = seen[vi]
                detection = {name: round(float(err[..., k][ok[..., k]].mean()), 2)
                             for k, name in enumerate(label_slices()) if ok[..., k].any()}
        model.train()
        pv = pv * LABEL_SCALE + mu
        for name, sl in label_slices().items():
            rows = m[vi, sl.start] > 0
            if rows.any():
                yy = y[vi][rows][:, sl]
                rms = lambda e: round(100 * float(e.pow(2).sum(1).mean().sqrt()), 2)  # noqa: E731
                errors[name] = {"head_cm": rms(pv[rows][:, sl] - yy), "mean_cm": rms(yy - mu[sl]),
                                **({"fused_cm": rms(pf[rows][:, sl] - yy)} if pf is not None else {})}
    wrist, wrist_report = _fit_wrist(model, as_input, fr, tr, np.flatnonzero(val), cfg)
    summary = _finish(model, out, log, elapsed, ds,
                      {"scenes": cfg.scenes, "frames": int(n), "tasks": tasks, "families": fams, **wrist_report,
                       "render_s": round(t_render, 1), "heldout_scenes": int(len(np.unique(fr.episode[val]))),
                       "heldout_error": errors, **({"heldout_detection_px": detection} if detection else {}),
                       **({"heldout_keypoint_px": keypoint_px} if keypoint_px else {})})
    save_head(head, mu, Path(out) / HEAD, backbone_sha256=model.fingerprint)
    if wrist is not None:
        save_wrist_head(wrist, Path(out) / WRIST_HEAD, backbone_sha256=model.fingerprint)
    return summary


def _fit_wrist(model: Backbone, as_input, fr, tr: np.ndarray, vi: np.ndarray,
               cfg: BackboneConfig) -> tuple[dict[str, torch.Tensor] | None, dict[str, Any]]:
    """With located keypoints and a wrist camera: the wrist head (`rsclviz.train.wrist_head`) fitted
    on the training scenes' frames, and its held-out report (camera-frame RMSE in cm per object
    where the object is in view; visibility accuracy). (None, {}) without located keypoints or a
    wrist camera; (None, {"wrist_head": why not}) when too few frames show an object in and out of view."""
    from rsclviz.sim.annotated import label_slices
    from rsclviz.sim.arm import wrist_camera_mount

    if cfg.locate <= 0 or "wrist" not in cfg.cameras:
        return None, {}
    w, k = cfg.cameras.index("wrist"), cfg.tokens_per_view()
    n = len(fr.images)
    model.eval()
    with torch.no_grad():   # the wrist view's tokens, no position code: [n, k * d]
        feats = torch.cat([model.image_tokens(as_input(np.arange(s, min(s + 256, n))))[0][:, w * k:(w + 1) * k].flatten(1)
                           for s in range(0, n, 256)]).numpy()
    model.train()
    pixels = fr.pixels[:, w, :N_OBJECTS].astype(np.float64)
    present = fr.mask[:, [sl.start for sl in label_slices().values()]] > 0
    rot, offset, tan_half = wrist_camera_mount()
    try:
        head = fit_wrist_head(feats[tr], pixels[tr], present[tr], rot, offset, tan_half)
    except RsclvizError as e:   # a small pre-training (tests, `tiny`) may not show every object both ways
        return None, {"wrist_head": f"not fitted ({e})"}
    report: dict[str, Any] = {}
    if len(vi):
        wr = WristReadout.from_head(head, model.encoder.kp_token.weight.detach(), model.encoder.kp_token.bias.detach(),
                                    (0, k), k, cfg.d)
        with torch.no_grad():
            tok = torch.from_numpy(feats[vi]).reshape(len(vi), k, cfg.d) + sinusoid(k, cfg.d)
            p_cam, seen = wr.camera_points(tok)
        truth = unproject(torch.from_numpy(pixels[vi]), torch.from_numpy(pixels[vi][..., 2]), tan_half)
        vis = torch.from_numpy(in_view(pixels[vi]) & present[vi])
        for j, name in enumerate(label_slices()):
            if vis[:, j].any():
                e = (p_cam[:, j].double() - truth[:, j])[vis[:, j]]
                report[name] = {"wrist_cm": round(100 * float(e.pow(2).sum(1).mean().sqrt()), 2),
                                "seen_accuracy": round(float(((seen[:, j] > 0.5) == vis[:, j])[torch.from_numpy(present[vi, j])].float().mean()), 3)}
    return head, {"heldout_wrist": report}


def save_head(head: nn.Linear, mu: torch.Tensor, path: Path, backbone_sha256: str = "") -> None:
    """The head's tensors, and the sha256 of the backbone weights it reads (`head_backbone`)."""
    state = {"weight": head.weight.detach().contiguous(), "bias": head.bias.detach().contiguous(),
             "mean": mu.float().contiguous(), "scale": torch.tensor([LABEL_SCALE])}
    with atomic_path(path, suffix=".safetensors") as tmp:
        save_file(state, str(tmp), metadata={"format": "rsclviz-grounding-head", "backbone_sha256": backbone_sha256})


def head_backbone(path: str | os.PathLike) -> str:
    """The sha256 of the backbone weights a saved head was trained on ("" if not recorded)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return (f.metadata() or {}).get("backbone_sha256", "")


def load_head(path: str | os.PathLike) -> tuple[nn.Linear, torch.Tensor, float]:
    """(head, label mean [LABEL_DIM], scale): positions = head(image tokens) * scale + mean."""
    st = load_file(str(path))
    head = nn.Linear(st["weight"].shape[1], st["weight"].shape[0])
    head.load_state_dict({"weight": st["weight"], "bias": st["bias"]})
    return head.eval(), st["mean"], float(st["scale"][0])
