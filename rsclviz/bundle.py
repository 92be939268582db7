"""The embedding bundle: the one format every analysis reads.

A `.npz` (no pickles) with
- `embeddings` float32 [N, d]   the representation (e.g. the conditioning tokens, pooled)
- `states`     float32 [N, s]   proprioceptive state of each sample
- `episode`    int64   [N]      episode id
- `frame`      int64   [N]      frame index; strictly increasing within an episode
- `scene`      int or str [N]   optional: scene family label
- `task`       str [N]          optional: task / instruction
- `group`      int64 [N]        optional: episodes aligned together for task phases (default:
                                 one group per distinct task, or a single group without tasks)
- `meta`       str (0-d)        optional: JSON object (source, layer, pooling, dataset, ...)

Validation happens in the constructor, so a `Bundle` in memory is always valid; every problem is
reported as one line naming the key.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path, parse_json_object, read_npz

REQUIRED = ("embeddings", "states", "episode", "frame")
OPTIONAL = ("scene", "task", "group", "meta")
KEYS = REQUIRED + OPTIONAL


def _as_float32(name: str, x: Any, src: str) -> np.ndarray:
    x = np.asarray(x)
    if x.dtype.kind not in "fiu" or x.dtype == np.bool_:
        raise RsclvizError(f"{src}key '{name}': expected a float array, got dtype {x.dtype}")
    if x.ndim != 2:
        raise RsclvizError(f"{src}key '{name}': expected 2-D [N, d], got shape {x.shape}")
    if x.shape[1] == 0:
        raise RsclvizError(f"{src}key '{name}': has 0 columns (shape {x.shape}); d must be >= 1")
    x = x.astype(np.float32, copy=False)
    bad = ~np.isfinite(x)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise RsclvizError(f"{src}key '{name}': {int(bad.sum())} non-finite values (NaN/inf), "
                           f"first at row {r}, column {c}")
    return x


def _as_int64(name: str, x: Any, src: str, n: int) -> np.ndarray:
    x = np.asarray(x)
    if x.dtype.kind not in "iu":
        raise RsclvizError(f"{src}key '{name}': expected an integer array, got dtype {x.dtype}")
    if x.ndim != 1:
        raise RsclvizError(f"{src}key '{name}': expected 1-D [N], got shape {x.shape}")
    if len(x) != n:
        raise RsclvizError(f"{src}key '{name}': has {len(x)} rows, expected {n} (as 'embeddings')")
    return x.astype(np.int64, copy=False)


def _as_labels(name: str, x: Any, src: str, n: int, allow_int: bool) -> np.ndarray:
    x = np.asarray(x)
    ok = x.dtype.kind == "U" or (allow_int and x.dtype.kind in "iu")
    if not ok:
        kinds = "int or str" if allow_int else "str"
        raise RsclvizError(f"{src}key '{name}': expected {kinds} labels, got dtype {x.dtype}")
    if x.ndim != 1:
        raise RsclvizError(f"{src}key '{name}': expected 1-D [N], got shape {x.shape}")
    if len(x) != n:
        raise RsclvizError(f"{src}key '{name}': has {len(x)} rows, expected {n} (as 'embeddings')")
    return x.astype(np.int64) if x.dtype.kind in "iu" else x


@dataclass(frozen=True)
class Bundle:
    """A validated embedding bundle (see module doc). Construct with arrays; `source` names the
    file in error messages."""

    embeddings: np.ndarray
    states: np.ndarray
    episode: np.ndarray
    frame: np.ndarray
    scene: np.ndarray | None = None
    task: np.ndarray | None = None
    group: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    source: str = ""

    def __post_init__(self) -> None:
        src = f"{self.source}: " if self.source else ""
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        emb = _as_float32("embeddings", self.embeddings, src)
        n = emb.shape[0]
        if n == 0:
            raise RsclvizError(f"{src}key 'embeddings': bundle has no samples")
        states = _as_float32("states", self.states, src)
        if states.shape[0] != n:
            raise RsclvizError(f"{src}key 'states': has {states.shape[0]} rows, expected {n} (as 'embeddings')")
        episode = _as_int64("episode", self.episode, src, n)
        frame = _as_int64("frame", self.frame, src, n)
        _check_frames(episode, frame, src)
        scene = None if self.scene is None else _as_labels("scene", self.scene, src, n, allow_int=True)
        task = None if self.task is None else _as_labels("task", self.task, src, n, allow_int=False)
        group = None if self.group is None else _as_int64("group", self.group, src, n)
        for name, lab in (("scene", scene), ("task", task), ("group", group)):
            if lab is not None:
                _check_constant_per_episode(name, lab, episode, src)
        meta = self.meta
        if isinstance(meta, str):
            meta = parse_json_object(meta, f"{src}key 'meta'") if meta else {}
        if not isinstance(meta, dict):
            raise RsclvizError(f"{src}key 'meta': expected a JSON object, got {type(meta).__name__}")
        for k, v in (("embeddings", emb), ("states", states), ("episode", episode), ("frame", frame),
                     ("scene", scene), ("task", task), ("group", group), ("meta", meta)):
            set_(k, v)

    # ---- derived -----------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of samples N."""
        return int(self.embeddings.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(len(np.unique(self.episode)))

    @property
    def groups(self) -> np.ndarray:
        """[N] int64 task-phase groups: `group` if given, else one per distinct task, else 0."""
        if self.group is not None:
            return self.group
        if self.task is not None:
            return np.unique(self.task, return_inverse=True)[1].astype(np.int64)
        return np.zeros(self.n, dtype=np.int64)

    @property
    def name(self) -> str:
        """Display name: meta['name'], else the file stem, else 'bundle'."""
        if self.meta.get("name"):
            return str(self.meta["name"])
        return Path(self.source).stem if self.source else "bundle"

    def require(self, k: int, what: str = "k") -> None:
        """Fail clearly unless N is large enough for neighbourhoods of size k (N > k + 3)."""
        if self.n <= k + 3:
            raise RsclvizError(f"{self.source or 'bundle'}: N={self.n} samples is too few for "
                               f"`{what}={k}` (need N > {k + 3})")

    def select(self, rows: np.ndarray) -> "Bundle":
        """A sub-bundle of the given rows (kept in the given order)."""
        pick = lambda v: None if v is None else v[rows]  # noqa: E731
        return Bundle(self.embeddings[rows], self.states[rows], self.episode[rows], self.frame[rows],
                      pick(self.scene), pick(self.task), pick(self.group), dict(self.meta), self.source)

    # ---- I/O ---------------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {"embeddings": self.embeddings, "states": self.states, "episode": self.episode,
               "frame": self.frame, "meta": np.array(json.dumps(self.meta, sort_keys=True))}
        for k in ("scene", "task", "group"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        return out

    def save(self, path: str | os.PathLike) -> Path:
        """Write the bundle atomically to `path` (.npz, uncompressed, no pickles)."""
        path = Path(path)
        with atomic_path(path, suffix=".npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **self.to_arrays())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Bundle":
        """Load and validate a bundle; any problem raises RsclvizError naming the key."""
        path = Path(path)
        src = str(path)
        arrays = read_npz(path)
        files = list(arrays)
        unknown = sorted(set(files) - set(KEYS))
        if unknown:
            raise RsclvizError(f"{src}: unknown key(s) {unknown}; allowed: {list(KEYS)}")
        missing = [k for k in REQUIRED if k not in files]
        if missing:
            raise RsclvizError(f"{src}: missing required key(s) {missing}")
        meta = arrays.pop("meta", None)
        if meta is not None:
            if meta.dtype.kind != "U" or meta.ndim != 0:
                raise RsclvizError(f"{src}: key 'meta': expected a 0-d JSON string, got {meta.dtype} {meta.shape}")
            meta = str(meta)
        return cls(**arrays, meta=meta or {}, source=src)


def parse_meta(text: str | None) -> dict:
    """A bundle's `meta` given as JSON text or as "@FILE" (a JSON file): the object, or
    RsclvizError naming `meta` (or the file) and what is wrong."""
    if not text:
        return {}
    where = "meta"
    if text.startswith("@"):
        path = Path(text[1:])
        where = str(path)
        if not path.is_file():
            raise RsclvizError(f"{path}: no such file (meta @FILE)" if not path.exists()
                               else f"{path}: not a regular file (meta @FILE)")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise RsclvizError(f"{path}: cannot read meta ({getattr(e, 'strerror', None) or e})") from None
    return parse_json_object(text, where)


def _check_frames(episode: np.ndarray, frame: np.ndarray, src: str) -> None:
    """Frames must be strictly increasing within each episode (in order of appearance)."""
    order = np.argsort(episode, kind="stable")
    ep, fr = episode[order], frame[order]
    same = ep[1:] == ep[:-1]
    bad = same & (fr[1:] <= fr[:-1])
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise RsclvizError(f"{src}key 'frame': not strictly increasing within episode {ep[i]} "
                           f"(frame {fr[i + 1]} after {fr[i]})")


def _check_constant_per_episode(name: str, lab: np.ndarray, episode: np.ndarray, src: str) -> None:
    order = np.argsort(episode, kind="stable")
    ep, lb = episode[order], lab[order]
    bad = (ep[1:] == ep[:-1]) & (lb[1:] != lb[:-1])
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise RsclvizError(f"{src}key '{name}': changes within episode {ep[i]} ({lb[i]!r} -> {lb[i + 1]!r})")
