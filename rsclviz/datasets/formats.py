"""Where each episode's frames are, for LeRobot v3.0 and v2.x datasets, checked against the data.

Both layouts are reduced to one `Layout`: the task strings and, per episode, its length, the
parquet file and first row holding its frames, its global index range and its mp4 files.
- v3.0: meta/tasks.parquet, meta/episodes/*/*.parquet (dataset_from_index/dataset_to_index,
  data/chunk_index, data/file_index, videos/<key>/{chunk_index,file_index,from_timestamp});
  many episodes per data file, contiguous in the order of their global index.
- v2.0/v2.1: meta/tasks.jsonl, meta/episodes.jsonl, one parquet per episode at
  data_path.format(episode_chunk, episode_index), one mp4 per camera and episode.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rsclviz.datasets.layout import (
    EPISODES_DIR,
    INFO_PATH,
    TASKS_PATH,
    V2_EPISODES_PATH,
    V2_TASKS_PATH,
    inside_root,
    read_jsonl,
)
from rsclviz.errors import RsclvizError
from rsclviz.io import one_line

# what pyarrow raises for a damaged file: ArrowException subclasses (ArrowInvalid is a ValueError,
# ArrowIOError an OSError, ArrowMemoryError a MemoryError for a size read from corrupt metadata)
ARROW_ERRORS = (pa.ArrowException, OSError, ValueError, MemoryError, EOFError)

V3_VERSIONS = ("v3.0",)
V2_VERSIONS = ("v2.0", "v2.1")


@dataclass(frozen=True)
class EpisodeLoc:
    index: int
    length: int
    tasks: list[str]
    data_file: Path
    row_offset: int  # first row of this episode in data_file
    from_index: int  # global frame index of its first frame
    videos: dict[str, tuple[Path, float]] = field(default_factory=dict)  # key -> (mp4, start s)


@dataclass
class Layout:
    tasks: dict[int, str]
    episodes: list[EpisodeLoc]  # ordered by episode index


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """pq.read_table with one-line errors naming the file."""
    if not path.is_file():
        raise RsclvizError(f"{path}: missing file")
    try:
        return pq.read_table(path, columns=columns)
    except KeyError as e:
        raise RsclvizError(f"{path}: missing column {e}") from None
    except ARROW_ERRORS as e:
        raise RsclvizError(f"{path}: cannot read parquet ({one_line(e)})") from None


def read_schema(path: Path) -> pa.Schema:
    """pq.read_schema with one-line errors naming the file."""
    if not path.is_file():
        raise RsclvizError(f"{path}: missing file")
    try:
        return pq.read_schema(path)
    except ARROW_ERRORS as e:
        raise RsclvizError(f"{path}: cannot read parquet ({one_line(e)})") from None


def parquet_rows(path: Path) -> int:
    """The row count a parquet file's footer declares (nothing else is read)."""
    try:
        return int(pq.read_metadata(path).num_rows)
    except ARROW_ERRORS as e:
        raise RsclvizError(f"{path}: cannot read parquet ({one_line(e)})") from None


def as_int(value: Any, where: str, what: str) -> int:
    """An integer metadata value (a JSON/parquet int; integral floats accepted), else a
    one-line RsclvizError naming `where` and `what`."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return int(value)
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        return int(value)
    raise RsclvizError(f"{where}: {what} must be an integer, got {value!r}")


def _template(info: dict[str, Any], key: str, root: Path, **fields: Any) -> Path:
    template = info.get(key)
    if not isinstance(template, str):
        raise RsclvizError(f"{root / INFO_PATH}: missing {key!r} path template")
    try:
        relative = template.format(**fields)
    except (KeyError, IndexError, ValueError, AttributeError, TypeError) as e:
        raise RsclvizError(f"{root / INFO_PATH}: bad {key!r} template {template!r} ({e})") from None
    return inside_root(root, relative, f"{root / INFO_PATH}: {key!r}")


def _video_keys(info: dict[str, Any]) -> list[str]:
    return [k for k, s in info["features"].items() if s.get("dtype") == "video"]


# -- v3.0 ---------------------------------------------------------------------------------------
def _v3_tasks(root: Path) -> dict[int, str]:
    path = root / TASKS_PATH
    table = read_parquet(path)
    names = table.column_names
    if "task_index" not in names:
        raise RsclvizError(f"{path}: no 'task_index' column")
    # pandas writes the index (the task strings) as a column named after it ("task"), or as
    # "__index_level_0__" when the index was unnamed.
    text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
    if text_col is None:
        raise RsclvizError(f"{path}: no 'task' column (task strings)")
    idx = table.column("task_index").to_pylist()
    text = table.column(text_col).to_pylist()
    return {as_int(i, str(path), "task_index"): str(t) for i, t in zip(idx, text)}


def _v3_episode_table(root: Path) -> tuple[dict[str, list[Any]], Path]:
    files = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise RsclvizError(f"{root / EPISODES_DIR}: missing (no episodes parquet files)")
    parts = []
    for path in files:
        names = read_schema(path).names
        parts.append(read_parquet(path, [n for n in names if not n.startswith("stats/")]))
    try:
        table = pa.concat_tables(parts, promote_options="default")
    except ARROW_ERRORS as e:
        raise RsclvizError(f"{files[0].parent.parent}: episode files disagree ({one_line(e)})") from None
    return table.to_pydict(), files[0] if len(files) == 1 else root / EPISODES_DIR


def parse_v3(root: Path, info: dict[str, Any]) -> Layout:
    tasks = _v3_tasks(root)
    cols, ep_path = _v3_episode_table(root)
    required = ["episode_index", "length", "dataset_from_index", "dataset_to_index",
                "data/chunk_index", "data/file_index"]
    for vkey in _video_keys(info):
        required += [f"videos/{vkey}/chunk_index", f"videos/{vkey}/file_index",
                     f"videos/{vkey}/from_timestamp"]
    missing = [c for c in required if c not in cols]
    if missing:
        raise RsclvizError(f"{ep_path}: missing columns {missing}")
    n = len(cols["episode_index"])
    # Rows of one data file hold its episodes contiguously; the file's first row is the
    # smallest dataset_from_index among them.
    file_of: dict[int, Path] = {}
    file_start: dict[Path, int] = {}
    for c in required:
        if c.endswith("from_timestamp"):
            continue
        cols[c] = [as_int(v, str(ep_path), f"column {c!r}") for v in cols[c]]
    rows = sorted(range(n), key=lambda r: cols["episode_index"][r])
    for r in rows:
        path = _template(info, "data_path", root, chunk_index=cols["data/chunk_index"][r],
                         file_index=cols["data/file_index"][r])
        file_of[r] = path
        file_start[path] = min(file_start.get(path, cols["dataset_from_index"][r]),
                               cols["dataset_from_index"][r])
    episodes = []
    for r in rows:
        i, length = cols["episode_index"][r], cols["length"][r]
        start, stop = cols["dataset_from_index"][r], cols["dataset_to_index"][r]
        if stop - start != length:
            raise RsclvizError(f"{ep_path}: episode {i} has length {length} but "
                               f"dataset_from/to_index span {stop - start} frames")
        videos = {}
        for vkey in _video_keys(info):
            vpath = _template(info, "video_path", root, video_key=vkey,
                              chunk_index=cols[f"videos/{vkey}/chunk_index"][r],
                              file_index=cols[f"videos/{vkey}/file_index"][r])
            t0 = cols[f"videos/{vkey}/from_timestamp"][r]
            if isinstance(t0, bool) or not isinstance(t0, (int, float)) or not 0 <= t0 < float("inf"):
                raise RsclvizError(f"{ep_path}: episode {i} videos/{vkey}/from_timestamp must be a "
                                   f"non-negative number, got {t0!r}")
            videos[vkey] = (vpath, float(t0))
        ep_tasks = cols.get("tasks", [None] * n)[r] or []
        if not isinstance(ep_tasks, list):
            raise RsclvizError(f"{ep_path}: episode {i} 'tasks' must be a list of strings")
        episodes.append(EpisodeLoc(i, length, [str(t) for t in ep_tasks], file_of[r],
                                   start - file_start[file_of[r]], start, videos))
    return Layout(tasks, episodes)


# -- v2.x ---------------------------------------------------------------------------------------
def parse_v2(root: Path, info: dict[str, Any]) -> Layout:
    tasks_path = root / V2_TASKS_PATH
    tasks = {}
    for n, row in enumerate(read_jsonl(tasks_path), 1):
        if "task_index" not in row or "task" not in row:
            raise RsclvizError(f"{tasks_path}: line {n} needs 'task_index' and 'task'")
        tasks[as_int(row["task_index"], f"{tasks_path}: line {n}", "'task_index'")] = str(row["task"])
    ep_path = root / V2_EPISODES_PATH
    rows = read_jsonl(ep_path)
    for n, row in enumerate(rows, 1):
        if "episode_index" not in row or "length" not in row:
            raise RsclvizError(f"{ep_path}: line {n} needs 'episode_index' and 'length'")
        row["episode_index"] = as_int(row["episode_index"], f"{ep_path}: line {n}", "'episode_index'")
        row["length"] = as_int(row["length"], f"{ep_path}: line {n}", "'length'")
        if not isinstance(row.get("tasks", []), list):
            raise RsclvizError(f"{ep_path}: line {n} 'tasks' must be a list of strings")
    rows.sort(key=lambda row: row["episode_index"])
    chunks_size = as_int(info.get("chunks_size", 1000), str(root / INFO_PATH), "'chunks_size'")
    if chunks_size < 1:
        raise RsclvizError(f"{root / INFO_PATH}: 'chunks_size' must be >= 1, got {chunks_size}")
    episodes, from_index = [], 0
    for row in rows:
        i, length = row["episode_index"], row["length"]
        chunk = i // chunks_size
        data_file = _template(info, "data_path", root, episode_chunk=chunk, episode_index=i)
        videos = {vkey: (_template(info, "video_path", root, episode_chunk=chunk, video_key=vkey,
                                   episode_index=i), 0.0) for vkey in _video_keys(info)}
        episodes.append(EpisodeLoc(i, length, [str(t) for t in row.get("tasks", [])], data_file,
                                   0, from_index, videos))
        from_index += length
    return Layout(tasks, episodes)


# -- checks shared by both layouts ----------------------------------------------------------------
def verify(root: Path, info: dict[str, Any], layout: Layout, *, check_index: bool) -> None:
    """Check the data files against the episode metadata (cheap: index columns only).

    Per data file: its row count equals the frames the metadata puts in it, every non-video
    feature is a column, and each episode's rows carry its episode_index and frame_index 0..T-1
    (and, with `check_index`, the global `index` from dataset_from_index on). Video files must
    exist (they are decoded, and their frame counts checked, only when loaded).
    """
    info_path = root / INFO_PATH
    indices = [ep.index for ep in layout.episodes]
    if len(set(indices)) != len(indices):
        raise RsclvizError(f"{root}: episode indices are not unique")
    total_frames = sum(ep.length for ep in layout.episodes)
    for key, actual in (("total_episodes", len(indices)), ("total_frames", total_frames)):
        if key in info and as_int(info[key], str(info_path), repr(key)) != actual:
            raise RsclvizError(f"{info_path}: {key} is {info[key]} but the episodes metadata "
                               f"gives {actual}")
    by_file: dict[Path, list[EpisodeLoc]] = defaultdict(list)
    for ep in layout.episodes:
        by_file[ep.data_file].append(ep)
        if ep.length <= 0:
            raise RsclvizError(f"{root}: episode {ep.index} has length {ep.length}")
        for vpath, _ in ep.videos.values():
            if not vpath.is_file():
                raise RsclvizError(f"{vpath}: missing video file (episode {ep.index})")
    columns = [k for k, s in info["features"].items() if s.get("dtype") != "video"]
    for path, eps in by_file.items():
        if not path.is_file():
            raise RsclvizError(f"{path}: missing data file (episode {eps[0].index})")
        schema = read_schema(path)
        names = schema.names
        absent = [c for c in columns if c not in names]
        if absent:
            raise RsclvizError(f"{path}: missing columns {absent} listed in {INFO_PATH}")
        for c in columns:
            _check_column_type(path, c, schema.field(c).type, info["features"][c]["dtype"])
        wanted = ["episode_index", "frame_index"] + (["index"] if check_index else [])
        expected = sum(ep.length for ep in eps)
        declared = parquet_rows(path)  # checked before any column is read
        if declared != expected:
            raise RsclvizError(f"{path}: has {declared} rows but the episodes metadata "
                               f"puts {expected} frames in it")
        table = read_parquet(path, wanted)
        if table.num_rows != expected:
            raise RsclvizError(f"{path}: has {table.num_rows} rows but the episodes metadata "
                               f"puts {expected} frames in it")
        ep_col = table.column("episode_index").to_numpy()
        fr_col = table.column("frame_index").to_numpy()
        ix_col = table.column("index").to_numpy() if check_index else None
        for ep in eps:
            rows = slice(ep.row_offset, ep.row_offset + ep.length)
            if ep.row_offset < 0 or ep.row_offset + ep.length > table.num_rows:
                raise RsclvizError(f"{path}: episode {ep.index} rows {ep.row_offset}.."
                                   f"{ep.row_offset + ep.length - 1} are outside the file")
            if not (ep_col[rows] == ep.index).all():
                raise RsclvizError(f"{path}: rows {ep.row_offset}..{ep.row_offset + ep.length - 1}"
                                   f" should be episode {ep.index} but have episode_index "
                                   f"{sorted(set(ep_col[rows].tolist()))[:5]}")
            if not np.array_equal(fr_col[rows], np.arange(ep.length)):
                raise RsclvizError(f"{path}: episode {ep.index} frame_index is not "
                                   f"0..{ep.length - 1}")
            if ix_col is not None and not np.array_equal(
                    ix_col[rows], ep.from_index + np.arange(ep.length)):
                raise RsclvizError(f"{path}: episode {ep.index} index column does not run from "
                                   f"dataset_from_index {ep.from_index}")


def _check_column_type(path: Path, key: str, t: pa.DataType, dtype: str) -> None:
    """A column's arrow type must fit its info.json dtype: numbers (or lists of numbers) for
    numeric features, `struct<bytes, path>` for images."""
    if dtype == "image":
        ok = pa.types.is_struct(t) and {t.field(i).name for i in range(t.num_fields)} >= {"bytes"}
    elif dtype == "string":
        ok = True
    else:
        while pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
            t = t.value_type
        ok = pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)
    if not ok:
        raise RsclvizError(f"{path}: column {key!r} has type {t}, which does not hold the "
                           f"{dtype} values {INFO_PATH} declares")
