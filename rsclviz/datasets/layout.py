"""LeRobot on-disk layout: paths, standard columns and the `info.json` feature specs.

A feature spec is LeRobot's `{"dtype": str, "shape": [..], "names": [..] | None}`:
- numeric per-frame value of shape [D] -> dtype e.g. "float32", shape [D]; shape [1] means a
  scalar column (LeRobot stores shape-[1] features as plain scalars, not length-1 lists);
- camera frames -> dtype "image" (PNG bytes in the parquet) or "video" (mp4 files),
  shape [H, W, 3], names ["height", "width", "channels"] (1 or 4 channels are read too,
  decoded to RGB).
"""

from __future__ import annotations

import json
import os
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import pyarrow as pa

from rsclviz.errors import RsclvizError
from rsclviz.io import one_line

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk directory (LeRobot default)
DATA_FILES_SIZE_IN_MB = 100  # LeRobot's default size at which a new data file is started
VIDEO_FILES_SIZE_IN_MB = 200  # recorded in info.json for LeRobot; rsclviz writes no videos

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
RSCLVIZ_META_PATH = "meta/rsclviz.json"
MODALITY_PATH = "meta/modality.json"
V2_EPISODES_PATH = "meta/episodes.jsonl"
V2_TASKS_PATH = "meta/tasks.jsonl"

CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"

# Columns LeRobot adds to every frame, in LeRobot's order (they come after the user features).
STANDARD_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
CAMERA_DTYPES = ("image", "video")
CAMERA_CHANNELS = (1, 3, 4)  # grey or depth, RGB, RGBA: decoded to RGB
IMAGE_NAMES = ["height", "width", "channels"]
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def next_chunk_file(chunk_index: int, file_index: int) -> tuple[int, int]:
    """The (chunk, file) pair after this one: `CHUNKS_SIZE` files per chunk directory."""
    if file_index + 1 >= CHUNKS_SIZE:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def numeric_spec(dtype: np.dtype, width: int | None, names: list[str] | None) -> dict[str, Any]:
    """Spec of a numeric feature; `width` None means one scalar per frame (shape [1])."""
    return {"dtype": np.dtype(dtype).name, "shape": [1 if width is None else int(width)], "names": names}


def image_spec(height: int, width: int) -> dict[str, Any]:
    return {"dtype": "image", "shape": [int(height), int(width), 3], "names": list(IMAGE_NAMES)}


def is_scalar(spec: dict[str, Any]) -> bool:
    return list(spec["shape"]) == [1]


def camera_hw(spec: dict[str, Any]) -> tuple[int, int]:
    """(H, W) of a camera feature; `names` tells channel-first [3, H, W] specs from [H, W, 3]."""
    shape = [int(s) for s in spec["shape"]]
    names = spec.get("names")
    if isinstance(names, list) and len(names) == 3 and names[0] in ("channels", "channel", "c"):
        return shape[1], shape[2]
    return shape[0], shape[1]


def arrow_type(spec: dict[str, Any]) -> pa.DataType:
    """Arrow type LeRobot/`datasets` use for a feature: scalar, fixed-size list or image struct."""
    if spec["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    value = pa.from_numpy_dtype(np.dtype(spec["dtype"]))
    if is_scalar(spec):
        return value
    return pa.list_(value, int(spec["shape"][0]))


def hf_feature(spec: dict[str, Any]) -> dict[str, Any]:
    """The Hugging Face `datasets` (>= 4) feature description of one column.

    `datasets` stores these under the `huggingface` key of the parquet schema metadata; with it,
    a plain `datasets.load_dataset("parquet", ...)` decodes the image structs as images.
    """
    if spec["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": spec["dtype"], "_type": "Value"}
    if is_scalar(spec):
        return value
    return {"feature": value, "length": int(spec["shape"][0]), "_type": "List"}


def hf_schema_metadata(features: dict[str, dict[str, Any]]) -> dict[bytes, bytes]:
    feats = {key: hf_feature(spec) for key, spec in features.items() if spec["dtype"] != "video"}
    return {b"huggingface": json.dumps({"info": {"features": feats}}).encode()}


MAX_FEATURE_ELEMENTS = 1 << 26  # per frame and feature (a 4096 x 4096 x 4 image is 1 << 26)


def check_features(features: Any, where: str) -> None:
    """info.json's 'features': every spec an object with a string dtype and a shape of positive
    integers (at most MAX_FEATURE_ELEMENTS elements per frame); camera features ("image",
    "video") are [H, W, C] or, with names starting "channels", [C, H, W], C one of
    CAMERA_CHANNELS (frames are decoded to RGB whatever C is). Raises RsclvizError."""
    if not isinstance(features, dict):
        raise RsclvizError(f"{where}: 'features' must map keys to {{dtype, shape}}")
    for key, spec in features.items():
        if not isinstance(spec, dict) or not isinstance(spec.get("dtype"), str) or "shape" not in spec:
            raise RsclvizError(f"{where}: feature {key!r} needs a string 'dtype' and a 'shape'")
        shape = spec["shape"]
        if not isinstance(shape, list) or not shape or not all(
                isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape):
            raise RsclvizError(f"{where}: feature {key!r} shape must be a list of positive "
                               f"integers, got {shape!r}")
        if int(np.prod(shape, dtype=object)) > MAX_FEATURE_ELEMENTS:
            raise RsclvizError(f"{where}: feature {key!r} shape {shape} has more than "
                               f"{MAX_FEATURE_ELEMENTS} elements per frame (the limit)")
        if spec["dtype"] in CAMERA_DTYPES:
            if len(shape) != 3:
                raise RsclvizError(f"{where}: camera feature {key!r} shape must be [height, width, "
                                   f"channels] (or [channels, height, width]), got {shape}")
            names = spec.get("names")
            first = isinstance(names, list) and len(names) == 3 and names[0] in ("channels", "channel", "c")
            if (shape[0] if first else shape[2]) not in CAMERA_CHANNELS:
                raise RsclvizError(f"{where}: camera feature {key!r} shape {shape} has "
                                   f"{shape[0] if first else shape[2]} channels, not 1 (grey, "
                                   "depth), 3 (RGB) or 4 (RGBA)")
        elif spec["dtype"] != "string":
            try:
                np.dtype(spec["dtype"])
            except TypeError:
                raise RsclvizError(f"{where}: feature {key!r} has unknown dtype {spec['dtype']!r}") from None


def inside_root(root: Path, relative: str, where: str) -> Path:
    """`root / relative` for a path a dataset names (a formatted info.json template, an image
    path): refused (RsclvizError naming `where`) when it is absolute or, normalised, climbs out
    with a `..` part. The check is lexical: symlinks inside the dataset may point anywhere (the
    Hugging Face hub cache links snapshots/<rev>/ files to ../../blobs/<sha>; data or videos
    folders may be links to another disk)."""
    rel = str(relative)
    if os.path.isabs(rel) or PurePosixPath(rel).is_absolute() or ".." in Path(os.path.normpath(rel)).parts:
        raise RsclvizError(f"{where}: {rel} points outside the dataset root {root} (absolute, or "
                           "climbing out with '..'); refusing to read it")
    return root / rel


def read_json(path: Path) -> Any:
    """Load a JSON file; a missing or malformed file is a one-line `RsclvizError`."""
    if not path.is_file():
        raise RsclvizError(f"{path}: missing file")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise RsclvizError(f"{path}: not valid JSON ({one_line(e) or 'nested too deeply'})") from None


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Load a JSON-lines file (one object per non-empty line)."""
    if not path.is_file():
        raise RsclvizError(f"{path}: missing file")
    rows = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise RsclvizError(f"{path}: cannot read ({e})") from None
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as e:
            raise RsclvizError(f"{path}: line {n} is not valid JSON ({e})") from None
        if not isinstance(row, dict):
            raise RsclvizError(f"{path}: line {n} is not a JSON object")
        rows.append(row)
    return rows
