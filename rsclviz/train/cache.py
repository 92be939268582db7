"""Feature cache: the frozen backbone's tokens for every frame of a dataset, computed once.

    cache = FeatureCache.open_or_build(ds, backbone, root="backbones/quick/cache")
    cache.tokens            # np.memmap float32 [M, N, d] (rows: episodes in order, then frames)
    cache.rows              # int64 [M, 2] (episode index, frame index)
    cache.view_slices, cache.text_slice, cache.status   # status: "hit" | "built" | "rebuilt: <why>"

Layout: ROOT/<key[:20]>/{tokens.npy, rows.npy, meta.json}. The key is a sha256 over the
dataset's files (contents), the backbone's weights fingerprint, config and layout, and the cache
format.
meta.json is written last and holds the key, the shapes and the sha256 of tokens.npy and
rows.npy; a cache whose meta is missing, whose key, shape or checksum disagrees, or that cannot
be memory-mapped, is rebuilt (never silently used).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_dir, file_sha256, one_line, update_hash
from rsclviz.progress import track

FORMAT = 1
TOKENS, ROWS, META = "tokens.npy", "rows.npy", "meta.json"


def dataset_fingerprint(root: str | os.PathLike) -> str:
    """sha256 over every (non-hidden) file's relative path and contents under a dataset root."""
    root = Path(root)
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and not any(part.startswith(".") for part in rel.parts):
            h.update(str(rel).encode() + b"\0")
            update_hash(h, p)
    return h.hexdigest()


def cache_key(dataset_fp: str, backbone) -> str:
    """sha256 of what the tokens depend on. A native backbone's fingerprint is its weights' sha256
    alone, and its config (image size, text tokens, vocabulary buckets, ...) changes the tokens of
    the same weights, so the config is part of the key; an HF backbone's fingerprint covers its
    settings already."""
    spec = {"format": FORMAT, "dataset": dataset_fp, "backbone": backbone.fingerprint,
            "kind": backbone.kind, "cameras": list(backbone.cameras), "d": backbone.d}
    cfg = getattr(backbone, "cfg", None)
    if dataclasses.is_dataclass(cfg):
        spec["config"] = dataclasses.asdict(cfg)
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


@dataclass
class FeatureCache:
    path: Path
    tokens: np.ndarray
    rows: np.ndarray
    view_slices: list[tuple[int, int]]
    text_slice: tuple[int, int]
    key: str
    status: str

    @classmethod
    def open_or_build(cls, ds, backbone, root: str | os.PathLike, batch_size: int = 128,
                      progress: bool = False, build: bool = True) -> "FeatureCache":
        """Open the cache for (dataset, backbone) under `root`, building it when missing or bad.
        With build=False a missing or bad cache raises instead (used by non-zero ranks)."""
        key = cache_key(dataset_fingerprint(ds.root), backbone)
        path = Path(root) / key[:20]
        why = cls._check(path, key)
        if why is None:
            return cls._open(path, "hit")
        if not build:
            raise RsclvizError(f"{path}: feature cache unusable ({why})")
        status = "built" if why == "missing" else f"rebuilt: {why}"
        cls.build(ds, backbone, path, key, batch_size=batch_size, progress=progress)
        again = cls._check(path, key)
        if again is not None:
            raise RsclvizError(f"{path}: feature cache still invalid after rebuilding ({again})")
        return cls._open(path, status)

    @staticmethod
    def _check(path: Path, key: str) -> str | None:
        """None when the cache at `path` is complete and matches `key`, else the reason."""
        meta_p = path / META
        if not meta_p.is_file():
            return "missing"
        try:
            meta = json.loads(meta_p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            return "unreadable meta.json"
        if not isinstance(meta, dict) or meta.get("key") != key or meta.get("format") != FORMAT:
            return "stale (dataset or backbone changed)"
        for name in (TOKENS, ROWS):
            p = path / name
            if not p.is_file():
                return f"{name} missing"
            try:
                want, sha = list(meta["shapes"][name]), meta["sha256"][name]
                arr = np.load(p, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError, KeyError, TypeError, EOFError) as e:
                return f"{name} unreadable ({one_line(e)})"
            if list(arr.shape) != want:
                return f"{name} has shape {list(arr.shape)}, expected {want}"
            if file_sha256(p) != sha:
                return f"{name} checksum mismatch (corrupt)"
        return None

    @classmethod
    def _open(cls, path: Path, status: str) -> "FeatureCache":
        meta = json.loads((path / META).read_text())
        return cls(path, np.load(path / TOKENS, mmap_mode="r"), np.load(path / ROWS),
                   [tuple(s) for s in meta["view_slices"]], tuple(meta["text_slice"]),
                   meta["key"], status)

    @staticmethod
    def build(ds, backbone, path: Path, key: str, batch_size: int = 128, progress: bool = False) -> None:
        """Encode every frame (all cameras in the backbone's order) and write the cache atomically."""
        cams = list(backbone.cameras)
        missing = [c for c in cams if c not in ds.cameras]
        if missing:
            raise RsclvizError(f"{ds.root}: backbone expects cameras {cams}; dataset has {ds.cameras}")
        n_frames = sum(ds.episode_length(i) for i in ds.episode_indices)
        n_tok = backbone.num_tokens(len(cams))
        made = [q for q in (path.parent, *path.parent.parents) if not q.exists()]
        try:
            with atomic_dir(path) as tmp:
                tokens = np.lib.format.open_memmap(tmp / TOKENS, mode="w+", dtype=np.float32,
                                                   shape=(n_frames, n_tok, backbone.d))
                rows = np.zeros((n_frames, 2), dtype=np.int64)
                at = 0
                slices: Any = None
                for i in track(ds.episode_indices, "feature cache", enabled=progress):
                    ep = ds.load_episode(i, images=True, cameras=cams)
                    imgs = np.stack([ep.images[c] for c in cams], axis=1)     # [T, V, H, W, 3]
                    for s in range(0, ep.length, batch_size):
                        out = backbone.encode(torch.from_numpy(imgs[s:s + batch_size]),
                                              [ep.task] * len(imgs[s:s + batch_size]))
                        k = out.tokens.shape[0]
                        tokens[at:at + k] = out.tokens.numpy()
                        rows[at:at + k, 0] = i
                        rows[at:at + k, 1] = np.arange(s, s + k)
                        at += k
                        slices = (out.view_slices, out.text_slice)
                tokens.flush()
                del tokens
                np.save(tmp / ROWS, rows)
                meta = {"format": FORMAT, "key": key, "dataset": os.fspath(ds.root),
                        "backbone_fingerprint": backbone.fingerprint, "cameras": cams,
                        "shapes": {TOKENS: [n_frames, n_tok, backbone.d], ROWS: [n_frames, 2]},
                        "sha256": {TOKENS: file_sha256(tmp / TOKENS), ROWS: file_sha256(tmp / ROWS)},
                        "view_slices": [list(s) for s in slices[0]], "text_slice": list(slices[1])}
                (tmp / META).write_text(json.dumps(meta, indent=2) + "\n")
        except BaseException:
            for q in made:  # the cache root folders this build created (a damaged frame
                try:        # found while encoding leaves nothing behind)
                    q.rmdir()
                except OSError:
                    break
            raise
