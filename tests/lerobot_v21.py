"""Builders of LeRobot datasets written by hand (not by rsclviz's writer), shared by the dataset
and file-fuzz tests: smooth frames that video codecs keep close, an h264 mp4 encoder, and a
LeRobot v2.1 dataset (jsonl meta, one parquet per episode, an mp4 and a PNG camera)."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rsclviz.datasets import Episode

TASKS = ["open the cabinet door", "pick the cube and place it on the target"]


def smooth_frames(t: int, h: int, w: int, seed: int) -> np.ndarray:
    """uint8 [t, h, w, 3]: gradients and a moving square (video codecs keep these close)."""
    yy, xx = np.mgrid[0:h, 0:w]
    frames = np.empty((t, h, w, 3), np.uint8)
    for k in range(t):
        frames[k, ..., 0] = (xx * 255 // max(w - 1, 1) + 7 * k + seed) % 256
        frames[k, ..., 1] = yy * 255 // max(h - 1, 1)
        frames[k, ..., 2] = 40 + 20 * seed
        y0, x0 = (2 + k) % (h - 4), (3 + 2 * k) % (w - 4)
        frames[k, y0:y0 + 4, x0:x0 + 4] = 250
    return frames


def encode_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        # full-resolution chroma: yuv420p would smear the sharp colour edges of a 16x24 frame
        stream.pix_fmt = "yuv444p"
        stream.options = {"crf": "4"}
        stream.time_base = Fraction(1, fps)
        for f in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        out.mux(stream.encode())


def make_v21(root: Path, n: int = 3, fps: int = 10) -> list[Episode]:
    """A LeRobot v2.1 dataset: jsonl meta, one parquet per episode (state as a fixed-size list,
    action as a variable list), camera "front" as mp4, "wrist" as PNG structs, modality.json."""
    rng = np.random.default_rng(7)
    h, w = 16, 24
    info = {
        "codebase_version": "v2.1", "robot_type": "gr1", "fps": fps, "chunks_size": 1000,
        "total_episodes": n, "total_tasks": 2, "splits": {"train": f"0:{n}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            "observation.state": {"dtype": "float32", "shape": [6], "names": None},
            "action": {"dtype": "float32", "shape": [4], "names": None},
            "observation.images.front": {"dtype": "video", "shape": [h, w, 3],
                                         "names": ["height", "width", "channels"],
                                         "info": {"video.fps": fps, "video.codec": "h264"}},
            "observation.images.wrist": {"dtype": "image", "shape": [h, w, 3],
                                         "names": ["height", "width", "channels"]},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        },
    }
    from rsclviz.datasets.images import image_column

    eps, index, ep_lines = [], 0, []
    for i in range(n):
        t = 6 + i
        ep = Episode(index=i, task=TASKS[i % 2],
                     features={"observation.state": rng.standard_normal((t, 6)).astype(np.float32),
                               "action": rng.standard_normal((t, 4)).astype(np.float32)},
                     images={"front": smooth_frames(t, h, w, i),
                             "wrist": rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8)})
        table = pa.table({
            "observation.state": pa.FixedSizeListArray.from_arrays(
                pa.array(ep.features["observation.state"].ravel()), 6),
            "action": pa.array(list(ep.features["action"]), pa.list_(pa.float32())),
            "observation.images.wrist": image_column(ep.images["wrist"]),
            "timestamp": pa.array(np.arange(t, dtype=np.float32) / fps),
            "frame_index": pa.array(np.arange(t)),
            "episode_index": pa.array(np.full(t, i)),
            "index": pa.array(index + np.arange(t)),
            "task_index": pa.array(np.full(t, i % 2)),
        })
        path = root / f"data/chunk-000/episode_{i:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        encode_mp4(root / f"videos/chunk-000/observation.images.front/episode_{i:06d}.mp4",
                   ep.images["front"], fps)
        ep_lines.append(json.dumps({"episode_index": i, "tasks": [ep.task], "length": t}))
        eps.append(ep)
        index += t
    info["total_frames"] = index
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/episodes.jsonl").write_text("\n".join(ep_lines) + "\n")
    (root / "meta/tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": k, "task": s}) + "\n" for k, s in enumerate(TASKS)))
    (root / "meta/modality.json").write_text(json.dumps({
        "state": {"arm": {"start": 0, "end": 4}, "hand": {"start": 4, "end": 6}},
        "action": {"arm": {"start": 0, "end": 3}, "hand": {"start": 3, "end": 4}},
        "video": {"ego_view": {"original_key": "observation.images.front"}},
        "annotation": {"human.task_description": {"original_key": "task_index"}}}))
    return eps
