"""The frozen "VLM": a compact vision-language encoder pre-trained without robot signals.

It plays the paper's pre-trained VLM, whose embeddings are dominated by visual appearance:
- image tokens: a small CNN maps each camera view (resized to `image_size`) to a `grid x grid`
  map of `d`-dim tokens (16 tokens per view by default);
- text tokens: the instruction's words, hashed into `vocab_buckets` rows of a frozen random word
  embedding (`text_tokens` slots, zero-padded);
- a fixed sinusoidal position code over the whole sequence is added.

    bb = load_backbone("backbones/quick")            # native dir or a Hugging Face vision model dir
    out = bb.encode(images, texts)                   # images uint8 [B, V, H, W, 3], texts list[str]
    out.tokens                                       # float32 [B, N, d], N = text_tokens + V * grid^2
    out.view_slices                                  # [(start, stop)] per view: tokens of view v

Pre-training (`pretrain_backbone`) is SimCLR on single camera frames (random resized crop, flip,
colour jitter, grayscale; NT-Xent loss): it never sees states or actions. Saved as
`backbone.safetensors` + `backbone.json` (config, cameras, sha256 of the weights).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from rsclviz.errors import RsclvizError

WEIGHTS = "backbone.safetensors"
META = "backbone.json"
FORMAT = 1


@dataclass
class BackboneConfig:
    size: str = "small"
    d: int = 128                # token width
    image_size: int = 64        # frames are resized to image_size x image_size
    grid: int = 4               # grid x grid tokens per view
    channels: tuple[int, ...] = (16, 32, 64)
    text_tokens: int = 8
    vocab_buckets: int = 4096
    cameras: list[str] = field(default_factory=list)  # view order (set from the dataset)
    # SimCLR pre-training
    proj_dim: int = 64
    temperature: float = 0.2
    steps: int = 200
    batch_size: int = 128
    lr: float = 1e-3
    seed: int = 0

    @classmethod
    def for_size(cls, size: str, **kw: Any) -> "BackboneConfig":
        if size == "tiny":
            base = dict(size="tiny", d=16, image_size=32, grid=2, channels=(8, 16), text_tokens=4,
                        vocab_buckets=256, proj_dim=16, steps=5, batch_size=16)
        elif size == "small":
            base = dict(size="small")
        else:
            raise RsclvizError(f"unknown backbone size {size!r}; expected tiny or small")
        base.update(kw)
        cfg = cls(**base)
        cfg.channels = tuple(cfg.channels)
        return cfg

    def tokens_per_view(self) -> int:
        return self.grid * self.grid


@dataclass
class BackboneOutput:
    """tokens [B, N, d] = text tokens then each view's image tokens; view_slices[v] = (start, stop)."""
    tokens: torch.Tensor
    view_slices: list[tuple[int, int]]
    text_slice: tuple[int, int]


def tokenize(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def word_ids(texts: Sequence[str], slots: int, buckets: int) -> torch.Tensor:
    """Hash each instruction's first `slots` words into 1..buckets-1 (0 = padding) -> int64 [B, slots]."""
    ids = torch.zeros(len(texts), slots, dtype=torch.int64)
    for i, t in enumerate(texts):
        for j, w in enumerate(tokenize(t)[:slots]):
            ids[i, j] = 1 + zlib.crc32(w.encode()) % (buckets - 1)
    return ids


def sinusoid(n: int, d: int) -> torch.Tensor:
    """Fixed position code [n, d] (Vaswani et al.)."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(0, d, 2, dtype=torch.float64)
    ang = pos / (10000 ** (i / d))
    pe = torch.zeros(n, d, dtype=torch.float64)
    pe[:, 0::2] = torch.sin(ang)
    pe[:, 1::2] = torch.cos(ang[:, : d // 2])
    return pe.float()


def preprocess(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> float32 [B, 3, size, size] in [-1, 1]."""
    x = images.permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.mul_(2.0).sub_(1.0)


class ConvEncoder(nn.Module):
    """[B, 3, S, S] -> tokens [B, grid^2, d]: stride-2 3x3 conv blocks (GroupNorm, GELU), a 1x1
    conv to d, and average pooling to grid x grid."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        layers += [nn.Conv2d(c_in, cfg.d, 1)]
        self.net = nn.Sequential(*layers)
        self.grid = cfg.grid

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = F.adaptive_avg_pool2d(self.net(x), self.grid)   # [B, d, g, g]
        return f.flatten(2).transpose(1, 2)                  # [B, g*g, d]


class Backbone(nn.Module):
    """The native frozen backbone (see module doc)."""

    kind = "native"

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        self.d = cfg.d
        self.encoder = ConvEncoder(cfg)
        g = torch.Generator().manual_seed(cfg.seed + 7919)
        words = torch.randn(cfg.vocab_buckets, cfg.d, generator=g) * 0.5
        words[0] = 0.0  # padding
        self.words = nn.Embedding.from_pretrained(words, freeze=True)
        self.fingerprint = ""

    @property
    def cameras(self) -> list[str]:
        return list(self.cfg.cameras)

    def set_cameras(self, cameras: list[str]) -> None:
        self.cfg.cameras = list(cameras)

    def layout(self, n_views: int) -> tuple[tuple[int, int], list[tuple[int, int]]]:
        t, k = self.cfg.text_tokens, self.cfg.tokens_per_view()
        return (0, t), [(t + v * k, t + (v + 1) * k) for v in range(n_views)]

    def num_tokens(self, n_views: int) -> int:
        return self.cfg.text_tokens + n_views * self.cfg.tokens_per_view()

    def encode_views(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 [B, H, W, 3] -> [B, grid^2, d]."""
        return self.encoder(preprocess(images, self.cfg.image_size))

    @torch.no_grad()
    def encode(self, images: torch.Tensor | np.ndarray, texts: Sequence[str]) -> BackboneOutput:
        """images uint8 [B, V, H, W, 3] (views in `cameras` order), texts: B instructions."""
        images = torch.as_tensor(images)
        b, v = images.shape[:2]
        img = self.encode_views(images.reshape(b * v, *images.shape[2:]))
        img = img.reshape(b, v * img.shape[1], self.d)
        txt = self.words(word_ids(texts, self.cfg.text_tokens, self.cfg.vocab_buckets))
        tokens = torch.cat([txt, img], dim=1)
        tokens = tokens + sinusoid(tokens.shape[1], self.d)
        text_slice, view_slices = self.layout(v)
        return BackboneOutput(tokens, view_slices, text_slice)


# ------------------------------------------------------------------------------------------------
# SimCLR pre-training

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


def pretrain_backbone(data: str | os.PathLike, out: str | os.PathLike, size: str = "small",
                      steps: int | None = None, batch_size: int | None = None, seed: int = 0,
                      frame_stride: int = 1, progress: bool = True, threads: int = 1,
                      max_frame_bytes: int = 2 << 30) -> dict[str, Any]:
    """SimCLR-pre-train a backbone on the dataset's camera frames and save it to `out`.

    Frames are held in memory as uint8: every `frame_stride`-th frame of every camera, the
    stride raised (and reported in the summary) until they fit in `max_frame_bytes` (2 GiB:
    the paper preset's 65k frames at 96x96 fit at stride 1; a 224x224 dataset keeps ~14k).

    `threads`: torch threads during pre-training (1: steadier than 2 on a shared 2-core machine).

    Returns a summary dict (steps, time_s, first/final loss, parameter count)."""
    from rsclviz.datasets.reader import open_dataset

    ds = open_dataset(data)
    if not ds.cameras:
        raise RsclvizError(f"{ds.root}: no camera features to pre-train a backbone on")
    kw: dict[str, Any] = {"cameras": ds.cameras, "seed": seed}
    if steps is not None:
        kw["steps"] = steps
    if batch_size is not None:
        kw["batch_size"] = batch_size
    cfg = BackboneConfig.for_size(size, **kw)
    torch.manual_seed(seed)
    torch.set_flush_denormal(True)   # see rsclviz.train.trainer.train; reset below
    n_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _pretrain(ds, cfg, out, seed, _fit_stride(ds, cfg.cameras, frame_stride, max_frame_bytes), progress)
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(n_threads)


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


def _pretrain(ds, cfg: BackboneConfig, out, seed: int, frame_stride: int, progress: bool) -> dict[str, Any]:
    from rsclviz.io import write_json, write_text
    from rsclviz.progress import make_progress

    model = Backbone(cfg)
    head = nn.Sequential(nn.Linear(cfg.d, cfg.d), nn.GELU(), nn.Linear(cfg.d, cfg.proj_dim))
    params = list(model.encoder.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=1e-4)
    frames = _load_frames(ds, cfg.cameras, frame_stride)
    g = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    log: list[dict[str, Any]] = []
    warm = max(1, cfg.steps // 20)
    with make_progress(transient=False) if progress else _Null() as bar:
        task = bar.add_task("pretrain-backbone (SimCLR)", total=cfg.steps, info="") if progress else None
        for step in range(1, cfg.steps + 1):
            lr = cfg.lr * min(1.0, step / warm) * 0.5 * (1 + math.cos(math.pi * (step - 1) / cfg.steps))
            for grp in opt.param_groups:
                grp["lr"] = lr
            idx = torch.randint(0, frames.shape[0], (cfg.batch_size,), generator=g)
            imgs = frames[idx]
            v1 = simclr_augment(imgs, cfg.image_size, g)
            v2 = simclr_augment(imgs, cfg.image_size, g)
            f = model.encoder(torch.cat([v1, v2])).mean(dim=1)
            p = head(f)
            loss = nt_xent(p[: cfg.batch_size], p[cfg.batch_size:], cfg.temperature)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            log.append({"step": step, "loss": float(loss.detach()), "lr": lr,
                        "time_s": round(time.perf_counter() - t0, 3)})
            if progress:
                bar.update(task, advance=1, info=f"loss {float(loss.detach()):.3f}")
    elapsed = time.perf_counter() - t0
    out = Path(out)
    save_backbone(model, out)
    write_text(out / "pretrain_metrics.jsonl", "".join(json.dumps(r) + "\n" for r in log))
    summary = {"steps": cfg.steps, "batch_size": cfg.batch_size, "time_s": round(elapsed, 1),
               "first_loss": log[0]["loss"], "final_loss": float(np.mean([r["loss"] for r in log[-10:]])),
               "params": sum(p.numel() for p in model.encoder.parameters()),
               "frames": int(frames.shape[0]), "frame_stride": frame_stride, "dataset": os.fspath(ds.root)}
    write_json(out / "pretrain_summary.json", summary)
    return summary


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


# ------------------------------------------------------------------------------------------------
# save / load

def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_backbone(model: Backbone, out: str | os.PathLike) -> None:
    """Write backbone.safetensors then backbone.json (config + sha256 of the weights), atomically."""
    from safetensors.torch import save_file

    from rsclviz.io import atomic_path, write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(out / WEIGHTS, suffix=".safetensors") as tmp:
        save_file(state, str(tmp), metadata={"format": "rsclviz-backbone"})
    sha = _sha256(out / WEIGHTS)
    cfg = asdict(model.cfg)
    cfg["channels"] = list(cfg["channels"])
    write_json(out / META, {"format": FORMAT, "kind": "native", "config": cfg, "sha256": sha})
    model.fingerprint = sha


def load_backbone(path: str | os.PathLike, cameras: list[str] | None = None):
    """Load a frozen backbone (eval mode, requires_grad False) from a directory:
    - a native backbone (`backbone.json` + `backbone.safetensors`, from `pretrain-backbone`);
    - a Hugging Face vision model directory (`config.json` with a `model_type`, e.g. SigLIP),
      wrapped by `rsclviz.model.hf_backbone.HFBackbone` (needs `transformers`).
    `cameras` sets the view order for an HF backbone (a native one stores its own)."""
    from safetensors.torch import load_file

    from rsclviz.train.checkpoint import refuse_pickle

    p = Path(path)
    refuse_pickle(p)
    if not p.is_dir():
        raise RsclvizError(f"{p}: no such backbone directory")
    if (p / META).is_file():
        meta = json.loads((p / META).read_text())
        if meta.get("kind") == "hf":
            from rsclviz.model.hf_backbone import HFBackbone
            return HFBackbone.from_meta(p, meta)
        wpath = p / WEIGHTS
        if not wpath.is_file():
            raise RsclvizError(f"{wpath}: missing backbone weights")
        sha = _sha256(wpath)
        if meta.get("sha256") != sha:
            raise RsclvizError(f"{wpath}: weights do not match the sha256 in {META} (corrupt or replaced)")
        c = dict(meta["config"])
        cfg = BackboneConfig.for_size(c.pop("size", "small"), **c)
        model = Backbone(cfg)
        try:
            model.load_state_dict(load_file(str(wpath)))
        except (RuntimeError, Exception) as e:  # noqa: BLE001 - safetensors raises several types
            raise RsclvizError(f"{wpath}: cannot load backbone weights ({str(e).splitlines()[0]})") from None
        model.fingerprint = sha
        return freeze(model)
    if (p / "config.json").is_file() and "model_type" in json.loads((p / "config.json").read_text()):
        from rsclviz.model.hf_backbone import HFBackbone
        return HFBackbone.load(p, cameras=cameras or [])
    raise RsclvizError(f"{p}: not a backbone (no {META}; not a Hugging Face model directory)")


def freeze(model: nn.Module) -> nn.Module:
    model.eval()
    for q in model.parameters():
        q.requires_grad_(False)
    return model
