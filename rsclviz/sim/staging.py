"""The staging folder that makes generation resumable.

`OUT.partial/` (next to the output dataset) holds `args.json` (the arguments that determine the
contents) and one `episode_NNNNNN.npz` per finished episode, each written atomically by the
worker that made it. A restarted run with the same arguments only makes the missing episodes;
different arguments are refused. Once all are present the dataset is assembled from them and
the folder is removed.

Episode file contents: `index`, `task`, `meta` (JSON text), `f:<feature>` arrays and
`i:<camera>` uint8 [T, H, W, 3] images.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from rsclviz.datasets.episode import Episode
from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path, write_json

ARGS_FILE = "args.json"


def staging_dir(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def episode_path(stage: Path, index: int) -> Path:
    return stage / f"episode_{index:06d}.npz"


def open_stage(stage: Path, args: dict[str, Any]) -> list[int]:
    """Create the folder (or reuse one made with the same `args`); returns the finished indices."""
    args_path = stage / ARGS_FILE
    if stage.exists():
        try:
            old = json.loads(args_path.read_text())
        except (OSError, ValueError):
            raise RsclvizError(f"{stage}: staging folder without a readable {ARGS_FILE}; "
                               f"delete it to start over") from None
        if old != args:
            diff = sorted(k for k in set(old) | set(args) if old.get(k) != args.get(k))
            k = diff[0]
            raise RsclvizError(f"{stage}: holds an unfinished run with different arguments "
                               f"({k}: {old.get(k)!r} there, {args.get(k)!r} now); rerun with the "
                               f"same arguments to resume it, or delete the folder")
        for tmp in stage.glob(".episode_*"):  # left by a killed worker mid-write
            tmp.unlink(missing_ok=True)
    else:
        stage.mkdir(parents=True)
        write_json(args_path, args)
    return finished(stage)


def finished(stage: Path) -> list[int]:
    """Indices of the episodes already staged."""
    out = []
    for p in stage.glob("episode_*.npz"):
        try:
            out.append(int(p.stem.split("_")[1]))
        except (IndexError, ValueError):
            continue
    return sorted(out)


def save_episode(stage: Path, ep: Episode) -> Path:
    """Atomically write one episode (uncompressed: staging is short-lived and fast to read)."""
    path = episode_path(stage, ep.index)
    arrays: dict[str, np.ndarray] = {"index": np.array(ep.index), "task": np.array(ep.task),
                                     "meta": np.array(json.dumps(ep.meta, allow_nan=False))}
    arrays.update({f"f:{k}": v for k, v in ep.features.items()})
    arrays.update({f"i:{k}": v for k, v in ep.images.items()})
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)
    return path


def load_episode(stage: Path, index: int) -> Episode:
    """Read a staged episode back."""
    path = episode_path(stage, index)
    try:
        with np.load(path, allow_pickle=False) as z:
            features = {k[2:]: z[k] for k in z.files if k.startswith("f:")}
            images = {k[2:]: z[k] for k in z.files if k.startswith("i:")}
            ep = Episode(index=int(z["index"]), task=str(z["task"]), features=features, images=images,
                         meta=json.loads(str(z["meta"])))
    except (OSError, ValueError, KeyError) as e:
        raise RsclvizError(f"{path}: unreadable staged episode ({e}); delete it and rerun") from None
    if ep.index != index:
        raise RsclvizError(f"{path}: holds episode {ep.index}, expected {index}")
    return ep


def load_meta(stage: Path, index: int) -> dict[str, Any]:
    """Only the metadata of a staged episode (cheap: the arrays are not read)."""
    path = episode_path(stage, index)
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"]))
    except (OSError, ValueError, KeyError) as e:
        raise RsclvizError(f"{path}: unreadable staged episode ({e}); delete it and rerun") from None


class StagedEpisodes:
    """The staged episodes 0..n-1 as a sized, streamed iterable (for the dataset writer)."""

    def __init__(self, stage: Path, n: int):
        self.stage, self.n = stage, n

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[Episode]:
        for i in range(self.n):
            yield load_episode(self.stage, i)


def remove_stage(stage: Path) -> None:
    shutil.rmtree(stage, ignore_errors=True)
