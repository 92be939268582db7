"""A Hugging Face `transformers` vision model (e.g. SigLIP) as the frozen backbone.

    bb = HFBackbone.load("models/siglip-dir", cameras=["front", "wrist"])   # local dir, no downloads
    out = bb.encode(images, texts)     # same interface as rsclviz.model.backbone.Backbone

Each view goes through the vision tower (`last_hidden_state`, the paper's SigLIP setting uses
the final hidden representation); when `grid` is set and the patch count is a larger square,
the patch grid is average-pooled to grid x grid tokens. Text tokens come from a frozen, seeded
hashed word embedding of the model's width. Pixel normalisation comes from the directory's
preprocessor_config.json (SigLIP default: mean = std = 0.5). `transformers` is imported only
here, so rsclviz works without it.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from rsclviz.errors import RsclvizError
from rsclviz.io import one_line, refuse_pickle, update_hash
from rsclviz.model.backbone import BackboneOutput, freeze, sinusoid, word_ids


class HFBackbone(nn.Module):
    kind = "hf"

    def __init__(self, model: nn.Module, path: Path, cameras: list[str], text_tokens: int = 8,
                 vocab_buckets: int = 4096, grid: int | None = None, seed: int = 0):
        super().__init__()
        self.model = model
        self.path = path
        self._cameras = list(cameras)
        cfg = model.config
        self.d = int(cfg.hidden_size)
        self.image_size = int(cfg.image_size)
        patches = (self.image_size // int(cfg.patch_size)) ** 2
        self.grid = grid if grid is not None and grid * grid < patches else None
        self.per_view = self.grid * self.grid if self.grid else patches
        self.text_tokens, self.vocab_buckets = text_tokens, vocab_buckets
        g = torch.Generator().manual_seed(seed + 7919)
        words = torch.randn(vocab_buckets, self.d, generator=g) * 0.5
        words[0] = 0.0
        self.words = nn.Embedding.from_pretrained(words, freeze=True)
        mean, std = [0.5] * 3, [0.5] * 3
        pp = path / "preprocessor_config.json"
        if pp.is_file():
            pc = json.loads(pp.read_text())
            mean, std = pc.get("image_mean", mean), pc.get("image_std", std)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        h = hashlib.sha256()
        for f in sorted(path.glob("*.safetensors")) + [path / "config.json"]:
            h.update(f.name.encode() + b"\0")
            update_hash(h, f)
        h.update(json.dumps([text_tokens, vocab_buckets, self.grid, seed]).encode())
        self.fingerprint = h.hexdigest()

    @classmethod
    def load(cls, path: str | Path, cameras: Sequence[str] = (), **kw) -> "HFBackbone":
        try:
            import transformers
        except ImportError:
            raise RsclvizError(f"{path}: a Hugging Face backbone needs `transformers` "
                               "(pip install transformers)") from None
        path = Path(path)
        refuse_pickle(path)
        if not any(path.glob("*.safetensors")):
            raise RsclvizError(f"{path}: no .safetensors weights (rsclviz never loads pickled weights)")
        try:
            model = transformers.AutoModel.from_pretrained(path, local_files_only=True, use_safetensors=True)
        except (OSError, ValueError) as e:
            raise RsclvizError(f"{path}: cannot load the Hugging Face model ({one_line(e)})") from None
        if hasattr(model, "vision_model") and not hasattr(model.config, "image_size"):
            model = model.vision_model
        return freeze(cls(model, path, list(cameras), **kw))

    @classmethod
    def from_meta(cls, root: Path, meta: dict) -> "HFBackbone":
        p = Path(meta["path"])
        return cls.load(p if p.is_absolute() else root / p, meta.get("cameras", []),
                        **{k: meta[k] for k in ("text_tokens", "grid") if k in meta})

    @property
    def cameras(self) -> list[str]:
        return list(self._cameras)

    def set_cameras(self, cameras: list[str]) -> None:
        self._cameras = list(cameras)

    def layout(self, n_views: int) -> tuple[tuple[int, int], list[tuple[int, int]]]:
        t, k = self.text_tokens, self.per_view
        return (0, t), [(t + v * k, t + (v + 1) * k) for v in range(n_views)]

    def num_tokens(self, n_views: int) -> int:
        return self.text_tokens + n_views * self.per_view

    def encode_views(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div(255.0)
        x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                          antialias=True, align_corners=False)
        x = (x - self.mean) / self.std
        hs = self.model(pixel_values=x).last_hidden_state          # [B, P, d]
        if self.grid:
            side = int(math.isqrt(hs.shape[1]))
            f = hs[:, : side * side].transpose(1, 2).reshape(hs.shape[0], self.d, side, side)
            hs = F.adaptive_avg_pool2d(f, self.grid).flatten(2).transpose(1, 2)
        return hs

    @torch.no_grad()
    def encode(self, images: torch.Tensor | np.ndarray, texts: Sequence[str]) -> BackboneOutput:
        images = torch.as_tensor(images)
        b, v = images.shape[:2]
        img = self.encode_views(images.reshape(b * v, *images.shape[2:])).reshape(b, -1, self.d)
        txt = self.words(word_ids(texts, self.text_tokens, self.vocab_buckets))
        tokens = torch.cat([txt, img], dim=1)
        tokens = tokens + sinusoid(tokens.shape[1], self.d)
        text_slice, view_slices = self.layout(v)
        return BackboneOutput(tokens.float(), view_slices, text_slice)
