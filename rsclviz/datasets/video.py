"""Camera frames stored as mp4 (LeRobot "video" features), decoded with PyAV."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.io import one_line


def decode_frames(path: Path, n_frames: int, fps: float, start_s: float = 0.0) -> np.ndarray:
    """The `n_frames` frames of the first video stream from time `start_s` -> uint8 [n, H, W, 3].

    Frame k is the one whose timestamp rounds to `start_s + k / fps` (LeRobot v3.0 stores many
    episodes in one mp4 and gives each its `from_timestamp`; v2.1 has one file per episode,
    `start_s` = 0). A missing, undecodable or too short file is a one-line `RsclvizError`.
    """
    if not path.is_file():
        raise RsclvizError(f"{path}: missing video file")
    frames: list[np.ndarray | None] = [None] * n_frames
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise _NoStream()
            stream = container.streams.video[0]
            if start_s > 0 and stream.time_base is not None:
                container.seek(int(start_s / stream.time_base), stream=stream, backward=True)
            for seq, frame in enumerate(container.decode(stream)):
                t = frame.time if frame.pts is not None else start_s + seq / fps
                k = round((t - start_s) * fps)
                if k >= n_frames:
                    break
                if k >= 0 and frames[k] is None:
                    frames[k] = frame.to_ndarray(format="rgb24")
    except _NoStream:
        raise RsclvizError(f"{path}: no video stream") from None
    except (av.error.FFmpegError, OSError, ValueError, EOFError) as e:
        reason = getattr(e, "strerror", None) or str(e)  # str(e) repeats the file name
        raise RsclvizError(f"{path}: cannot decode video ({one_line(reason)})") from None
    got = sum(f is not None for f in frames)
    if got != n_frames:
        raise RsclvizError(f"{path}: decoded {got} of {n_frames} frames from t={start_s:g}s")
    shapes = {f.shape for f in frames if f is not None}
    if len(shapes) != 1:
        raise RsclvizError(f"{path}: frames of different sizes {sorted(shapes)} (corrupt video)")
    return np.stack(frames)  # type: ignore[arg-type]


class _NoStream(Exception):
    pass
