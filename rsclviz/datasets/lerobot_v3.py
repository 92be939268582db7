"""Writer of LeRobot v3.0 datasets (readable by `lerobot.datasets.LeRobotDataset` >= 0.4).

Layout written under `root` (E episodes, N frames in all):
    meta/info.json                              version, fps, features, path templates, totals
    meta/stats.json                             per-feature stats (see `rsclviz.datasets.stats`)
    meta/tasks.parquet                          task strings (pandas index `task`) -> task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode: length, tasks, where its
                                                frames are, per-episode stats
    data/chunk-CCC/file-FFF.parquet             frames, one row group per episode; a new file
                                                starts once a file reaches data_files_size_in_mb
    meta/rsclviz.json                           dataset meta, Episode.meta list, cameras, names
    meta/modality.json                          GR00T-style state/action slices and camera keys
Frame columns: the numeric features (shape [D] -> fixed-size list, [1] -> scalar), one image
struct column `observation.images.<camera>` per camera (PNG bytes), then timestamp,
frame_index, episode_index, index, task_index.

Episodes are streamed: one episode is in memory at a time (plus the numeric values kept for the
exact quantiles, a few KB per episode). Everything is written to a temporary directory next to
`root` and renamed at the end, so a failure leaves no `root` behind.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rsclviz import __version__
from rsclviz.datasets.episode import IMAGE_PREFIX, Episode
from rsclviz.datasets.images import image_column
from rsclviz.datasets.layout import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    EPISODES_PATH,
    INFO_PATH,
    MODALITY_PATH,
    RSCLVIZ_META_PATH,
    STANDARD_FEATURES,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_FILES_SIZE_IN_MB,
    VIDEO_PATH,
    arrow_type,
    hf_schema_metadata,
    image_spec,
    next_chunk_file,
    numeric_spec,
)
from rsclviz.datasets.modality import check_modality, default_modality
from rsclviz.datasets.stats import ImageAccumulator, NumericAccumulator, to_json
from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_dir

RSCLVIZ_META_FORMAT = 1


def write_dataset(root: str | os.PathLike, episodes: Iterable[Episode], *, fps: int,
                  robot_type: str = "rsclviz_arm7",
                  feature_names: dict[str, list[str]] | None = None,
                  dataset_meta: dict | None = None, modality: dict | None = None,
                  progress: bool = True, overwrite: bool = False,
                  data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB) -> None:
    """Write `episodes` (indices 0..E-1, in order) as a LeRobot v3.0 dataset at `root`.

    - `episodes`: any iterable of `Episode`; consumed once, one episode in memory at a time.
      All episodes must have the same feature keys/dtypes/widths and cameras/resolutions.
      Features are [T] (stored as scalars) or [T, D]; a [T, 1] feature is stored as a scalar and
      reads back as [T] (LeRobot's shape-[1] convention). Images are uint8 [T, H, W, 3].
    - `feature_names`: element names per feature key (`info.json` "names"; length D).
    - `dataset_meta`: JSON-serialisable dataset-level metadata, stored in meta/rsclviz.json
      with the per-episode `Episode.meta` list.
    - `modality`: GR00T modality.json contents; default: derived from `feature_names`.
    - `overwrite`: replace an existing `root` (otherwise an existing non-empty `root` is an
      error); the old dataset is only removed once the new one is complete.
    - `data_files_size_in_mb`: a new data parquet file starts when the current one reaches this
      (uncompressed) size, as in LeRobot.
    Raises `RsclvizError` (one line naming `root`) on inconsistent episodes; nothing is left.
    """
    root = Path(root)
    if not isinstance(fps, int) or isinstance(fps, bool) or fps <= 0:
        raise RsclvizError(f"{root}: fps must be a positive integer, got {fps!r}")
    if root.is_file() or (root.is_dir() and any(root.iterdir()) and not overwrite):
        raise RsclvizError(f"{root}: already exists (pass overwrite=True to replace it)")
    with atomic_dir(root) as tmp:
        writer = _Writer(tmp, root, fps=fps, feature_names=feature_names,
                         data_files_size_in_mb=data_files_size_in_mb)
        items: Iterable[Episode] = episodes
        if progress:  # rich is imported only for the bar: without it the datasets package
            # also loads in a bare environment (tests/lerobot_check.py runs in lerobot's venv)
            from rsclviz.progress import track

            total = len(episodes) if hasattr(episodes, "__len__") else None  # type: ignore
            items = track(episodes, "writing dataset", total=total)
        for ep in items:
            writer.add(ep)
        writer.finish(robot_type=robot_type, dataset_meta=dataset_meta, modality=modality)


class _Writer:
    """Accumulates episodes into the data parquet file(s) and the metadata of a v3.0 dataset."""

    def __init__(self, tmp: Path, root: Path, *, fps: int,
                 feature_names: dict[str, list[str]] | None, data_files_size_in_mb: float):
        self.tmp, self.root, self.fps = tmp, root, fps
        self.feature_names = {k: [str(n) for n in v] for k, v in (feature_names or {}).items()}
        self.max_file_bytes = float(data_files_size_in_mb) * 1024 * 1024
        self.features: dict[str, dict[str, Any]] = {}  # info.json specs, user features first
        self.cameras: list[str] = []
        self.schema: pa.Schema | None = None
        self.tasks: dict[str, int] = {}
        self.episode_rows: list[dict[str, Any]] = []
        self.episode_meta: list[dict[str, Any]] = []
        self.accumulators: dict[str, NumericAccumulator | ImageAccumulator] = {}
        self.num_frames = 0
        self.chunk_index, self.file_index = 0, 0
        self.file_bytes = 0.0  # arrow size of the episodes in the current data file
        self.pq_writer: pq.ParquetWriter | None = None

    # -- per episode -------------------------------------------------------------------------
    def add(self, ep: Episode) -> None:
        k = len(self.episode_rows)
        if not isinstance(ep, Episode):
            raise RsclvizError(f"{self.root}: item {k} is a {type(ep).__name__}, not an Episode")
        where = f"{self.root}: episode {ep.index}"
        if ep.index != k:
            raise RsclvizError(f"{where}: episode indices must be 0..E-1 in order, expected {k}")
        try:
            ep.check()
        except ValueError as e:
            raise RsclvizError(f"{self.root}: {e}") from None
        if not isinstance(ep.task, str) or not ep.task:
            raise RsclvizError(f"{where}: task must be a non-empty string")
        t = ep.length
        if t == 0:
            raise RsclvizError(f"{where}: has no frames")
        try:
            json.dumps(ep.meta, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise RsclvizError(f"{where}: meta is not JSON-serialisable ({e})") from None
        if self.schema is None:
            self._define_schema(ep)
        self._check_like_first(ep, where)

        task_index = self.tasks.setdefault(ep.task, len(self.tasks))
        table = self._episode_table(ep, task_index)
        self._write_table(table)

        ep_stats = {}
        for key in self.features:
            acc = self.accumulators[key]
            if key in STANDARD_FEATURES:
                ep_stats[key] = acc.add(table.column(key).to_numpy())
            elif isinstance(acc, ImageAccumulator):
                ep_stats[key] = acc.add(ep.images[key[len(IMAGE_PREFIX):]])
            else:
                ep_stats[key] = acc.add(ep.features[key])
        row: dict[str, Any] = {
            "episode_index": k,
            "tasks": [ep.task],
            "length": t,
            "data/chunk_index": self.chunk_index,
            "data/file_index": self.file_index,
            "dataset_from_index": self.num_frames,
            "dataset_to_index": self.num_frames + t,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        for key, stats in ep_stats.items():  # LeRobot's flattened "stats/<feature>/<stat>"
            for name, value in to_json(stats).items():
                row[f"stats/{key}/{name}"] = value
        self.episode_rows.append(row)
        # keyed by episode index, so that readers match entries to episodes by index, not by
        # list position (datasets get filtered and re-indexed by other tools)
        self.episode_meta.append({**(ep.meta or {}), "episode_index": int(ep.index)})
        self.num_frames += t

    def _define_schema(self, ep: Episode) -> None:
        """Feature specs and the arrow schema, from the first episode."""
        unknown = set(self.feature_names) - set(ep.features)
        if unknown:
            raise RsclvizError(f"{self.root}: feature_names has keys that are not features: "
                               f"{sorted(unknown)}")
        for key, arr in ep.features.items():
            if key in STANDARD_FEATURES or key.startswith(IMAGE_PREFIX) or "/" in key or not key:
                raise RsclvizError(f"{self.root}: feature key {key!r} is reserved or invalid "
                                   "(no '/', not a standard column, not observation.images.*)")
            if arr.ndim not in (1, 2) or arr.dtype.kind not in "biuf":
                raise RsclvizError(f"{self.root}: feature {key!r} must be numeric [T] or [T, D], "
                                   f"got {arr.dtype} {arr.shape}")
            width = None if arr.ndim == 1 or arr.shape[1] == 1 else int(arr.shape[1])
            names = self.feature_names.get(key)
            if names is not None and len(names) != (width or 1):
                raise RsclvizError(f"{self.root}: feature_names[{key!r}] has {len(names)} names "
                                   f"for width {width or 1}")
            self.features[key] = numeric_spec(arr.dtype, width, names)
            self.accumulators[key] = NumericAccumulator()
        for cam, frames in ep.images.items():
            if not cam or "/" in cam:
                raise RsclvizError(f"{self.root}: invalid camera name {cam!r}")
            self.cameras.append(cam)
            self.features[IMAGE_PREFIX + cam] = image_spec(frames.shape[1], frames.shape[2])
            self.accumulators[IMAGE_PREFIX + cam] = ImageAccumulator()
        for key, spec in STANDARD_FEATURES.items():
            self.features[key] = dict(spec)
            self.accumulators[key] = NumericAccumulator()
        fields = [pa.field(key, arrow_type(spec)) for key, spec in self.features.items()]
        self.schema = pa.schema(fields, metadata=hf_schema_metadata(self.features))

    def _check_like_first(self, ep: Episode, where: str) -> None:
        keys = [k for k in self.features if k not in STANDARD_FEATURES
                and not k.startswith(IMAGE_PREFIX)]
        if sorted(ep.features) != sorted(keys):
            raise RsclvizError(f"{where}: features {sorted(ep.features)} differ from episode 0's "
                               f"{sorted(keys)}")
        for key in keys:
            spec, arr = self.features[key], ep.features[key]
            width = 1 if arr.ndim == 1 else int(np.prod(arr.shape[1:]))
            if arr.dtype.name != spec["dtype"] or arr.ndim > 2 or width != spec["shape"][0]:
                raise RsclvizError(f"{where}: feature {key!r} is {arr.dtype} {arr.shape}, "
                                   f"episode 0 had {spec['dtype']} width {spec['shape'][0]}")
            if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
                raise RsclvizError(f"{where}: feature {key!r} contains NaN or inf")
        if sorted(ep.images) != sorted(self.cameras):
            raise RsclvizError(f"{where}: cameras {sorted(ep.images)} differ from episode 0's "
                               f"{sorted(self.cameras)}")
        for cam in self.cameras:
            h, w = self.features[IMAGE_PREFIX + cam]["shape"][:2]
            if ep.images[cam].shape[1:3] != (h, w):
                raise RsclvizError(f"{where}: camera {cam!r} is {ep.images[cam].shape[2]}x"
                                   f"{ep.images[cam].shape[1]}, episode 0's was {w}x{h}")

    def _episode_table(self, ep: Episode, task_index: int) -> pa.Table:
        t = ep.length
        frame_index = np.arange(t, dtype=np.int64)
        columns: dict[str, pa.Array] = {}
        for key, spec in self.features.items():
            if key in STANDARD_FEATURES:
                continue
            if spec["dtype"] == "image":
                columns[key] = image_column(ep.images[key[len(IMAGE_PREFIX):]])
                continue
            arr = np.ascontiguousarray(ep.features[key])
            if spec["shape"] == [1]:
                columns[key] = pa.array(arr.reshape(t))
            else:
                columns[key] = pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)),
                                                                 spec["shape"][0])
        columns["timestamp"] = pa.array((frame_index / self.fps).astype(np.float32))
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(t, ep.index, dtype=np.int64))
        columns["index"] = pa.array(self.num_frames + frame_index)
        columns["task_index"] = pa.array(np.full(t, task_index, dtype=np.int64))
        return pa.Table.from_arrays([columns[f.name] for f in self.schema], schema=self.schema)

    def _write_table(self, table: pa.Table) -> None:
        """Append one episode as one row group, starting a new file when this one is full."""
        if self.pq_writer is not None and self.file_bytes + table.nbytes > self.max_file_bytes:
            self.pq_writer.close()
            self.pq_writer = None
            self.chunk_index, self.file_index = next_chunk_file(self.chunk_index, self.file_index)
        if self.pq_writer is None:
            path = self.tmp / DATA_PATH.format(chunk_index=self.chunk_index,
                                               file_index=self.file_index)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.pq_writer = pq.ParquetWriter(path, self.schema, compression="snappy")
            self.file_bytes = 0.0
        self.pq_writer.write_table(table, row_group_size=max(1, table.num_rows))
        self.file_bytes += table.nbytes

    # -- metadata ----------------------------------------------------------------------------
    def finish(self, *, robot_type: str, dataset_meta: dict | None, modality: dict | None) -> None:
        if self.pq_writer is None:
            raise RsclvizError(f"{self.root}: no episodes to write")
        self.pq_writer.close()
        meta = self.tmp / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        num_episodes = len(self.episode_rows)
        widths = {k: s["shape"][0] for k, s in self.features.items()
                  if s["dtype"] != "image" and k not in STANDARD_FEATURES}
        if modality is None:
            modality = default_modality(widths, self.feature_names, self.cameras)
        check_modality(modality, widths, f"{self.root}: modality")
        try:
            rsclviz_meta = {
                "format": "rsclviz", "format_version": RSCLVIZ_META_FORMAT,
                "rsclviz_version": __version__,
                "dataset": dataset_meta or {},
                "cameras": list(self.cameras),
                "feature_names": self.feature_names,
                "episodes": self.episode_meta,
            }
            _dump_json(self.tmp / RSCLVIZ_META_PATH, rsclviz_meta)
            _dump_json(self.tmp / MODALITY_PATH, modality)
        except (TypeError, ValueError) as e:
            raise RsclvizError(f"{self.root}: dataset_meta/modality is not JSON-serialisable "
                               f"({e})") from None
        _write_tasks(self.tmp / TASKS_PATH, list(self.tasks))
        episodes_path = self.tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episode_rows), episodes_path, compression="snappy")
        stats = {k: to_json(self.accumulators[k].result()) for k in self.features}
        _dump_json(self.tmp / STATS_PATH, stats)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": num_episodes,
            "total_frames": self.num_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": _json_number(self.max_file_bytes / (1024 * 1024)),
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{num_episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": self.features,
        }
        _dump_json(self.tmp / INFO_PATH, info)


def _json_number(x: float) -> int | float:
    return int(x) if math.isfinite(x) and float(x).is_integer() else x


def _dump_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4, allow_nan=False, ensure_ascii=False) + "\n")


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas would write `DataFrame({"task_index": ...}, index=tasks)`.

    LeRobot reads it with `pd.read_parquet` and takes a frame's task string from the *index*
    (`tasks.iloc[task_index].name`). pandas only rebuilds that index from the "pandas" schema
    metadata, which pyarrow alone does not write for a plain table: it is written here by hand
    (index column `task` stored last, as pandas does).
    """
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        # the pandas release whose metadata layout this mirrors (pandas itself does not read it)
        "pandas_version": "2.2.0",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "task": pa.array(tasks, pa.string())}, schema=schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
