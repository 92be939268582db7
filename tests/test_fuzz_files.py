"""Corrupt and hostile files through every subcommand that reads them (issue 13).

Property: whatever is done to a file (truncated anywhere, bytes flipped anywhere, JSON values
replaced), a command either still works (a flip can land on bytes nothing checks, e.g. a zip
timestamp) or exits 2 with exactly one stderr line that names the damaged file (or its dataset),
no traceback, and leaves no new file behind. Never exit 1 ("internal error"), never a
MemoryError from a size read out of the file. Commands run in-process (`rsclviz.cli.main`).

Hypothesis examples are few and derandomized (the suite stays fast and deterministic); each
defect named in the issue also has a plain regression test below.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from rsclviz.bundle import Bundle
from rsclviz.cli import main
from rsclviz.errors import RsclvizError

FUZZ = settings(max_examples=12, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


@pytest.fixture(scope="module")
def fx(tmp_path_factory, make_dataset, make_backbone):
    """A tiny dataset, backbone, one-step run and bundle; `work` is scratch space per example."""
    import torch

    from rsclviz.model.config import TrainConfig
    from rsclviz.train.trainer import train

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("fuzzfiles")
    data = make_dataset(root / "data", episodes=4, length=12, size=16)
    bb = make_backbone(root / "bb", data, steps=1)
    train(data, bb, root / "run", TrainConfig.for_size("tiny", steps=1), cache_dir=root / "cache",
          progress=False)
    rng = np.random.default_rng(0)
    n = 40
    Bundle(rng.normal(size=(n, 4)).astype(np.float32), rng.normal(size=(n, 3)).astype(np.float32),
           np.repeat(np.arange(4), 10), np.tile(np.arange(10), 4),
           task=np.array(["a"] * n), meta={"name": "x"}).save(root / "b.npz")
    return {"root": root, "data": data, "bb": bb, "run": root / "run", "bundle": root / "b.npz",
            "work": root / "work"}


def cli(args) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main([str(a) for a in args])
    return rc, err.getvalue()


def tree(*roots: Path) -> set[Path]:
    return {p for r in roots if r.exists() for p in r.rglob("*")}


def fresh(fx, name: str) -> Path:
    w = fx["work"] / name
    shutil.rmtree(w, ignore_errors=True)
    w.mkdir(parents=True)
    return w


def assert_refused_or_fine(args, names: list[str], watch: list[Path], allow_ok: bool = True) -> int:
    """Run; exit 0 (only when `allow_ok`) or exit 2 with one line naming one of `names`, no
    traceback, and no new file under `watch`."""
    before = tree(*watch)
    rc, err = cli(args)
    assert "Traceback" not in err and "internal error" not in err, (args, err)
    if rc == 0 and allow_ok:
        return rc
    lines = err.strip().splitlines()
    assert rc == 2, (args, rc, err)
    assert len(lines) == 1 and lines[0].startswith("rsclviz: error: "), (args, err)
    assert any(n in lines[0] for n in names), (args, lines[0], names)
    assert tree(*watch) == before, (args, sorted(map(str, tree(*watch) - before)))
    return rc


def truncate(data: bytes, at: int) -> bytes:
    return data[:at % max(len(data), 1)]


def flip(data: bytes, at: int, mask: int) -> bytes:
    b = bytearray(data)
    b[at % len(b)] ^= mask
    return bytes(b)


corruption = st.one_of(
    st.tuples(st.just("truncate"), st.integers(0, 1 << 20), st.just(0)),
    st.tuples(st.just("flip"), st.integers(0, 1 << 20), st.integers(1, 255)))


def corrupt(data: bytes, how) -> bytes:
    kind, at, mask = how
    return truncate(data, at) if kind == "truncate" else flip(data, at, mask)


# -- bundles (.npz) and arrays (.npy) ----------------------------------------------------------

@FUZZ
@given(how=corruption)
def test_fuzz_bundle_npz(fx, how):
    w = fresh(fx, "npz")
    p = w / "b.npz"
    p.write_bytes(corrupt(fx["bundle"].read_bytes(), how))
    truncated = how[0] == "truncate"
    for args in (["bundle", "info", p],
                 ["analyze", p, "--out", w / "rep", "--no-figures", "--n-perm", "2", "--n-boot", "2"],
                 ["view", p, "--save", w / "v.rrd"]):
        assert_refused_or_fine(args, [str(p)], [w], allow_ok=not truncated)
        shutil.rmtree(w / "rep", ignore_errors=True)
        (w / "v.rrd").unlink(missing_ok=True)


@FUZZ
@given(how=corruption)
def test_fuzz_npy_arrays(fx, how):
    w = fresh(fx, "npy")
    b = Bundle.load(fx["bundle"])
    for k in ("embeddings", "states", "episode"):
        np.save(w / f"{k}.npy", getattr(b, k))
    p = w / "embeddings.npy"
    p.write_bytes(corrupt(p.read_bytes(), how))
    args = ["bundle", "from-arrays", "--embeddings", p, "--states", w / "states.npy",
            "--episode", w / "episode.npy", "--out", w / "o.npz"]
    assert_refused_or_fine(args, [str(p)], [w], allow_ok=how[0] == "flip")


def npy_bytes(shape, descr="<f4", data=b"") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False,
                                               "shape": tuple(shape)})
    return buf.getvalue() + data


@FUZZ
@given(shape=st.lists(st.integers(0, 1 << 40), min_size=1, max_size=3),
       pad=st.integers(0, 64), compressed=st.booleans())
@example(shape=[4], pad=16, compressed=False)  # exactly the declared data: it loads
@example(shape=[3, 0], pad=0, compressed=True)  # no elements, no data: it loads
@example(shape=[2], pad=12, compressed=False)  # more data than declared
def test_fuzz_declared_shapes_are_bounded_before_allocation(fx, shape, pad, compressed):
    """Any declared shape: either the data is really there (then it loads) or a one-line error
    says the file is truncated, before anything of that size is allocated."""
    from rsclviz.io import read_npz

    w = fresh(fx, "shape")
    p = w / "b.npz"
    n = int(np.prod(shape, dtype=object)) * 4
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED) as z:
        z.writestr("embeddings.npy", npy_bytes(shape, data=b"\0" * pad))
        for k in ("states", "episode", "frame"):
            z.writestr(f"{k}.npy", npy_bytes((3,), "<i8", b"\0" * 24))
    if n == pad:
        got = read_npz(p)
        assert sorted(got) == ["embeddings", "episode", "frame", "states"]
        e = got["embeddings"]
        assert e.shape == tuple(shape) and e.dtype == np.float32 and not e.any()
    else:
        with pytest.raises(RsclvizError) as e:
            read_npz(p)
        msg = str(e.value)
        assert msg.startswith(f"{p}: member 'embeddings.npy': ") and "\n" not in msg, msg
        if n > pad:
            assert "truncated or corrupt: its header declares shape" in msg, msg
        else:
            assert "damaged (trailing bytes after the array data)" in msg, msg
    # as a bundle: a loaded [4] or [3, 0] embeddings array does not fit 3 states either way
    rc, err = cli(["bundle", "info", p])
    assert rc == 2 and len(err.strip().splitlines()) == 1 and str(p) in err, err


# -- datasets (parquet, JSON) -----------------------------------------------------------------

DATASET_FILES = ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                 "meta/tasks.parquet", "meta/info.json", "meta/rsclviz.json", "meta/modality.json"]


def dataset_commands(fx, d: Path, w: Path) -> list[list]:
    return [["dataset", "info", d],
            ["extract", fx["run"], "--data", d, "--out", w / "x.npz", "--stride", "4"],
            ["view", fx["bundle"], "--data", d, "--save", w / "v.rrd"]]


@settings(FUZZ, max_examples=16)
@given(which=st.sampled_from(DATASET_FILES), how=corruption)
@example(which=DATASET_FILES[0], how=("flip", 4, 1))  # a data page found damaged mid-extraction
def test_fuzz_dataset_files(fx, which, how):
    w = fresh(fx, "ds")
    d = w / "data"
    shutil.copytree(fx["data"], d)
    p = d / which
    p.write_bytes(corrupt(p.read_bytes(), how))
    for args in dataset_commands(fx, d, w):
        assert_refused_or_fine(args, [str(d)], [w, fx["run"]])
        for out in ("x.npz", "v.rrd"):
            (w / out).unlink(missing_ok=True)


@settings(FUZZ, max_examples=6)
@given(which=st.sampled_from(DATASET_FILES[:3]), how=corruption)
@example(which=DATASET_FILES[0], how=("flip", 4, 1))  # found while building the feature cache
def test_fuzz_dataset_files_for_training(fx, which, how):
    w = fresh(fx, "dstrain")
    d = w / "data"
    shutil.copytree(fx["data"], d)
    p = d / which
    p.write_bytes(corrupt(p.read_bytes(), how))
    for args in (["pretrain-backbone", "--data", d, "--out", w / "bb", "--size", "tiny",
                  "--steps", "1", "--batch-size", "4"],
                 ["train", "--data", d, "--backbone", fx["bb"], "--out", w / "r", "--size", "tiny",
                  "--steps", "1", "--batch-size", "4", "--cache-dir", w / "cache", "--no-progress"]):
        assert_refused_or_fine(args, [str(d)], [w, fx["bb"]])
        for out in ("bb", "r", "cache"):
            shutil.rmtree(w / out, ignore_errors=True)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(1 << 70), 1 << 70) | st.floats() | st.text(max_size=5),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3),
    max_leaves=6)


def json_paths(obj, prefix=()):
    """Every (path of keys) into a JSON object, for replacing one value."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from json_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:3]):
            yield from json_paths(v, prefix + (i,))


def replace_at(obj, path, value):
    if not path:
        return value
    obj[path[0]] = replace_at(obj[path[0]], path[1:], value)
    return obj


@settings(FUZZ, max_examples=20)
@given(data=st.data())
def test_fuzz_dataset_json_values(fx, data):
    """One value anywhere in info.json / rsclviz.json / modality.json replaced by any JSON."""
    w = fresh(fx, "dsjson")
    d = w / "data"
    shutil.copytree(fx["data"], d)
    name = data.draw(st.sampled_from(["meta/info.json", "meta/rsclviz.json", "meta/modality.json"]))
    obj = json.loads((d / name).read_text())
    path = data.draw(st.sampled_from(sorted(json_paths(obj), key=repr)))
    value = data.draw(json_values)
    (d / name).write_text(json.dumps(replace_at(obj, path, value)))
    for args in dataset_commands(fx, d, w):
        assert_refused_or_fine(args, [str(d)], [w, fx["run"]])
        for out in ("x.npz", "v.rrd"):
            (w / out).unlink(missing_ok=True)


# -- checkpoints (safetensors, JSON) ------------------------------------------------------------

RUN_FILES = ["model.safetensors", "config.json", "backbone/backbone.json",
             "backbone/backbone.safetensors"]


@settings(FUZZ, max_examples=16)
@given(which=st.sampled_from(RUN_FILES), how=corruption)
def test_fuzz_checkpoint_files(fx, which, how):
    w = fresh(fx, "run")
    run = w / "run"
    shutil.copytree(fx["run"], run)
    p = run / which
    p.write_bytes(corrupt(p.read_bytes(), how))
    for args in (["extract", run, "--data", fx["data"], "--out", w / "x.npz", "--stride", "4"],
                 ["analyze", run, "--data", fx["data"], "--out", w / "rep", "--no-figures",
                  "--stride", "1", "--n-perm", "2", "--n-boot", "2", "--k-cknna", "3"]):
        assert_refused_or_fine(args, [str(run)], [w / "x.npz", w / "rep", fx["data"]])
        (w / "x.npz").unlink(missing_ok=True)
        shutil.rmtree(w / "rep", ignore_errors=True)


@settings(FUZZ, max_examples=16)
@given(data=st.data())
def test_fuzz_checkpoint_json_values(fx, data):
    """One value anywhere in a run's config.json replaced by any JSON value."""
    w = fresh(fx, "runjson")
    run = w / "run"
    shutil.copytree(fx["run"], run)
    obj = json.loads((run / "config.json").read_text())
    paths = [q for q in json_paths(obj) if q[:1] in ((), ("format",), ("config",), ("model",),
                                                     ("backbone",)) or len(q) == 2]
    path = data.draw(st.sampled_from(sorted(paths, key=repr)))
    (run / "config.json").write_text(json.dumps(replace_at(obj, path, data.draw(json_values))))
    assert_refused_or_fine(["extract", run, "--data", fx["data"], "--out", w / "x.npz",
                            "--stride", "4"], [str(run)], [w / "x.npz", fx["data"]])


@settings(FUZZ, max_examples=8)
@given(which=st.sampled_from(["checkpoints/latest.json", "checkpoints/step-00000001/trainer_state.json",
                              "checkpoints/step-00000001/optimizer.json",
                              "checkpoints/step-00000001/optimizer.safetensors"]),
       how=corruption)
def test_fuzz_resume_files(fx, which, how):
    w = fresh(fx, "resume")
    run = w / "run"
    shutil.copytree(fx["run"], run)
    p = run / which
    p.write_bytes(corrupt(p.read_bytes(), how))
    before = sorted(q.relative_to(run) for q in run.rglob("*"))
    rc, err = cli(["train", "--data", fx["data"], "--backbone", fx["bb"], "--out", run,
                   "--resume", "--steps", "1", "--cache-dir", fx["root"] / "cache", "--no-progress"])
    assert "Traceback" not in err and "internal error" not in err, err
    if rc != 0:
        assert rc == 2 and len(err.strip().splitlines()) == 1 and str(run) in err, err
        assert sorted(q.relative_to(run) for q in run.rglob("*")) == before


@settings(FUZZ, max_examples=8)
@given(text=st.binary(max_size=40) | st.text(max_size=40).map(str.encode))
def test_fuzz_toml_config(fx, text):
    w = fresh(fx, "toml")
    cfg = w / "c.toml"
    cfg.write_bytes(text)
    rc, err = cli(["train", "--data", fx["data"], "--backbone", fx["bb"], "--out", w / "r",
                   "--config", cfg, "--size", "tiny", "--steps", "0"])
    assert "Traceback" not in err and "internal error" not in err, err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert not (w / "r").exists()


# -- mp4 ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def v21(tmp_path_factory):
    from lerobot_v21 import make_v21

    root = tmp_path_factory.mktemp("fuzzv21") / "v21"
    make_v21(root, n=2)
    return root


@settings(FUZZ, max_examples=10)
@given(how=corruption)
@example(how=("flip", 2766, 128))  # undecodable metadata (UnicodeDecodeError inside PyAV)
def test_fuzz_mp4(fx, v21, how):
    from rsclviz.datasets.reader import open_dataset

    w = fresh(fx, "mp4")
    d = w / "v21"
    shutil.copytree(v21, d)
    p = d / "videos/chunk-000/observation.images.front/episode_000000.mp4"
    p.write_bytes(corrupt(p.read_bytes(), how))
    ds = open_dataset(d)  # videos are decoded when loaded
    try:
        ep = ds.load_episode(0)
    except RsclvizError as e:
        msg = str(e)
        assert "\n" not in msg and str(p) in msg, msg
    else:
        assert ep.images["front"].shape == (6, 16, 24, 3)


# -- plain regression tests for the defects named in issue 13 ---------------------------------

def one_line(rc_err) -> str:
    rc, err = rc_err
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("rsclviz: error: "), (rc, err)
    return lines[0]


def test_truncated_and_crc_damaged_npz_are_one_line(fx):
    w = fresh(fx, "reg-npz")
    good = fx["bundle"].read_bytes()
    (w / "t.npz").write_bytes(good[: len(good) // 2])
    assert "not a valid .npz (zip) archive" in one_line(cli(["bundle", "info", w / "t.npz"]))
    info = zipfile.ZipFile(fx["bundle"]).getinfo("embeddings.npy")
    at = info.header_offset + 30 + len(info.filename) + 100  # inside the member's data
    (w / "c.npz").write_bytes(flip(good, at, 0xFF))
    msg = one_line(cli(["analyze", w / "c.npz", "--out", w / "r", "--no-figures"]))
    assert "member 'embeddings.npy': damaged (Bad CRC-32" in msg
    assert not (w / "r").exists()


def test_a_36_tib_declared_shape_is_refused_before_allocating(fx):
    w = fresh(fx, "reg-huge")
    with zipfile.ZipFile(w / "h.npz", "w") as z:
        z.writestr("embeddings.npy", npy_bytes((1 << 22, 1 << 21), data=b"\0" * 80))
    msg = one_line(cli(["view", w / "h.npz", "--save", w / "v.rrd"]))
    assert "header declares shape (4194304, 2097152) float32 (32.0 TiB) but only 80 bytes" in msg
    (w / "h.npy").write_bytes(npy_bytes((1 << 22, 1 << 21), data=b"\0" * 80))
    with pytest.raises(RsclvizError, match=r"h\.npy: truncated or corrupt"):
        from rsclviz.io import read_npy
        read_npy(w / "h.npy")
    assert not (w / "v.rrd").exists()


def test_declared_sizes_above_the_limit_name_the_limit(fx, monkeypatch):
    from rsclviz.io import read_npy, read_npz

    w = fresh(fx, "reg-limit")
    np.save(w / "a.npy", np.zeros(1000, np.float32))
    monkeypatch.setenv("RSCLVIZ_MAX_ARRAY_BYTES", "1000")
    with pytest.raises(RsclvizError, match=r"\(3\.9 KiB\), more than the limit of 1000 bytes"):
        read_npy(w / "a.npy")
    np.savez(w / "a.npz", x=np.zeros(200, np.float32), y=np.zeros(200, np.float32))
    with pytest.raises(RsclvizError, match=r"a\.npz: its members declare 1\.6 KiB of array data, more than the limit of 1000 bytes"):
        read_npz(w / "a.npz")
    # a deflated member cannot expand more than deflate allows
    with zipfile.ZipFile(w / "z.npz", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("x.npy", npy_bytes((4,), data=b"\0" * 16))
    raw = bytearray((w / "z.npz").read_bytes())
    cd = raw.rfind(b"PK\x01\x02")  # central directory entry: uncompressed size at +24
    raw[cd + 24:cd + 28] = struct.pack("<I", 1 << 31)
    (w / "z.npz").write_bytes(bytes(raw))
    monkeypatch.delenv("RSCLVIZ_MAX_ARRAY_BYTES")
    with pytest.raises(RsclvizError, match=r"member 'x\.npy': corrupt \(declares 2\.0 GiB from"):
        read_npz(w / "z.npz")


def test_garbage_is_not_called_pickled_and_pickles_are_named(fx):
    from rsclviz.io import read_npy

    w = fresh(fx, "reg-garbage")
    (w / "g.npy").write_bytes(b"just some text\n")
    with pytest.raises(RsclvizError, match=r"g\.npy: not an \.npy or \.npz array file \(it starts with b'just som'\)"):
        read_npy(w / "g.npy")
    import pickle
    (w / "p.npy").write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(RsclvizError, match="a Python pickle, which rsclviz never loads"):
        read_npy(w / "p.npy")
    np.save(w / "o.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(RsclvizError, match=r"holds Python objects \(dtype object\)"):
        read_npy(w / "o.npy")


@pytest.mark.filterwarnings("ignore:Stored array in format 3.0")
def test_npy_format_3_0_is_read_and_its_object_arrays_refused(fx):
    """numpy writes format 3.0 (a UTF-8 header) for structured dtypes with non-latin-1 field
    names; regression: such files were refused as an unsupported version."""
    from numpy.lib import format as npf

    from rsclviz.io import read_npy, read_npz

    w = fresh(fx, "reg-npy3")
    a = np.zeros(5, dtype=[("\u03b1", "<f4"), ("\u0436", "<i8")])
    a["\u03b1"], a["\u0436"] = np.arange(5) / 2, np.arange(5) * 3
    np.save(w / "s.npy", a)
    with open(w / "s.npy", "rb") as f:
        assert npf.read_magic(f) == (3, 0)
    got = read_npy(w / "s.npy")
    assert got.dtype == a.dtype and np.array_equal(got, a)
    np.savez(w / "s.npz", s=a, plain=np.arange(3))
    got = read_npz(w / "s.npz")
    assert got["s"].dtype == a.dtype and np.array_equal(got["s"], a)
    assert np.array_equal(got["plain"], np.arange(3))
    np.save(w / "o.npy", np.zeros(2, dtype=[("\u0436", object)]), allow_pickle=True)
    with open(w / "o.npy", "rb") as f:
        assert npf.read_magic(f) == (3, 0)
    with pytest.raises(RsclvizError, match=r"o\.npy: holds Python objects"):
        read_npy(w / "o.npy")
    raw = (w / "s.npy").read_bytes()
    (w / "t.npy").write_bytes(raw[:12])  # the header cut off
    with pytest.raises(RsclvizError, match=r"t\.npy: not a readable \.npy array"):
        read_npy(w / "t.npy")


def test_meta_at_a_missing_file_is_one_line(fx):
    w = fresh(fx, "reg-meta")
    b = Bundle.load(fx["bundle"])
    for k in ("embeddings", "states", "episode"):
        np.save(w / f"{k}.npy", getattr(b, k))
    args = ["bundle", "from-arrays", "--embeddings", w / "embeddings.npy", "--states",
            w / "states.npy", "--episode", w / "episode.npy", "--out", w / "o.npz"]
    assert one_line(cli(args + ["--meta", f"@{w / 'nope.json'}"])).endswith(
        f"{w / 'nope.json'}: no such file (meta @FILE)")
    (w / "m.json").write_text("[1, 2]")
    assert one_line(cli(args + ["--meta", f"@{w / 'm.json'}"])).endswith(
        f"{w / 'm.json'}: expected a JSON object, got list")
    assert not (w / "o.npz").exists()


def edit_json(path: Path, fn) -> None:
    obj = json.loads(path.read_text())
    fn(obj)
    path.write_text(json.dumps(obj))


@pytest.mark.parametrize("edit, message", [
    (lambda i: i.update(total_frames="48"), "'total_frames' must be an integer, got '48'"),
    (lambda i: i["features"]["observation.images.front"].update(shape=[16]),
     "camera feature 'observation.images.front' shape must be [height, width, channels]"),
    (lambda i: i["features"]["observation.images.front"].update(shape=[16, 16, 2]),
     "shape [16, 16, 2] has 2 channels, not 1 (grey, depth), 3 (RGB) or 4 (RGBA)"),
    (lambda i: i["features"]["observation.state"].update(shape=[0]),
     "feature 'observation.state' shape must be a list of positive integers, got [0]"),
    (lambda i: i["features"]["observation.state"].update(shape=[1 << 40]),
     "has more than 67108864 elements per frame (the limit)"),
    (lambda i: i.update(data_path="../../../etc/{chunk_index}{file_index}.parquet"),
     "points outside the dataset root"),
    (lambda i: i.update(data_path="/etc/passwd"), "/etc/passwd points outside the dataset root"),
])
def test_bad_dataset_metadata_is_one_line(fx, edit, message):
    w = fresh(fx, "reg-ds")
    d = w / "data"
    shutil.copytree(fx["data"], d)
    edit_json(d / "meta/info.json", edit)
    msg = one_line(cli(["dataset", "info", d]))
    assert str(d / "meta/info.json") in msg and message in msg, msg


def test_a_hub_cache_snapshot_of_symlinks_into_blobs_opens_and_reads(fx, tmp_path):
    """The Hugging Face hub cache: every file of snapshots/<rev>/ is a relative symlink to
    ../../blobs/<sha>, outside the snapshot directory (regression: the paths were resolved and
    every such file was refused as outside the dataset root)."""
    import hashlib

    from rsclviz.datasets.reader import open_dataset

    repo = tmp_path / "hub/datasets--me--toy"
    snap = repo / "snapshots/0123abcd"
    for f in sorted(p for p in fx["data"].rglob("*") if p.is_file()):
        blob = repo / "blobs" / hashlib.sha256(f.read_bytes()).hexdigest()
        blob.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, blob)
        link = snap / f.relative_to(fx["data"])
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(os.path.relpath(blob, link.parent), link)
    data_file = snap / "data/chunk-000/file-000.parquet"
    assert data_file.is_symlink() and not data_file.resolve().is_relative_to(snap.resolve())
    rc, err = cli(["dataset", "info", snap])
    assert rc == 0, err
    got, want = open_dataset(snap), open_dataset(fx["data"])
    assert got.num_episodes == want.num_episodes == 4 and got.cameras
    a, b = got.load_episode(1), want.load_episode(1)
    assert a.features.keys() == b.features.keys() and a.images.keys() == b.images.keys()
    for k in a.features:
        assert np.array_equal(a.features[k], b.features[k]), k
    for k in a.images:
        assert np.array_equal(a.images[k], b.images[k]), k


@pytest.mark.parametrize("template", ["data/../../elsewhere/{chunk_index}-{file_index}.parquet",
                                      "/tmp/{chunk_index}-{file_index}.parquet"])
def test_a_template_that_climbs_out_or_is_absolute_is_refused(fx, template):
    w = fresh(fx, "reg-link")
    d = w / "data"
    shutil.copytree(fx["data"], d)
    edit_json(d / "meta/info.json", lambda i: i.update(data_path=template))
    rc, err = cli(["dataset", "info", d])
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    path = template.format(chunk_index=0, file_index=0)
    assert f"{d / 'meta/info.json'}: 'data_path': {path} points outside the dataset root {d}" in err


@pytest.mark.parametrize("channels, mode", [(1, "L"), (4, "RGBA")])
def test_a_depth_or_rgba_camera_opens_and_decodes_to_rgb(fx, channels, mode):
    """Regression: camera features had to have exactly 3 channels, so a dataset with a depth
    [H, W, 1] or RGBA [H, W, 4] camera was refused at open."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    from rsclviz.datasets.reader import open_dataset

    w = fresh(fx, f"reg-ch{channels}")
    d = w / "data"
    shutil.copytree(fx["data"], d)
    key = "observation.images.front"
    edit_json(d / "meta/info.json", lambda i: i["features"][key].update(shape=[16, 16, channels]))
    f = d / "data/chunk-000/file-000.parquet"
    t = pq.read_table(f)
    rng = np.random.default_rng(channels)
    pixels = rng.integers(0, 256, (t.num_rows, 16, 16, channels), dtype=np.uint8)
    pngs = []
    for p in pixels:
        buf = io.BytesIO()
        Image.fromarray(p[..., 0] if channels == 1 else p, mode=mode).save(buf, format="PNG")
        pngs.append(buf.getvalue())
    col = pa.StructArray.from_arrays([pa.array(pngs, pa.binary()), pa.nulls(t.num_rows, pa.string())],
                                     names=["bytes", "path"])
    pq.write_table(t.set_column(t.column_names.index(key), key, col), f)
    rc, err = cli(["dataset", "info", d])
    assert rc == 0, err
    ds = open_dataset(d)
    ep = ds.load_episode(0)
    frames = ep.images["front"]
    rows = np.flatnonzero(t.column("episode_index").to_numpy() == 0)
    assert frames.shape == (len(rows), 16, 16, 3) and frames.dtype == np.uint8
    want = np.stack([np.asarray(Image.fromarray(p[..., 0] if channels == 1 else p, mode=mode)
                                .convert("RGB")) for p in pixels[rows]])
    assert np.array_equal(frames, want)


def test_image_path_outside_the_root_is_refused(fx, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from rsclviz.datasets.reader import open_dataset

    w = fresh(fx, "reg-img")
    d = w / "data"
    shutil.copytree(fx["data"], d)
    f = d / "data/chunk-000/file-000.parquet"
    t = pq.read_table(f)
    key = "observation.images.front"
    secret = tmp_path / "secret.png"
    from PIL import Image
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(secret)
    col = pa.StructArray.from_arrays([pa.nulls(t.num_rows, pa.binary()),
                                      pa.array([str(secret)] * t.num_rows)], names=["bytes", "path"])
    pq.write_table(t.set_column(t.column_names.index(key), key, col), f)
    ds = open_dataset(d)
    with pytest.raises(RsclvizError, match=r"image path: .*secret\.png points outside the dataset root"):
        ds.load_episode(0)
    rel = pa.StructArray.from_arrays([pa.nulls(t.num_rows, pa.binary()),
                                      pa.array(["../../secret.png"] * t.num_rows)], names=["bytes", "path"])
    pq.write_table(t.set_column(t.column_names.index(key), key, rel), f)
    with pytest.raises(RsclvizError, match="points outside the dataset root"):
        open_dataset(d).load_episode(0)


def test_corrupt_parquet_message_is_one_line(fx):
    w = fresh(fx, "reg-pq")
    d = w / "data"
    shutil.copytree(fx["data"], d)
    f = d / "meta/episodes/chunk-000/file-000.parquet"
    raw = f.read_bytes()
    f.write_bytes(raw[:4] + b"\xff" * 64 + raw[68:])  # the first page header destroyed
    msg = one_line(cli(["dataset", "info", d]))
    assert str(f) in msg and "cannot read parquet" in msg


def test_checkpoint_config_without_backbone_or_with_zero_heads(fx):
    w = fresh(fx, "reg-cfg")
    run = w / "run"
    shutil.copytree(fx["run"], run)
    args = ["extract", run, "--data", fx["data"], "--out", w / "x.npz"]
    edit_json(run / "config.json", lambda c: c.pop("backbone"))
    assert one_line(cli(args)).endswith(
        f"{run / 'config.json'}: needs 'backbone' with the backbone's 'path' and 'fingerprint'")
    shutil.copy(fx["run"] / "config.json", run / "config.json")
    edit_json(run / "config.json", lambda c: c["config"].update(dit_heads=0))
    assert "dit_heads must be >= 1, got 0" in one_line(cli(args))
    assert not (w / "x.npz").exists()


def test_latest_json_without_dir_or_pointing_outside(fx):
    from rsclviz.train.checkpoint import latest_checkpoint

    w = fresh(fx, "reg-latest")
    run = w / "run"
    shutil.copytree(fx["run"], run)
    ptr = run / "checkpoints/latest.json"
    for bad in ({"step": 1}, {"step": 1, "dir": "../../run"}, {"step": 1, "dir": "/etc"}, [1]):
        ptr.write_text(json.dumps(bad))
        with pytest.raises(RsclvizError, match="latest.json: (needs 'dir'|expected a JSON object)"):
            latest_checkpoint(run)
    msg = one_line(cli(["train", "--data", fx["data"], "--backbone", fx["bb"], "--out", run,
                        "--resume", "--no-progress"]))
    assert str(ptr) in msg


def test_a_file_that_is_not_a_checkpoint_is_named_not_its_directory(fx):
    from rsclviz.policy import load_policy

    with pytest.raises(RsclvizError, match=rf"^{fx['bundle']}: not a training run or checkpoint directory"):
        load_policy(fx["bundle"])
    load_policy(fx["run"] / "config.json")  # a run's own files still name the run


def test_safetensors_header_sizes_are_checked(fx):
    from rsclviz.io import check_safetensors

    w = fresh(fx, "reg-st")
    good = (fx["run"] / "model.safetensors").read_bytes()
    (w / "a.safetensors").write_bytes(struct.pack("<Q", 1 << 60) + good[8:])
    with pytest.raises(RsclvizError, match="declares 1152921504606846976 header bytes, more than the limit of 104857600"):
        check_safetensors(w / "a.safetensors")
    (w / "b.safetensors").write_bytes(good[:-4])
    with pytest.raises(RsclvizError, match="truncated or corrupt: tensor"):
        check_safetensors(w / "b.safetensors")
    (w / "c.safetensors").write_bytes(good[:20])
    with pytest.raises(RsclvizError, match="truncated safetensors file"):
        check_safetensors(w / "c.safetensors")


def test_negative_seed_is_not_blamed_on_the_bundle(fx):
    msg = one_line(cli(["analyze", fx["bundle"], "--out", fx["work"] / "r", "--seed", "-1",
                        "--no-figures"]))
    assert str(fx["bundle"]) not in msg and "seed" in msg, msg


def test_lerobot_processor_state_file_outside_the_checkpoint_is_refused(tmp_path):
    from rsclviz.lerobot_policy import _check_processor_files

    (tmp_path / "ck").mkdir()
    (tmp_path / "x.safetensors").write_bytes(b"")
    (tmp_path / "ck/policy_preprocessor.json").write_text(
        json.dumps({"steps": [{"state_file": "../x.safetensors"}]}))
    with pytest.raises(RsclvizError, match=r"names \.\./x\.safetensors, which is outside the checkpoint"):
        _check_processor_files(tmp_path / "ck")
    (tmp_path / "ck/policy_preprocessor.json").write_text(
        json.dumps({"steps": [{"state_file": str(tmp_path / "x.safetensors")}]}))
    with pytest.raises(RsclvizError, match=r"x\.safetensors, which is outside the checkpoint"):
        _check_processor_files(tmp_path / "ck")
    (tmp_path / "ck/s.safetensors").write_bytes(b"")
    (tmp_path / "ck/policy_preprocessor.json").write_text(
        json.dumps({"steps": [{"state_file": "s.safetensors"}]}))
    _check_processor_files(tmp_path / "ck")


def test_lerobot_processor_state_files_may_be_hub_cache_blob_links(tmp_path):
    """In the hub cache the checkpoint's files are symlinks to ../../blobs/<sha> (regression:
    resolving them refused every such checkpoint)."""
    from rsclviz.lerobot_policy import _check_processor_files

    blob = tmp_path / "blobs/5e1f"
    blob.parent.mkdir()
    blob.write_bytes(b"")
    snap = tmp_path / "snapshots/rev"
    snap.mkdir(parents=True)
    name = "policy_preprocessor_step_3_normalizer_processor.safetensors"
    os.symlink(os.path.relpath(blob, snap), snap / name)
    (snap / "policy_preprocessor.json").write_text(json.dumps({"steps": [{"state_file": name}]}))
    _check_processor_files(snap)
    (snap / "policy_preprocessor.json").write_text(json.dumps({"steps": [{"state_file": 3}]}))
    with pytest.raises(RsclvizError, match="state_file must be a file name, got 3"):
        _check_processor_files(snap)
