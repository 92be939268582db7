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
                                                     # (+ V keypoint tokens, + 1 fused token: see config)
    out.view_slices                                  # [(start, stop)] per view: tokens of view v

Pre-training (`rsclviz.train.pretrain`: SimCLR on the dataset's frames, or grounding on annotated
renders) never sees states or actions. Saved as `backbone.safetensors` + `backbone.json` (config,
cameras, sha256 of the weights).
"""

from __future__ import annotations

import os
import re
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from safetensors.torch import load_file, save_file

from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path, check_safetensors, file_sha256, read_json, refuse_pickle, write_json
from rsclviz.validate import MAX_SEED, check_bool, check_choice, check_int, check_number
from rsclviz.io import one_line

POSITIVES = ("frame", "episode")
N_OBJECTS = 4       # task objects with annotations (rsclviz.sim.annotated.LABELS; a test checks)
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
    coords: bool = False        # CoordConv: x, y planes beside RGB (token features can carry
                                # where in their cell an object is, which average pooling erases)
    keypoints: int = 0          # K > 0: one more token per view, from K spatial soft-argmax
                                # keypoints (image coordinates; Levine et al., 2016)
    text_tokens: int = 8
    vocab_buckets: int = 4096
    cameras: list[str] = field(default_factory=list)  # view order (set from the dataset)
    # pre-training (rsclviz.train.pretrain): "simclr" or "grounding"
    objective: str = "simclr"
    positives: str = "frame"    # simclr: "frame" (two augmentations of one frame) or "episode"
                                # (two frames of one episode and camera, colour-jittered: the
                                # features lose what changes within an episode, the arm's pose)
    scenes: int = 1500          # grounding: annotated scenes rendered (4 frames each)
    jitter: float = 0.0         # grounding: photometric jitter strength (0: off; positions kept)
    own_arm: float = 0.0        # grounding: fraction of annotated scenes showing the arm of an expert
                                # rollout in their own layout (at and over its object), not bank poses
    own_noise: float = 0.0      # grounding: half of those frames with each arm joint moved within
                                # +-own_noise rad (the gripper near, not only on, the expert's path)
    detect: float = 0.0         # grounding: weight of the per-view detection term (0: off): each
                                # image token scores how near its cell each object appears
    fuse: bool = False          # one more token after the views: an MLP over every view's keypoints
                                # (coordinates and peak log-probabilities), so that where an object is
                                # hidden in one view the others can say where it is (a VLM's tokens
                                # mix its views); needs keypoints and a fixed camera order
    locate: float = 0.0         # grounding: weight of the keypoint localisation term (0: off):
                                # keypoint k's score map is trained towards where task object k
                                # (annotated.LABELS order) appears in each view; needs keypoints >= 4
    proj_dim: int = 64          # simclr
    temperature: float = 0.2
    steps: int = 200
    batch_size: int = 128
    lr: float = 1e-3
    seed: int = 0

    @classmethod
    def for_size(cls, size: str, **kw: Any) -> "BackboneConfig":
        if size == "tiny":
            base = dict(size="tiny", d=16, image_size=32, grid=2, channels=(8, 16), text_tokens=4,
                        vocab_buckets=256, proj_dim=16, steps=5, batch_size=16, scenes=6)
        elif size == "small":
            base = dict(size="small")
            if kw.get("objective") == "grounding":  # measured (issue 11): 1500 steps of 64, lr 2e-3
                base.update(steps=1500, batch_size=64, lr=2e-3)
        else:
            raise RsclvizError(f"unknown backbone size {size!r}; expected tiny or small")
        base.update(kw)
        cfg = cls(**base)
        cfg.channels = tuple(cfg.channels)
        return cfg.validate()

    def tokens_per_view(self) -> int:
        return self.grid * self.grid + (1 if self.keypoints else 0)

    # batch_size 1024: the step holds ~1.6 MB per frame (two augmented views and the CNN's
    # activations), ~1.6 GB at the limit; 100000 tried to allocate 160 GB
    MAX_BATCH = 1024

    def validate(self) -> "BackboneConfig":
        """Type and range of the pre-training values (before any work)."""

        w = "backbone config"
        check_int("steps", self.steps, 1, 10_000_000, w)
        check_int("batch_size", self.batch_size, 2, self.MAX_BATCH, w)   # SimCLR needs negatives
        check_int("seed", self.seed, 0, MAX_SEED, w)
        check_choice("objective", self.objective, ("simclr", "grounding"), w)
        check_choice("positives", self.positives, POSITIVES, w)
        check_bool("coords", self.coords, w)
        check_int("image_size", self.image_size, 8, 512, w)
        check_int("keypoints", self.keypoints, 0, 256, w)
        check_int("scenes", self.scenes, 1, 1_000_000, w)
        check_number("jitter", self.jitter, 0, 2, where=w)
        check_number("own_arm", self.own_arm, 0, 1, where=w)
        check_number("own_noise", self.own_noise, 0, 1, where=w)
        check_number("detect", self.detect, 0, 100, where=w)
        check_number("locate", self.locate, 0, 100, where=w)
        check_bool("fuse", self.fuse, w)
        if self.fuse and not self.keypoints:
            raise RsclvizError(f"{w}: fuse reads the views' keypoints and needs keypoints > 0")
        if self.locate > 0 and self.keypoints < N_OBJECTS:
            raise RsclvizError(f"{w}: locate > 0 trains one keypoint per task object and needs "
                               f"keypoints >= {N_OBJECTS} (got {self.keypoints})")
        check_number("lr", self.lr, 0, open_lo=True, where=w)
        check_number("temperature", self.temperature, 0, open_lo=True, where=w)
        return self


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


def spatial_soft_argmax(logits: torch.Tensor, temperature: torch.Tensor | float = 1.0) -> torch.Tensor:
    """Expected pixel position under a softmax over each map: logits [B, K, h, w] -> [B, K, 2]
    (x, y of the pixel centres in [-1, 1]; Levine et al., 2016). Unlike average pooling into
    cells it is exact to below a cell and moves smoothly with the object."""
    b, k, h, w = logits.shape
    p = (logits.flatten(2) / temperature).softmax(-1).reshape(b, k, h, w)
    xs = (torch.arange(w, dtype=logits.dtype) + 0.5) / w * 2 - 1
    ys = (torch.arange(h, dtype=logits.dtype) + 0.5) / h * 2 - 1
    return torch.stack([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], -1)


class ConvEncoder(nn.Module):
    """[B, 3, S, S] -> tokens [B, grid^2 (+1), d]: stride-2 3x3 conv blocks (GroupNorm, GELU), a
    1x1 conv to d, and average pooling to grid x grid. With `coords` two planes holding each
    pixel's x and y in [-1, 1] are appended to the input (Liu et al., 2018, CoordConv).

    With `keypoints` K > 0, K score maps at half the input resolution (the first block's map, two
    stride-1 3x3 conv blocks and a 1x1 conv: fine but with a small receptive field) plus a 1x1
    conv of the last map, upsampled (coarse, with the whole view's context: which of two
    look-alikes is the task object), give K soft-argmax keypoints, and a linear layer of their 2K
    coordinates is one more token, last."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 5 if cfg.coords else 3
        self.coords = cfg.coords
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        layers += [nn.Conv2d(c_in, cfg.d, 1)]
        self.net = nn.Sequential(*layers)
        self.grid = cfg.grid
        self.keypoints = cfg.keypoints
        if cfg.keypoints:
            c = cfg.channels[0]
            block = lambda: [nn.Conv2d(c, c, 3, padding=1), nn.GroupNorm(min(8, c), c), nn.GELU()]  # noqa: E731
            self.kp_net = nn.Sequential(*block(), *block(), nn.Conv2d(c, cfg.keypoints, 1))
            self.kp_context = nn.Conv2d(cfg.d, cfg.keypoints, 1)
            self.kp_log_temperature = nn.Parameter(torch.zeros(()))
            self.kp_token = nn.Linear(2 * cfg.keypoints, cfg.d)

    def features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(tokens [B, grid^2 (+1), d], keypoint score maps [B, K, S/2, S/2] already divided by
        the temperature, or None without keypoints)."""
        if self.coords:
            b, _, h, w = x.shape
            ys = torch.linspace(-1.0, 1.0, h, dtype=x.dtype).view(1, 1, h, 1).expand(b, 1, h, w)
            xs = torch.linspace(-1.0, 1.0, w, dtype=x.dtype).view(1, 1, 1, w).expand(b, 1, h, w)
            x = torch.cat([x, xs, ys], dim=1)
        if not self.keypoints:
            return F.adaptive_avg_pool2d(self.net(x), self.grid).flatten(2).transpose(1, 2), None
        fine = self.net[:3](x)                                                # [B, c0, S/2, S/2]
        last = self.net[3:](fine)                                             # [B, d, S/2^n, S/2^n]
        f = F.adaptive_avg_pool2d(last, self.grid).flatten(2).transpose(1, 2)  # [B, g*g, d]
        context = F.interpolate(self.kp_context(last), size=fine.shape[-2:], mode="bilinear", align_corners=False)
        logits = (self.kp_net(fine) + context) / self.kp_log_temperature.exp()
        kp = spatial_soft_argmax(logits)                                      # [B, K, 2]
        return torch.cat([f, self.kp_token(kp.flatten(1)).unsqueeze(1)], 1), logits

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)[0]


def keypoint_evidence(logits: torch.Tensor) -> torch.Tensor:
    """Score maps [B, K, h, w] -> [B, K, 3]: each keypoint's soft-argmax (x, y in [-1, 1]) and its
    map's peak log-probability (near 0: one sharp peak; near -log(h w): nothing seen)."""
    peak = logits.flatten(2).log_softmax(-1).amax(-1, keepdim=True)
    return torch.cat([spatial_soft_argmax(logits), peak], -1)


class Backbone(nn.Module):
    """The native frozen backbone (see module doc)."""

    kind = "native"

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        self.d = cfg.d
        self.encoder = ConvEncoder(cfg)
        if cfg.fuse:
            if not cfg.cameras:
                raise RsclvizError("backbone config: fuse needs the camera order (cameras) to build its MLP")
            n_in, hidden = len(cfg.cameras) * cfg.keypoints * 3, 256
            self.fuse = nn.Sequential(nn.Linear(n_in, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                      nn.Linear(hidden, cfg.d))
        g = torch.Generator().manual_seed(cfg.seed + 7919)
        words = torch.randn(cfg.vocab_buckets, cfg.d, generator=g) * 0.5
        words[0] = 0.0  # padding
        self.words = nn.Embedding.from_pretrained(words, freeze=True)
        self.fingerprint = ""

    @property
    def cameras(self) -> list[str]:
        return list(self.cfg.cameras)

    def set_cameras(self, cameras: list[str]) -> None:
        if self.cfg.fuse and list(cameras) != list(self.cfg.cameras):
            raise RsclvizError(f"this backbone fuses the views {self.cfg.cameras} in that order; "
                               f"cannot use it with {list(cameras)}")
        self.cfg.cameras = list(cameras)

    def layout(self, n_views: int) -> tuple[tuple[int, int], list[tuple[int, int]]]:
        t, k = self.cfg.text_tokens, self.cfg.tokens_per_view()
        return (0, t), [(t + v * k, t + (v + 1) * k) for v in range(n_views)]

    def num_tokens(self, n_views: int) -> int:
        return self.cfg.text_tokens + n_views * self.cfg.tokens_per_view() + int(self.cfg.fuse)

    def encode_views(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 [B, H, W, 3] -> [B, tokens_per_view, d]: one view's tokens (no fused token)."""
        return self.encoder(preprocess(images, self.cfg.image_size))

    def image_tokens(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Preprocessed views [B, V, 3, S, S] -> (image tokens [B, V * tokens_per_view (+1), d]:
        each view's, then the fused token; keypoint score maps [B * V, K, h, w] or None)."""
        b, v = x.shape[:2]
        tok, logits = self.encoder.features(x.flatten(0, 1))
        tok = tok.reshape(b, v * tok.shape[1], self.d)
        if self.cfg.fuse:
            if v != len(self.cfg.cameras):
                raise RsclvizError(f"this backbone fuses {len(self.cfg.cameras)} views; got {v}")
            tok = torch.cat([tok, self.fuse(keypoint_evidence(logits).reshape(b, -1)).unsqueeze(1)], 1)
        return tok, logits

    @torch.no_grad()
    def encode(self, images: torch.Tensor | np.ndarray, texts: Sequence[str]) -> BackboneOutput:
        """images uint8 [B, V, H, W, 3] (views in `cameras` order), texts: B instructions."""
        images = torch.as_tensor(images)
        b, v = images.shape[:2]
        x = preprocess(images.reshape(b * v, *images.shape[2:]), self.cfg.image_size)
        img, _ = self.image_tokens(x.reshape(b, v, *x.shape[1:]))
        txt = self.words(word_ids(texts, self.cfg.text_tokens, self.cfg.vocab_buckets))
        tokens = torch.cat([txt, img], dim=1)
        tokens = tokens + sinusoid(tokens.shape[1], self.d)
        text_slice, view_slices = self.layout(v)
        return BackboneOutput(tokens, view_slices, text_slice)


# ------------------------------------------------------------------------------------------------
# save / load

def save_backbone(model: Backbone, out: str | os.PathLike) -> None:
    """Write backbone.safetensors then backbone.json (config + sha256 of the weights), atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(out / WEIGHTS, suffix=".safetensors") as tmp:
        save_file(state, str(tmp), metadata={"format": "rsclviz-backbone"})
    sha = file_sha256(out / WEIGHTS)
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
    p = Path(path)
    refuse_pickle(p)
    if not p.is_dir():
        raise RsclvizError(f"{p}: no such backbone directory")
    if (p / META).is_file():
        meta = read_json(p / META, dict)
        if meta.get("kind") == "hf":
            from rsclviz.model.hf_backbone import HFBackbone
            return HFBackbone.from_meta(p, meta)
        wpath = p / WEIGHTS
        if not wpath.is_file():
            raise RsclvizError(f"{wpath}: missing backbone weights")
        sha = file_sha256(wpath)
        if meta.get("sha256") != sha:
            raise RsclvizError(f"{wpath}: weights do not match the sha256 in {META} (corrupt or replaced)")
        try:
            c = dict(meta["config"])
            c.setdefault("positives", "frame")   # backbones saved before the field existed
            cfg = BackboneConfig.for_size(c.pop("size", "small"), **c)
            model = Backbone(cfg)
        except (KeyError, TypeError, ValueError, ZeroDivisionError, RuntimeError) as e:
            raise RsclvizError(f"{p / META}: no valid backbone 'config' ({one_line(e)})") from None
        check_safetensors(wpath)
        try:
            model.load_state_dict(load_file(str(wpath)))
        except (RuntimeError, Exception) as e:  # noqa: BLE001 - safetensors raises several types
            raise RsclvizError(f"{wpath}: cannot load backbone weights ({one_line(e)})") from None
        model.fingerprint = sha
        return freeze(model)
    if (p / "config.json").is_file() and "model_type" in read_json(p / "config.json", dict):
        from rsclviz.model.hf_backbone import HFBackbone
        return HFBackbone.load(p, cameras=cameras or [])
    raise RsclvizError(f"{p}: not a backbone (no {META}; not a Hugging Face model directory)")


def freeze(model: nn.Module) -> nn.Module:
    model.eval()
    for q in model.parameters():
        q.requires_grad_(False)
    return model
