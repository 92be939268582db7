"""LeRobot dataset I/O: v3.0 writer round trip, v2.1 reading (mp4 camera), modality slicing,
one-line errors naming the file, atomic writes and `rsclviz dataset info`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rsclviz.cli import main
from rsclviz.datasets import Episode, open_dataset, write_dataset
from rsclviz.datasets.stats import channel_histogram, histogram_stats
from rsclviz.errors import RsclvizError
from lerobot_v21 import TASKS, encode_mp4, make_v21, smooth_frames

STATE_NAMES = [f"eef_pos_{a}" for a in "xyz"] + [f"eef_rot6d_{k}" for k in range(6)] + ["gripper"]


def make_episodes(n: int = 4, size: tuple[int, int] = (12, 16), seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        t = 5 + 2 * i
        eps.append(Episode(
            index=i, task=TASKS[i % 2],
            features={
                "observation.state": rng.standard_normal((t, 10)).astype(np.float32),
                "observation.joints": rng.standard_normal((t, 9)).astype(np.float32),
                "action": rng.standard_normal((t, 7)).astype(np.float32),
                "next.reward": rng.standard_normal(t).astype(np.float64),
                "phase": rng.integers(0, 5, t).astype(np.int64),
            },
            images={"left": rng.integers(0, 256, (t, *size, 3), dtype=np.uint8),
                    "wrist": rng.integers(0, 256, (t, *size, 3), dtype=np.uint8)},
            meta={"family": f"G{1 + i % 2}", "variant": i, "success": i != 1, "seed": 100 + i}))
    return eps


def write(root: Path, eps: list[Episode], **kw) -> Path:
    kw.setdefault("feature_names", {"observation.state": STATE_NAMES})
    kw.setdefault("dataset_meta", {"preset": "test", "image_size": 12})
    write_dataset(root, iter(eps), fps=kw.pop("fps", 20), progress=False, **kw)
    return root


@pytest.fixture()
def v3(tmp_path: Path) -> tuple[Path, list[Episode]]:
    eps = make_episodes()
    return write(tmp_path / "ds", eps), eps


# -- v3.0 written by rsclviz ------------------------------------------------------------------
def test_v3_round_trip_is_exact(v3):
    root, eps = v3
    ds = open_dataset(root)
    assert (ds.version, ds.fps, ds.num_episodes) == ("v3.0", 20, 4)
    assert ds.num_frames == sum(e.length for e in eps)
    assert ds.episode_indices == [0, 1, 2, 3]
    assert ds.cameras == ["left", "wrist"] and ds.camera_resolution("left") == (12, 16)
    assert ds.feature_keys == ["observation.state", "observation.joints", "action",
                               "next.reward", "phase"]
    assert ds.tasks == TASKS
    assert ds.meta["dataset"] == {"preset": "test", "image_size": 12}
    assert ds.meta["cameras"] == ["left", "wrist"]
    assert ds.meta["feature_names"] == {"observation.state": STATE_NAMES}
    for e in eps:
        got = ds.load_episode(e.index)
        assert got.index == e.index and got.task == e.task and got.meta == e.meta
        assert ds.episode_length(e.index) == e.length == got.length
        assert ds.episode_meta(e.index) == e.meta
        for key, arr in e.features.items():
            assert got.features[key].dtype == arr.dtype and np.array_equal(got.features[key], arr)
        for cam, arr in e.images.items():
            assert got.images[cam].dtype == np.uint8 and np.array_equal(got.images[cam], arr)
    only = ds.load_episode(2, cameras=["wrist"])
    assert list(only.images) == ["wrist"] and ds.load_episode(2, images=False).images == {}
    some = ds.load_episode(2, frames=[3, 0, 5])  # decode only these frames, in this order
    for cam, arr in eps[2].images.items():
        assert np.array_equal(some.images[cam], arr[[3, 0, 5]])
    assert np.array_equal(some.features["action"], eps[2].features["action"])  # features stay whole
    for key in ds.feature_keys:
        assert np.array_equal(ds.read_column(key), np.concatenate([e.features[key] for e in eps]))


def test_v3_iter_frames_follows_episode_boundaries(v3):
    root, eps = v3
    frames = list(open_dataset(root).iter_frames())
    assert len(frames) == sum(e.length for e in eps)
    n = 0
    for e in eps:
        for t in range(e.length):
            f = frames[n]
            assert (f["episode_index"], f["frame_index"], f["index"]) == (e.index, t, n)
            assert f["task"] == e.task and f["timestamp"] == pytest.approx(t / 20)
            assert np.array_equal(f["observation.state"], e.features["observation.state"][t])
            assert np.array_equal(f["images"]["left"], e.images["left"][t])
            n += 1
    sub = list(open_dataset(root).iter_frames(episodes=[3], images=False))
    assert len(sub) == eps[3].length and sub[0]["images"] == {}


def test_v3_files_follow_the_lerobot_layout(v3):
    root, eps = v3
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["robot_type"] == "rsclviz_arm7"
    assert (info["total_episodes"], info["total_tasks"]) == (4, 2)
    assert info["total_frames"] == sum(e.length for e in eps)
    assert info["splits"] == {"train": "0:4"} and info["chunks_size"] == 1000
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert "{video_key}" in info["video_path"]
    feats = info["features"]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [10], "names": STATE_NAMES}
    assert feats["next.reward"]["shape"] == [1] and feats["phase"]["dtype"] == "int64"
    assert feats["observation.images.left"] == {"dtype": "image", "shape": [12, 16, 3],
                                                "names": ["height", "width", "channels"]}
    assert list(feats)[-5:] == ["timestamp", "frame_index", "episode_index", "index", "task_index"]

    data = pq.ParquetFile(root / "data/chunk-000/file-000.parquet")
    assert data.metadata.num_row_groups == 4
    assert [data.metadata.row_group(g).num_rows for g in range(4)] == [e.length for e in eps]
    schema = data.schema_arrow
    assert schema.field("observation.images.left").type == pa.struct(
        [("bytes", pa.binary()), ("path", pa.string())])
    assert schema.field("observation.state").type == pa.list_(pa.float32(), 10)
    assert schema.field("next.reward").type == pa.float64()
    assert json.loads(schema.metadata[b"huggingface"])["info"]["features"][
        "observation.images.left"] == {"_type": "Image"}
    png = data.read_row_group(0, columns=["observation.images.left"]).column(0)[0]["bytes"]
    assert png.as_py()[:8] == b"\x89PNG\r\n\x1a\n"

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "task"]
    assert tasks.column("task").to_pylist() == TASKS
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    epi = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert epi["episode_index"] == [0, 1, 2, 3] and epi["length"] == [e.length for e in eps]
    assert epi["tasks"] == [[e.task] for e in eps]
    bounds = np.cumsum([0] + [e.length for e in eps]).tolist()
    assert epi["dataset_from_index"] == bounds[:-1] and epi["dataset_to_index"] == bounds[1:]
    assert epi["data/chunk_index"] == [0] * 4 and epi["data/file_index"] == [0] * 4
    assert epi["meta/episodes/chunk_index"] == [0] * 4 and "stats/action/mean" in epi
    assert json.loads((root / "meta/modality.json").read_text())["video"]["left"] == {
        "original_key": "observation.images.left"}


def test_v3_stats_are_exact(v3):
    root, eps = v3
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(json.loads((root / "meta/info.json").read_text())["features"])
    state = np.concatenate([e.features["observation.state"] for e in eps]).astype(np.float64)
    s = stats["observation.state"]
    np.testing.assert_allclose(s["mean"], state.mean(0))
    np.testing.assert_allclose(s["std"], state.std(0))
    np.testing.assert_allclose(s["q99"], np.quantile(state, 0.99, axis=0))
    assert s["min"] == state.min(0).tolist() and s["count"] == [len(state)]
    assert np.asarray(stats["next.reward"]["mean"]).shape == (1,)
    img = np.concatenate([e.images["wrist"] for e in eps]).astype(np.float64) / 255
    w = stats["observation.images.wrist"]
    assert np.asarray(w["mean"]).shape == (3, 1, 1) and w["count"] == [len(img)]
    np.testing.assert_allclose(np.ravel(w["mean"]), img.mean(axis=(0, 1, 2)))
    np.testing.assert_allclose(np.ravel(w["std"]), img.std(axis=(0, 1, 2)))
    np.testing.assert_allclose(np.ravel(w["max"]), img.max(axis=(0, 1, 2)))
    assert 0 <= np.min(w["min"]) and np.max(w["max"]) <= 1


@pytest.mark.parametrize("q", [0.0, 0.01, 0.1, 0.5, 0.9, 0.99, 1.0])
def test_histogram_quantiles_equal_numpy(q):
    frames = np.random.default_rng(1).integers(10, 200, (3, 7, 5, 3), dtype=np.uint8)
    name = {0.0: "min", 1.0: "max"}.get(q, f"q{int(round(q * 100)):02d}")
    got = histogram_stats(channel_histogram(frames), 3)[name].ravel()
    want = np.quantile(frames.reshape(-1, 3).astype(np.float64), q, axis=0) / 255
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_writer_streams_and_splits_files(tmp_path):
    eps = make_episodes(3)
    consumed = []

    def stream():
        for e in eps:
            consumed.append(e.index)
            yield e

    write_dataset(tmp_path / "ds", stream(), fps=10, progress=False, data_files_size_in_mb=0.001)
    assert consumed == [0, 1, 2]
    files = sorted(p.relative_to(tmp_path / "ds").as_posix()
                   for p in (tmp_path / "ds/data").rglob("*.parquet"))
    assert files == [f"data/chunk-000/file-00{k}.parquet" for k in range(3)]
    epi = pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert epi["data/file_index"] == [0, 1, 2]
    ds = open_dataset(tmp_path / "ds")
    for e in eps:
        got = ds.load_episode(e.index)
        assert np.array_equal(got.images["left"], e.images["left"])
        assert np.array_equal(got.features["action"], e.features["action"])
    assert np.array_equal(ds.read_column("index"), np.arange(ds.num_frames))


def test_writer_is_deterministic(tmp_path):
    write(tmp_path / "a", make_episodes(2))
    write(tmp_path / "b", make_episodes(2))
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 7
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_writer_is_atomic(tmp_path):
    eps = make_episodes(3)

    def failing():
        yield eps[0]
        yield eps[1]
        raise RuntimeError("generator crashed")

    with pytest.raises(RuntimeError, match="generator crashed"):
        write_dataset(tmp_path / "ds", failing(), fps=20, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_only_when_asked(tmp_path):
    root = write(tmp_path / "ds", make_episodes(2))
    with pytest.raises(RsclvizError, match="already exists"):
        write(root, make_episodes(3))
    bad = make_episodes(3)
    bad[2].index = 5
    with pytest.raises(RsclvizError):
        write(root, bad, overwrite=True)
    assert open_dataset(root).num_episodes == 2  # a failed overwrite keeps the old dataset
    write(root, make_episodes(3), overwrite=True)
    assert open_dataset(root).num_episodes == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def _bad_order(eps):
    eps[1].index = 2


def _bad_width(eps):
    eps[2].features["action"] = eps[2].features["action"][:, :6]


def _bad_keys(eps):
    del eps[1].features["phase"]


def _bad_camera_size(eps):
    eps[1].images["left"] = eps[1].images["left"][:, :8]


def _bad_lengths(eps):
    eps[0].features["action"] = eps[0].features["action"][:-1]


def _bad_nan(eps):
    eps[3].features["observation.state"][2, 1] = np.nan


def _bad_meta(eps):
    eps[0].meta["obj"] = object()


def _bad_reserved(eps):
    for e in eps:
        e.features["frame_index"] = np.zeros(e.length, np.int64)


@pytest.mark.parametrize("corrupt, message", [
    (_bad_order, "indices must be 0..E-1"), (_bad_width, "width"), (_bad_keys, "differ"),
    (_bad_camera_size, "camera 'left'"), (_bad_lengths, "frames"), (_bad_nan, "NaN"),
    (_bad_meta, "JSON"), (_bad_reserved, "reserved")])
def test_writer_rejects_inconsistent_episodes(tmp_path, corrupt, message):
    eps = make_episodes()
    corrupt(eps)
    with pytest.raises(RsclvizError, match=message) as err:
        write(tmp_path / "ds", eps)
    assert str(tmp_path / "ds") in str(err.value) and "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_writer_checks_feature_names_and_modality(tmp_path):
    with pytest.raises(RsclvizError, match="3 names for width 10"):
        write(tmp_path / "ds", make_episodes(1), feature_names={"observation.state": ["a", "b", "c"]})
    with pytest.raises(RsclvizError, match="does not fit"):
        write(tmp_path / "ds", make_episodes(1),
              modality={"state": {"eef": {"start": 0, "end": 11}}})
    assert list(tmp_path.iterdir()) == []


# -- modality.json ----------------------------------------------------------------------------
def test_default_modality_slices_named_state_parts(v3):
    root, eps = v3
    ds = open_dataset(root)
    assert ds.modality_names("state") == ["eef_pos", "eef_rot6d", "gripper", "joints"]
    assert ds.modality_names("action") == ["action"]
    assert ds.modality["video"]["wrist"] == {"original_key": "observation.images.wrist"}
    state = np.concatenate([e.features["observation.state"] for e in eps])
    assert np.array_equal(ds.slice("state", "eef_pos"), state[:, 0:3])
    assert np.array_equal(ds.slice("state", "eef_rot6d"), state[:, 3:9])
    assert np.array_equal(ds.slice("state", "gripper", episode=2),
                          eps[2].features["observation.state"][:, 9:10])
    assert np.array_equal(ds.slice("state", "joints", episode=1), eps[1].features["observation.joints"])
    with pytest.raises(RsclvizError, match="no 'state' entry 'eef_quat'"):
        ds.slice("state", "eef_quat")


def test_explicit_modality_is_stored(tmp_path):
    modality = {"state": {"arm": {"start": 0, "end": 9}, "hand": {"start": 9, "end": 10}},
                "action": {"delta": {"start": 0, "end": 6}}}
    ds = open_dataset(write(tmp_path / "ds", make_episodes(2), modality=modality))
    assert ds.modality == modality
    assert ds.slice("action", "delta").shape == (ds.num_frames, 6)


# -- v2.1 (GR00T N1.5 style) built here ---------------------------------------------------------


def assert_video_close(got: np.ndarray, want: np.ndarray) -> None:
    """Decoded frames match the encoded ones up to codec loss, and frame k is frame k (each
    frame is closer to its own original than to the neighbouring ones)."""
    assert got.shape == want.shape and got.dtype == np.uint8
    diff = np.abs(got.astype(int) - want.astype(int))
    assert diff.mean() < 2.0 and np.percentile(diff, 99) < 12  # lossy h264
    own = diff.mean(axis=(1, 2, 3))[1:-1]
    for shift in (-1, 1):
        other = np.abs(got[1:-1].astype(int) - want[1 + shift:len(want) - 1 + shift]).mean(
            axis=(1, 2, 3))
        assert (own < other).all()


def test_v21_with_mp4_camera_reads_through_the_same_api(tmp_path):
    eps = make_v21(tmp_path / "v21")
    ds = open_dataset(tmp_path / "v21")
    assert (ds.version, ds.fps, ds.num_episodes) == ("v2.1", 10, 3)
    assert ds.num_frames == sum(e.length for e in eps) and ds.tasks == TASKS
    assert ds.cameras == ["front", "wrist"] and ds.camera_resolution("front") == (16, 24)
    assert ds.feature_keys == ["observation.state", "action"] and ds.meta == {}
    for e in eps:
        got = ds.load_episode(e.index)
        assert got.task == e.task and got.meta == {}
        for key in ("observation.state", "action"):
            assert np.array_equal(got.features[key], e.features[key])
        assert np.array_equal(got.images["wrist"], e.images["wrist"])
        assert_video_close(got.images["front"], e.images["front"])
        sub = ds.load_episode(e.index, frames=[e.length - 1, 1])
        assert all(np.array_equal(sub.images[c], got.images[c][[e.length - 1, 1]]) for c in got.images)
    frames = list(ds.iter_frames(episodes=[1]))
    assert [f["frame_index"] for f in frames] == list(range(eps[1].length))
    assert frames[0]["index"] == eps[0].length and frames[0]["task"] == TASKS[1]
    assert frames[3]["images"]["front"].shape == (16, 24, 3)
    state = np.concatenate([e.features["observation.state"] for e in eps])
    assert np.array_equal(ds.read_column("observation.state"), state)
    assert np.array_equal(ds.slice("state", "hand"), state[:, 4:6])
    assert np.array_equal(ds.slice("action", "arm", episode=2), eps[2].features["action"][:, :3])


def test_v3_with_multi_episode_mp4(tmp_path):
    """LeRobot's own v3.0 video layout: one mp4 for all episodes, each at its from_timestamp."""
    eps = make_episodes(3, size=(16, 24))
    for e in eps:
        e.images["wrist"] = smooth_frames(e.length, 16, 24, e.index)
    root = write(tmp_path / "ds", eps, fps=10)
    encode_mp4(root / "videos/observation.images.wrist/chunk-000/file-000.mp4",
               np.concatenate([e.images["wrist"] for e in eps]), 10)
    _json_edit(root / "meta/info.json",
               lambda o: o["features"]["observation.images.wrist"].update(dtype="video"))
    pq.write_table(pq.read_table(root / DATA).drop_columns(["observation.images.wrist"]), root / DATA)
    table = pq.read_table(root / EPISODES)
    starts = np.cumsum([0] + [e.length for e in eps]) / 10
    for name, values in (("chunk_index", [0] * 3), ("file_index", [0] * 3),
                         ("from_timestamp", starts[:-1]), ("to_timestamp", starts[1:])):
        table = table.append_column(f"videos/observation.images.wrist/{name}", pa.array(values))
    pq.write_table(table, root / EPISODES)
    ds = open_dataset(root)
    assert ds.features["observation.images.wrist"]["dtype"] == "video"
    for e in eps:
        got = ds.load_episode(e.index)
        assert np.array_equal(got.images["left"], e.images["left"])
        assert_video_close(got.images["wrist"], e.images["wrist"])


# -- broken datasets --------------------------------------------------------------------------
def _rewrite(path: Path, **columns) -> None:
    table = pq.read_table(path)
    for name, fn in columns.items():
        col = table.column(name)
        table = table.set_column(table.column_names.index(name), name, fn(col))
    pq.write_table(table, path)


def _json_edit(path: Path, fn) -> None:
    obj = json.loads(path.read_text())
    fn(obj)
    path.write_text(json.dumps(obj))


DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"


def _drop_last_row(path: Path) -> None:
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows - 1), path)


def _swap_frames(col):
    a = col.to_numpy().copy()
    a[[1, 2]] = a[[2, 1]]
    return pa.array(a)


def _longer(col):  # one more frame in episode 0's metadata
    a = col.to_numpy().copy()
    a[0] += 1
    return pa.array(a)


V3_BREAKAGES = {
    "missing info": (lambda r: (r / "meta/info.json").unlink(), "meta/info.json", "missing"),
    "missing tasks": (lambda r: (r / "meta/tasks.parquet").unlink(), "tasks.parquet", "missing"),
    "missing episodes": (lambda r: (r / EPISODES).unlink(), "meta/episodes", "missing"),
    "missing data": (lambda r: (r / DATA).unlink(), DATA, "missing"),
    "unknown version": (lambda r: _json_edit(r / "meta/info.json",
                                             lambda o: o.update(codebase_version="v9.9")),
                        "meta/info.json", "unknown codebase_version 'v9.9'"),
    "frame_index": (lambda r: _rewrite(r / DATA, frame_index=_swap_frames), DATA,
                    "frame_index is not 0..4"),
    "data rows": (lambda r: _drop_last_row(r / DATA), DATA, "has 31 rows but the episodes"),
    "span": (lambda r: _rewrite(r / EPISODES, length=_longer), EPISODES, "span"),
    "totals": (lambda r: _json_edit(r / "meta/info.json", lambda o: o.update(total_frames=3)),
               "meta/info.json", "total_frames"),
    "rsclviz meta": (lambda r: _json_edit(r / "meta/rsclviz.json",
                                          lambda o: o["episodes"].pop()),
                     "meta/rsclviz.json", "no entry for episode(s) [3]"),
    "bad json": (lambda r: (r / "meta/info.json").write_text("{"), "meta/info.json", "JSON"),
    "not parquet": (lambda r: (r / DATA).write_bytes(b"nope"), DATA, "parquet"),
}


@pytest.mark.parametrize("name", list(V3_BREAKAGES))
def test_broken_v3_dataset_gives_one_line_error_naming_the_file(v3, name):
    root, _ = v3
    breakage, file_part, message = V3_BREAKAGES[name]
    breakage(root)
    with pytest.raises(RsclvizError) as err:
        open_dataset(root)
    text = str(err.value)
    assert file_part in text and message in text and "\n" not in text


def test_broken_or_missing_mp4_is_named(tmp_path):
    make_v21(tmp_path / "v21")
    mp4 = tmp_path / "v21/videos/chunk-000/observation.images.front/episode_000001.mp4"
    mp4.write_bytes(mp4.read_bytes()[:200])  # truncated: container header only
    ds = open_dataset(tmp_path / "v21")
    assert ds.load_episode(0).images["front"].shape[0] == 6  # other episodes still load
    with pytest.raises(RsclvizError) as err:
        ds.load_episode(1)
    assert str(mp4) in str(err.value) and "\n" not in str(err.value)
    assert ds.load_episode(1, images=False).length == 7  # numeric data needs no video
    mp4.unlink()
    with pytest.raises(RsclvizError, match="missing video file") as err:
        open_dataset(tmp_path / "v21")
    assert str(mp4) in str(err.value)


def test_v21_missing_jsonl_and_bad_episode_length(tmp_path):
    make_v21(tmp_path / "v21")
    lines = (tmp_path / "v21/meta/episodes.jsonl").read_text().splitlines()
    (tmp_path / "v21/meta/episodes.jsonl").write_text(
        "\n".join([lines[0].replace('"length": 6', '"length": 5')] + lines[1:]))
    _json_edit(tmp_path / "v21/meta/info.json", lambda o: o.update(total_frames=20))
    with pytest.raises(RsclvizError, match=r"episode_000000\.parquet: has 6 rows"):
        open_dataset(tmp_path / "v21")
    (tmp_path / "v21/meta/tasks.jsonl").unlink()
    with pytest.raises(RsclvizError, match=r"tasks\.jsonl: missing file"):
        open_dataset(tmp_path / "v21")


def test_unknown_episode_and_feature_are_errors(v3):
    ds = open_dataset(v3[0])
    with pytest.raises(RsclvizError, match="no episode 9"):
        ds.load_episode(9)
    with pytest.raises(RsclvizError, match="no numeric feature 'observation.images.left'"):
        ds.read_column("observation.images.left")
    with pytest.raises(RsclvizError, match="no camera 'top'"):
        ds.load_episode(0, cameras=["top"])
    n = ds.episode_length(0)
    with pytest.raises(RsclvizError, match=f"has {n} frames, asked for frame {n}"):
        ds.load_episode(0, frames=[0, n])


# -- rsclviz dataset info -----------------------------------------------------------------------
def test_cli_dataset_info(v3, capsys):
    root, eps = v3
    assert main(["dataset", "info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "version    v3.0" in out and "episodes   4" in out
    assert f"frames     {sum(e.length for e in eps)}" in out and "20 fps" in out
    assert "observation.state" in out and "float32" in out and "[10]" in out
    assert "left" in out and "12x16 (HxW)" in out
    assert TASKS[0] in out and TASKS[1] in out
    assert "scene families (2)" in out and "G1" in out and "G2" in out
    assert "success    3/4 (75.0%)" in out
    assert main(["dataset", "info", str(root), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 4 and summary["success"]["rate"] == 0.75
    assert {f["family"]: f["variants"] for f in summary["families"]} == {"G1": 2, "G2": 2}


def test_cli_dataset_info_v21_and_errors(tmp_path, capsys):
    make_v21(tmp_path / "v21")
    assert main(["dataset", "info", str(tmp_path / "v21")]) == 0
    out = capsys.readouterr().out
    assert "v2.1" in out and "video, mp4" in out and "families" not in out
    assert main(["dataset", "info", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rsclviz: error: ") and "nope" in err and err.count("\n") == 1
    (tmp_path / "v21/meta/info.json").write_text('{"codebase_version": "v1.6", "fps": 1, '
                                                 '"features": {}}')
    assert main(["dataset", "info", str(tmp_path / "v21")]) == 2
    assert "unknown codebase_version 'v1.6'" in capsys.readouterr().err


def test_written_dataset_directory_is_not_left_private(tmp_path):
    # regression: mkdtemp makes the staging directory 0700 and the rename kept that mode
    import os
    import stat

    from rsclviz.io import umask_mode

    write_dataset(tmp_path / "ds", make_episodes(2), fps=10, progress=False)
    assert stat.S_IMODE(os.stat(tmp_path / "ds").st_mode) == umask_mode(directory=True)


def test_episode_meta_is_matched_by_episode_index_not_list_position(tmp_path):
    """Scene families in meta/rsclviz.json belong to episodes by index: entries reordered (or a
    superset, as after another tool filtered the episodes) still land on the right episode;
    older files without episode_index are matched by position."""
    import json as _json

    from rsclviz.datasets import Episode, open_dataset, write_dataset

    rng = np.random.default_rng(0)
    eps = [Episode(index=i, task="t", features={"observation.state": rng.normal(size=(3, 2)).astype(np.float32),
                                                "action": rng.normal(size=(3, 2)).astype(np.float32)},
                   images={}, meta={"family": i % 2, "family_name": f"fam{i}"}) for i in range(3)]
    root = tmp_path / "d"
    write_dataset(root, eps, fps=10, progress=False)
    path = root / "meta" / "rsclviz.json"
    stored = _json.loads(path.read_text())
    assert [m["episode_index"] for m in stored["episodes"]] == [0, 1, 2]
    ds = open_dataset(root)
    assert [ds.episode_meta(i)["family_name"] for i in range(3)] == ["fam0", "fam1", "fam2"]
    assert ds.episode_meta(1) == eps[1].meta  # the written meta, without the key it was matched by
    stored["episodes"] = stored["episodes"][::-1] + [{"episode_index": 7, "family_name": "gone"}]
    path.write_text(_json.dumps(stored))
    assert [open_dataset(root).episode_meta(i)["family_name"] for i in range(3)] == ["fam0", "fam1", "fam2"]
    stored["episodes"] = [m for m in stored["episodes"] if m["episode_index"] != 1]
    path.write_text(_json.dumps(stored))
    with pytest.raises(RsclvizError, match=r"no entry for episode\(s\) \[1\]"):
        open_dataset(root)
    stored["episodes"] = [{"family_name": f"old{i}"} for i in range(3)]  # an older file
    path.write_text(_json.dumps(stored))
    assert open_dataset(root).episode_meta(2)["family_name"] == "old2"
    stored["episodes"] = stored["episodes"][:2]
    path.write_text(_json.dumps(stored))
    with pytest.raises(RsclvizError, match="2 entries for 3 episodes"):
        open_dataset(root)
