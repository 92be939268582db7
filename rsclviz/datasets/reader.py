"""One reader for LeRobot v3.0 and v2.x datasets (+ GR00T modality.json, + rsclviz.json).

    ds = open_dataset("data/quick")
    ds.num_episodes, ds.cameras, ds.tasks
    ep = ds.load_episode(0)                # Episode: features [T, D], images uint8 [T, H, W, 3]
    ds.read_column("observation.state")    # float32 [N, 10] over all frames, no image decoding
    ds.slice("state", "eef_pos")           # [N, 3], a named modality.json slice
    for frame in ds.iter_frames(): ...     # per-frame dicts

Camera frames may be PNG/JPEG structs inside the parquet ("image" features) or mp4 files
("video" features, decoded with PyAV). `open_dataset` checks the metadata against the data
files (row counts, episode_index, frame_index 0..T-1, files present) so that a broken dataset
fails early with one line naming the file; mp4 files are decoded and checked when loaded.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rsclviz.datasets.episode import IMAGE_PREFIX, Episode
from rsclviz.datasets.formats import (
    V2_VERSIONS,
    V3_VERSIONS,
    EpisodeLoc,
    Layout,
    parse_v2,
    parse_v3,
    ARROW_ERRORS,
    read_parquet,
    verify,
)
from rsclviz.datasets.images import decode_image_column
from rsclviz.datasets.layout import (
    CAMERA_DTYPES,
    INFO_PATH,
    MODALITY_PATH,
    RSCLVIZ_META_PATH,
    STANDARD_FEATURES,
    STATS_PATH,
    camera_hw,
    check_features,
    read_json,
)
from rsclviz.datasets.modality import check_modality, resolve_slice
from rsclviz.datasets.video import decode_frames
from rsclviz.errors import RsclvizError
from rsclviz.io import one_line


def open_dataset(path: str | os.PathLike) -> "Dataset":
    """Open a LeRobot v3.0 / v2.0 / v2.1 dataset directory (raises `RsclvizError` if broken)."""
    root = Path(path)
    if not root.is_dir():
        raise RsclvizError(f"{root}: not a directory" if root.exists() else f"{root}: no such dataset")
    info = read_json(root / INFO_PATH)
    if not isinstance(info, dict):
        raise RsclvizError(f"{root / INFO_PATH}: must be a JSON object")
    version = info.get("codebase_version")
    for key in ("fps", "features"):
        if key not in info:
            raise RsclvizError(f"{root / INFO_PATH}: missing {key!r}")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < float("inf"):
        raise RsclvizError(f"{root / INFO_PATH}: fps must be a positive number, got {fps!r}")
    check_features(info["features"], str(root / INFO_PATH))
    if version in V3_VERSIONS:
        layout = parse_v3(root, info)
    elif version in V2_VERSIONS:
        layout = parse_v2(root, info)
    else:
        raise RsclvizError(f"{root / INFO_PATH}: unknown codebase_version {version!r} "
                           f"(rsclviz reads {', '.join(V2_VERSIONS + V3_VERSIONS)})")
    verify(root, info, layout, check_index=version in V3_VERSIONS)
    return Dataset(root, str(version), info, layout)


class Dataset:
    """An opened LeRobot dataset; see the module docstring. Episodes are addressed by index."""

    def __init__(self, root: Path, version: str, info: dict[str, Any], layout: Layout):
        self.root = root
        self.version = version
        self.info = info
        self.fps = int(info["fps"]) if float(info["fps"]).is_integer() else float(info["fps"])
        self._layout = layout
        self._episodes: dict[int, EpisodeLoc] = {ep.index: ep for ep in layout.episodes}
        features = info["features"]
        self._camera_keys = {
            (k[len(IMAGE_PREFIX):] if k.startswith(IMAGE_PREFIX) else k): k
            for k, s in features.items() if s["dtype"] in CAMERA_DTYPES}
        self.feature_keys = [k for k, s in features.items() if s["dtype"] not in CAMERA_DTYPES
                             and s["dtype"] != "string" and k not in STANDARD_FEATURES]
        self._episode_meta: dict[int, dict[str, Any]] = {}
        self.meta: dict[str, Any] = self._load_rsclviz_meta()
        self.modality: dict[str, Any] | None = self._load_modality()
        self._row_groups: dict[Path, np.ndarray] = {}

    # -- description ------------------------------------------------------------------------
    @property
    def features(self) -> dict[str, dict[str, Any]]:
        """info.json feature specs (dtype, shape, names) by key."""
        return self.info["features"]

    @property
    def num_episodes(self) -> int:
        return len(self._layout.episodes)

    @property
    def num_frames(self) -> int:
        return sum(ep.length for ep in self._layout.episodes)

    @property
    def episode_indices(self) -> list[int]:
        return [ep.index for ep in self._layout.episodes]

    @property
    def cameras(self) -> list[str]:
        """Short camera names; the feature key is `camera_key(name)` ("observation.images.<name>")."""
        return list(self._camera_keys)

    def camera_key(self, camera: str) -> str:
        if camera not in self._camera_keys:
            raise RsclvizError(f"{self.root}: no camera {camera!r} (have {self.cameras})")
        return self._camera_keys[camera]

    def camera_resolution(self, camera: str) -> tuple[int, int]:
        """(H, W) of a camera, from info.json."""
        return camera_hw(self.features[self.camera_key(camera)])

    @property
    def tasks(self) -> list[str]:
        """Task strings in task_index order."""
        return [self._layout.tasks[i] for i in sorted(self._layout.tasks)]

    @property
    def stats(self) -> dict[str, Any] | None:
        """meta/stats.json (LeRobot feature statistics) or None when absent."""
        path = self.root / STATS_PATH
        return read_json(path) if path.is_file() else None

    def episode_length(self, i: int) -> int:
        return self._loc(i).length

    def episode_tasks(self, i: int) -> list[str]:
        return list(self._loc(i).tasks)

    def episode_meta(self, i: int) -> dict[str, Any]:
        """The Episode.meta that rsclviz stored for episode i ({} for other datasets).

        Entries are matched by their "episode_index" (older datasets without it: by position)."""
        loc = self._loc(i)
        return dict(self._episode_meta.get(loc.index, {}))

    # -- data -------------------------------------------------------------------------------
    def load_episode(self, i: int, images: bool = True, cameras: list[str] | None = None,
                     frames: Sequence[int] | None = None) -> Episode:
        """Episode i: features [T] / [T, D] (as in info.json), images uint8 [T, H, W, 3].

        `frames` (frame indices): decode only those images, so images[cam] is [len(frames), H, W, 3]
        in that order (features stay [T]; such an Episode is for reading, not for writing back);
        PNG frames not asked for are never decoded."""
        loc = self._loc(i)
        if frames is not None:
            frames = np.asarray(frames, dtype=np.int64).reshape(-1)
            bad = frames[(frames < 0) | (frames >= loc.length)]
            if len(bad):
                raise RsclvizError(f"{self.root}: episode {loc.index} has {loc.length} frames, "
                                   f"asked for frame {int(bad[0])}")
        features, frames, task_index = self._read_episode(loc, images, cameras, frames)
        task = (loc.tasks[0] if loc.tasks else
                self._layout.tasks.get(int(task_index[0]), "") if len(task_index) else "")
        return Episode(index=loc.index, task=task, features=features, images=frames,
                       meta=self.episode_meta(loc.index))

    def iter_frames(self, episodes: list[int] | None = None, images: bool = True,
                    cameras: list[str] | None = None) -> Iterator[dict[str, Any]]:
        """Per frame: {episode_index, frame_index, index (global), timestamp (frame_index / fps),
        task, <feature keys>: [D] or scalar, "images": {camera: uint8 [H, W, 3]}}.

        One episode is decoded at a time; `images=False` skips all image decoding."""
        for i in (self.episode_indices if episodes is None else episodes):
            loc = self._loc(i)
            features, frames, task_index = self._read_episode(loc, images, cameras)
            for t in range(loc.length):
                item: dict[str, Any] = {
                    "episode_index": loc.index,
                    "frame_index": t,
                    "index": loc.from_index + t,
                    "timestamp": t / self.fps,
                    "task": self._layout.tasks.get(int(task_index[t]), ""),
                }
                for key, arr in features.items():
                    item[key] = arr[t]
                item["images"] = {cam: arr[t] for cam, arr in frames.items()}
                yield item

    def read_column(self, key: str) -> np.ndarray:
        """A numeric feature (or standard column) over all frames in episode order: [N] / [N, D]."""
        spec = self.features.get(key)
        if spec is None or spec["dtype"] in CAMERA_DTYPES or spec["dtype"] == "string":
            raise RsclvizError(f"{self.root}: no numeric feature {key!r} "
                               f"(have {self.feature_keys + list(STANDARD_FEATURES)})")
        cache: dict[Path, np.ndarray] = {}
        parts = []
        for loc in self._layout.episodes:
            if loc.data_file not in cache:
                cache = {loc.data_file: _to_numpy(read_parquet(loc.data_file, [key]).column(key),
                                                  spec)}
            parts.append(cache[loc.data_file][loc.row_offset:loc.row_offset + loc.length])
        return np.concatenate(parts)

    def slice(self, group: str, name: str, episode: int | None = None) -> np.ndarray:
        """A named modality.json slice, e.g. ("state", "eef_pos") -> [N, end - start] over all
        frames, or [T, end - start] of one episode."""
        if self.modality is None:
            raise RsclvizError(f"{self.root / MODALITY_PATH}: missing file (no modality slices)")
        key, start, end = resolve_slice(self.modality, group, name, str(self.root / MODALITY_PATH))
        values = (self.read_column(key) if episode is None
                  else self._read_numeric(self._loc(episode), [key])[key])
        return values.reshape(len(values), -1)[:, start:end]

    def modality_names(self, group: str) -> list[str]:
        """Entry names of a modality.json group ("state", "action", "video", ...)."""
        return list((self.modality or {}).get(group, {}))

    # -- internals --------------------------------------------------------------------------
    def _loc(self, i: int) -> EpisodeLoc:
        try:
            return self._episodes[int(i)]
        except (KeyError, ValueError, TypeError):
            idx = self.episode_indices
            span = f"{idx[0]}..{idx[-1]}" if idx else "none"
            raise RsclvizError(f"{self.root}: no episode {i!r} (episodes {span})") from None

    def _read_rows(self, path: Path, start: int, stop: int, columns: list[str]) -> pa.Table:
        """Rows [start, stop) of a parquet file, reading only the row groups that hold them."""
        try:
            if path not in self._row_groups:
                md = pq.read_metadata(path)
                self._row_groups[path] = np.cumsum([0] + [md.row_group(g).num_rows
                                                          for g in range(md.num_row_groups)])
            bounds = self._row_groups[path]
            first = int(np.searchsorted(bounds, start, side="right")) - 1
            last = int(np.searchsorted(bounds, stop, side="left"))  # exclusive
            if first < 0 or last > len(bounds) - 1 or bounds[-1] < stop:
                raise RsclvizError(f"{path}: rows {start}..{stop - 1} are not in the file "
                                   f"({int(bounds[-1])} rows); changed since it was opened?")
            table = pq.ParquetFile(path).read_row_groups(list(range(first, last)), columns=columns)
            if table.num_rows != int(bounds[last] - bounds[first]):
                raise RsclvizError(f"{path}: row groups hold {table.num_rows} rows, the footer "
                                   f"declares {int(bounds[last] - bounds[first])}")
        except KeyError as e:
            raise RsclvizError(f"{path}: missing column {e}") from None
        except ARROW_ERRORS as e:
            if isinstance(e, RsclvizError):
                raise
            raise RsclvizError(f"{path}: cannot read parquet ({one_line(e)})") from None
        return table.slice(start - int(bounds[first]), stop - start)

    def _read_numeric(self, loc: EpisodeLoc, keys: list[str]) -> dict[str, np.ndarray]:
        table = self._read_rows(loc.data_file, loc.row_offset, loc.row_offset + loc.length, keys)
        return {k: _to_numpy(table.column(k), self.features[k]) for k in keys}

    def _read_episode(self, loc: EpisodeLoc, images: bool, cameras: list[str] | None,
                      subset: np.ndarray | None = None
                      ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
        cams = [] if not images else (self.cameras if cameras is None else list(cameras))
        keys = {cam: self.camera_key(cam) for cam in cams}
        in_parquet = [k for k in keys.values() if self.features[k]["dtype"] == "image"]
        table = self._read_rows(loc.data_file, loc.row_offset, loc.row_offset + loc.length,
                                self.feature_keys + ["task_index"] + in_parquet)
        features = {k: _to_numpy(table.column(k), self.features[k]) for k in self.feature_keys}
        task_index = table.column("task_index").to_numpy()
        frames = {}
        for cam, key in keys.items():
            if self.features[key]["dtype"] == "image":
                col = table.column(key) if subset is None else table.column(key).take(pa.array(subset))
                frames[cam] = decode_image_column(col, self.root, f"{loc.data_file} column {key}")
            else:  # a video decodes sequentially anyway: decode the episode, keep the subset
                vpath, start_s = loc.videos[key]
                video = decode_frames(vpath, loc.length, self.fps, start_s)
                frames[cam] = video if subset is None else video[subset]
        return features, frames, task_index

    def _load_rsclviz_meta(self) -> dict[str, Any]:
        path = self.root / RSCLVIZ_META_PATH
        if not path.is_file():
            return {}
        meta = read_json(path)
        if not isinstance(meta, dict):
            raise RsclvizError(f"{path}: must be a JSON object")
        self._episode_meta = self._index_episode_meta(meta.get("episodes"), path)
        return meta

    def _index_episode_meta(self, metas: Any, path: Path) -> dict[int, dict[str, Any]]:
        """rsclviz.json's per-episode entries by episode index."""
        if metas is None:
            return {}
        if not isinstance(metas, list) or not all(isinstance(m, dict) for m in metas):
            raise RsclvizError(f"{path}: 'episodes' must be a list of objects")
        if metas and all(isinstance(m.get("episode_index"), int) for m in metas):
            by_index = {m["episode_index"]: {k: v for k, v in m.items() if k != "episode_index"}
                        for m in metas}
            if len(by_index) != len(metas):
                raise RsclvizError(f"{path}: 'episodes' repeats an episode_index")
            missing = [i for i in self._episodes if i not in by_index]
            if missing:
                raise RsclvizError(f"{path}: no entry for episode(s) {missing[:5]} of the dataset")
            return by_index
        if len(metas) != self.num_episodes:  # older files: matched by position
            raise RsclvizError(f"{path}: 'episodes' has {len(metas)} entries for "
                               f"{self.num_episodes} episodes (and no episode_index to match them)")
        return {ep.index: m for ep, m in zip(self._layout.episodes, metas)}

    def _load_modality(self) -> dict[str, Any] | None:
        path = self.root / MODALITY_PATH
        if not path.is_file():
            return None
        modality = read_json(path)
        widths = {k: int(np.prod(self.features[k]["shape"])) for k in self.feature_keys}
        check_modality(modality, widths, str(path))
        return modality


def _to_numpy(column: pa.ChunkedArray | pa.Array, spec: dict[str, Any]) -> np.ndarray:
    """A numeric column of T rows -> [T] (scalar column) or [T, *shape] (list columns)."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(arr)
    if not (pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type)
            or pa.types.is_large_list(arr.type)):
        return arr.to_numpy(zero_copy_only=False)
    while (pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type)
           or pa.types.is_large_list(arr.type)):
        arr = arr.flatten()  # honours the slice offsets of `column`
    values = arr.to_numpy(zero_copy_only=False)
    shape = [int(s) for s in spec["shape"]]
    if n and values.size == n * int(np.prod(shape)):
        return values.reshape(n, *shape)
    return values.reshape(n, -1)
