"""Camera frames in parquet: PNG bytes in LeRobot's `struct<bytes: binary, path: string>` column."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from PIL import Image

from rsclviz.datasets.layout import inside_root
from rsclviz.errors import RsclvizError
from rsclviz.io import one_line

# zlib level 1: lossless like any PNG, ~2x faster to write than the default level 6 and only a
# few percent larger on rendered frames.
PNG_COMPRESS_LEVEL = 1
MAX_IMAGE_PIXELS = 1 << 24  # per camera frame (4096 x 4096): larger declared sizes are refused


def encode_png(frame: np.ndarray) -> bytes:
    """uint8 [H, W, 3] -> PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(frame, mode="RGB").save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return buf.getvalue()


def image_column(frames: np.ndarray) -> pa.StructArray:
    """uint8 [T, H, W, 3] -> the struct column LeRobot reads (bytes set, path null: embedded)."""
    data = pa.array([encode_png(f) for f in frames], type=pa.binary())
    paths = pa.nulls(len(frames), type=pa.string())
    return pa.StructArray.from_arrays([data, paths], names=["bytes", "path"])


def decode_image(data: bytes | None, path: str | None, root: Path, where: str) -> np.ndarray:
    """PNG/JPEG bytes (or, when bytes are null, a file relative to `root`) -> uint8 [H, W, 3].

    `where` names the parquet file and row for error messages.
    """
    if data is None and not path:
        raise RsclvizError(f"{where}: image has neither bytes nor path")
    if data is None:  # a file next to the data: it must stay inside the dataset
        file = inside_root(root, str(path), f"{where}: image path")
    try:
        img = Image.open(io.BytesIO(data) if data is not None else file)
        if img.width * img.height > MAX_IMAGE_PIXELS:  # checked before decoding
            raise RsclvizError(f"{where}: image of {img.width} x {img.height} pixels, more than "
                               f"the limit of {MAX_IMAGE_PIXELS}")
        if img.mode != "RGB":
            img = img.convert("RGB")
        return np.asarray(img)
    except RsclvizError:
        raise
    except (OSError, ValueError, SyntaxError, EOFError, Image.DecompressionBombError) as e:
        # PIL: UnidentifiedImageError is an OSError; damaged PNG chunks raise SyntaxError
        raise RsclvizError(f"{where}: cannot decode image ({one_line(e)})") from None


def decode_image_column(column: pa.Array | pa.ChunkedArray, root: Path, where: str) -> np.ndarray:
    """An image struct column of T rows -> uint8 [T, H, W, 3]."""
    rows: list[dict[str, Any]] = column.to_pylist()
    frames = [decode_image(r["bytes"] if r else None, r.get("path") if r else None, root,
                           f"{where} row {i}") for i, r in enumerate(rows)]
    if not frames:
        return np.zeros((0, 0, 0, 3), np.uint8)
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise RsclvizError(f"{where}: images of one camera have different sizes {sorted(shapes)}")
    return np.stack(frames)
