"""The Rerun viewer: the saved .rrd read back (`rerun_compat.read_recording`: entity paths, rows per
timeline, values), `rerun rrd verify`, several bundles, no dataset, the CLI (modes, errors,
atomic writes) and --serve."""

from __future__ import annotations

import io
import json
import os
import queue
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rsclviz.bundle import Bundle
from rsclviz.cli import main
from rsclviz.datasets.episode import Episode
from rsclviz.datasets.lerobot_v3 import write_dataset
from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError

pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is not installed")
from rsclviz.viz import viewer  # noqa: E402
from rsclviz.viz.projection import project  # noqa: E402
from rsclviz.viz.rerun_compat import read_recording  # noqa: E402

pytestmark = pytest.mark.filterwarnings("error::DeprecationWarning")

CAMS = ("front", "wrist")
STATE_NAMES = ["x", "y", "z", "grip"]
LENGTHS = (12, 10, 13, 11)
FAMILIES = ("kitchen", "desk", "kitchen", "desk")
STRIDE = 2


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RSCLVIZ_CACHE", str(tmp_path / "cache"))


def _frames(e: int, t: int, cam: int) -> np.ndarray:
    """Smooth, distinct images: a gradient whose level encodes (episode, frame, camera)."""
    yy, xx = np.mgrid[0:16, 0:16]
    base = 20 * e + 7 * cam
    img = np.stack([xx * 8 + base, yy * 8 + 3 * t, np.full_like(xx, 40 + 15 * t)], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("view") / "data"
    eps = []
    for e, t in enumerate(LENGTHS):
        ts = np.linspace(0, 1, t, dtype=np.float32)
        state = np.stack([ts, ts ** 2 + e, np.sin(3 * ts), np.full(t, 0.1 * e)], 1)
        state = state.astype(np.float32)
        eps.append(Episode(
            index=e, task=("open the door" if e % 2 == 0 else "reach"),
            features={"observation.state": state, "action": np.zeros((t, 2), np.float32)},
            images={c: np.stack([_frames(e, i, k) for i in range(t)]) for k, c in enumerate(CAMS)},
            meta={"family_name": FAMILIES[e], "variant": e, "success": e != 3,
                  "task_name": "open_door" if e % 2 == 0 else "reach"}))
    write_dataset(root, eps, fps=10, feature_names={"observation.state": STATE_NAMES,
                                                    "action": ["a0", "a1"]}, progress=False)
    return root


def _bundle(ds_root: Path, out: Path, seed: int = 0, rows: slice = slice(None)) -> Bundle:
    ds = open_dataset(ds_root)
    emb, st, ep, fr, sc, task = [], [], [], [], [], []
    rng = np.random.default_rng(seed)
    for e in ds.episode_indices:
        x = ds.load_episode(e, images=False)
        f = np.arange(0, x.length, STRIDE)[rows]
        s = x.features["observation.state"][f]
        st.append(s)
        emb.append(np.concatenate([s, rng.normal(size=(len(f), 4))], 1))
        ep.append(np.full(len(f), e))
        fr.append(f)
        sc.append(np.full(len(f), FAMILIES[e]))
        task.append(np.full(len(f), x.task))
    b = Bundle(np.concatenate(emb), np.concatenate(st), np.concatenate(ep), np.concatenate(fr),
               scene=np.concatenate(sc), task=np.concatenate(task), meta={"name": out.stem},
               source=str(out))
    b.save(out)
    return Bundle.load(out)


@pytest.fixture(scope="module")
def bundles(dataset_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("bundles")
    return (_bundle(dataset_dir, d / "alpha.npz", 0),
            _bundle(dataset_dir, d / "beta.npz", 1, slice(0, None, 2)))  # every other sample


def _blueprints(path: Path) -> int:
    """How many blueprint stores the .rrd holds."""
    try:
        import rerun.chunk as rc
    except ImportError:  # rerun-sdk < 0.41: no Python reader of blueprints; ask the CLI
        r = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "print", str(path)],
                           capture_output=True, text=True, timeout=120, check=True,
                           env={**os.environ, "RERUN_ANALYTICS": "off"})
        # `StoreId(Blueprint, "app", "id")` (0.26), `StoreId { kind: Blueprint, id: "id" }` (0.24)
        ids = {re.findall(r'"([^"]*)"', body)[-1]
               for body in re.findall(r"StoreId\s*[({]([^)}]*)[)}]", r.stdout) if "Blueprint" in body}
        return len(ids)
    return len(rc.RrdReader(path).blueprints())


def _read(path: Path) -> dict:
    """{(entity, static): [record batches]} of the .rrd's recording store."""
    assert _blueprints(path) == 1  # the layout travels with the file
    return read_recording(path)


def _column(batches, name: str) -> list:
    vals = []
    for rb in batches:
        if name in rb.schema.names:
            vals += rb.column(name).to_pylist()
    return vals


def _rows(batches) -> int:
    return sum(rb.num_rows for rb in batches)


def _save(tmp_path, bundles, dataset_dir=None, **kw) -> Path:
    ds = open_dataset(dataset_dir) if dataset_dir is not None else None
    data = viewer.prepare(list(bundles), dataset=ds, n_phases=4, **kw)
    return viewer.save_recording(data, tmp_path / "view.rrd")


def test_recording_contents(tmp_path, bundles, dataset_dir):
    a = bundles[0]
    path = _save(tmp_path, [a], dataset_dir)
    got = _read(path)
    n = a.n
    ents = {e for e, _ in got}
    expected = {"/alpha/phase", "/alpha/phase/cloud", "/alpha/scene", "/alpha/scene/cloud",
                "/alpha/episode", "/alpha/episode/cloud", "/alpha/trajectories", "/alpha/current",
                "/alpha/current_episode", "/info", "/camera/front", "/camera/wrist",
                *(f"/state/{s}" for s in STATE_NAMES)}
    assert expected <= ents

    # static clouds: the 3-D projection, class ids from phases / scenes / episodes
    xyz = project(a.embeddings, "pca", 3)
    cloud = got[("/alpha/phase/cloud", True)]
    np.testing.assert_allclose(np.array(_column(cloud, "Points3D:positions")[0]), xyz, rtol=1e-6)
    scene_ids = np.array(_column(got[("/alpha/scene/cloud", True)], "Points3D:class_ids")[0])
    np.testing.assert_array_equal(scene_ids, (a.scene == "kitchen").astype(int))  # desk=0, kitchen=1
    ep_ids = np.array(_column(got[("/alpha/episode/cloud", True)], "Points3D:class_ids")[0])
    np.testing.assert_array_equal(ep_ids, a.episode)
    ctx = _column(got[("/alpha/scene", True)], "AnnotationContext:context")[0][0]
    assert [c["class_description"]["info"]["label"] for c in ctx] == ["desk", "kitchen"]
    strips = _column(got[("/alpha/trajectories", True)], "LineStrips3D:strips")[0]
    assert [len(s) for s in strips] == [int((a.episode == e).sum()) for e in range(4)]

    # the current sample: one row per sample on both timelines, positions = the projection
    cur = got[("/alpha/current", False)]
    assert _rows(cur) == n
    assert _column(cur, "sample") == list(range(n))
    starts = np.cumsum([0, *LENGTHS[:-1]])
    assert _column(cur, "frame") == (starts[a.episode] + a.frame).tolist()
    np.testing.assert_allclose(np.concatenate(_column(cur, "Points3D:positions")), xyz, rtol=1e-6)
    assert _rows(got[("/alpha/current_episode", False)]) == 4

    # one JPEG per sample and camera, showing that sample's dataset frame
    from PIL import Image

    for k, cam in enumerate(CAMS):
        blobs = _column(got[(f"/camera/{cam}", False)], "EncodedImage:blob")
        assert len(blobs) == n
        assert _column(got[(f"/camera/{cam}", True)], "EncodedImage:media_type") == [["image/jpeg"]]
        for i in (0, n // 2, n - 1):
            img = np.asarray(Image.open(io.BytesIO(bytes(blobs[i][0]))))
            ref = _frames(int(a.episode[i]), int(a.frame[i]), k)
            assert np.abs(img.astype(int) - ref).mean() < 6

    # states: one scalar row per sample, equal to the bundle's states
    for j, s in enumerate(STATE_NAMES):
        sc = got[(f"/state/{s}", False)]
        assert _column(sc, "sample") == list(range(n))
        np.testing.assert_allclose(np.concatenate(_column(sc, "Scalars:scalars")), a.states[:, j], rtol=1e-6)
    # info: one markdown document per episode with task and scene
    texts = _column(got[("/info", False)], "TextDocument:text")
    assert len(texts) == 4 and "open the door" in texts[0][0] and "kitchen" in texts[0][0]
    assert "success: no" in texts[3][0]


def test_rerun_rrd_verify(tmp_path, bundles, dataset_dir):
    path = _save(tmp_path, bundles, dataset_dir)
    rerun = Path(sys.executable).parent / "rerun"
    r = subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True,
                       timeout=120, env={**os.environ, "RERUN_ANALYTICS": "off"})
    assert r.returncode == 0, r.stderr
    assert "without error" in r.stdout + r.stderr


def test_two_bundles_share_the_time_cursor(tmp_path, bundles, dataset_dir):
    a, b = bundles  # b holds every other sample of a
    got = _read(_save(tmp_path, [a, b], dataset_dir))
    assert _column(got[("/alpha/current", False)], "sample") == list(range(a.n))
    # b's rows sit at the union sample of their (episode, frame)
    key = {(int(e), int(f)): i for i, (e, f) in enumerate(zip(a.episode, a.frame))}
    beta = got[("/beta/current", False)]
    assert _column(beta, "sample") == [key[(int(e), int(f))] for e, f in zip(b.episode, b.frame)]
    np.testing.assert_allclose(np.concatenate(_column(beta, "Points3D:positions")),
                               project(b.embeddings, "pca", 3), rtol=1e-6)
    assert len(_column(got[("/camera/front", False)], "EncodedImage:blob")) == a.n  # cameras once
    assert {"/beta/phase/cloud", "/beta/trajectories"} <= {e for e, _ in got}


def test_without_dataset_and_with_report(tmp_path, bundles):
    a = bundles[0]
    report = {"representations": [{"name": "x", "source": a.source,
                                   "cknna": {"value": 0.5, "cross_episode": {"value": 0.25}},
                                   "phase_accuracy": {"value": 0.8, "ci95": [0.7, 0.9]},
                                   "scene_accuracy": None}]}
    rp = tmp_path / "report.json"
    rp.write_text(json.dumps(report))
    data = viewer.prepare([a], report=viewer.load_report(rp), n_phases=4)
    got = _read(viewer.save_recording(data, tmp_path / "v.rrd"))
    assert not any(e.startswith("/camera") for e, _ in got)
    assert {f"/state/s{j}" for j in range(4)} <= {e for e, _ in got}  # no dataset: generic names
    text = _column(got[("/info", False)], "TextDocument:text")[0][0]
    assert "0.500 (0.250)" in text and "80.0% [70.0, 90.0]" in text
    frames = _column(got[("/alpha/current", False)], "frame")
    assert frames == sorted(frames) and len(set(frames)) == a.n  # global frame index still unique


def test_cli_save(tmp_path, bundles, dataset_dir, capsys):
    out = tmp_path / "out" / "v.rrd"
    assert main(["view", bundles[0].source, bundles[1].source, "--data", str(dataset_dir),
                 "--save", str(out), "--phases", "4", "--cameras", "wrist"]) == 0
    assert "wrote" in capsys.readouterr().out
    got = _read(out)
    assert "/camera/wrist" in {e for e, _ in got} and "/camera/front" not in {e for e, _ in got}
    assert [p.name for p in out.parent.iterdir()] == ["v.rrd"]


@pytest.mark.parametrize("args, message", [
    ([], "choose exactly one of"),
    (["--save", "X.rrd", "--serve"], "got --save and --serve"),
    (["--save", "X.txt"], "must end in .rrd"),
    (["--save", "X.rrd", "--projection", "mds"], "unknown 'mds'"),
    (["--save", "X.rrd", "--cameras", "nope", "--data", "DATA"], "no camera 'nope'"),
    (["--save", "X.rrd", "--report", "missing.json"], "no such report"),
])
def test_cli_errors_one_line(tmp_path, bundles, dataset_dir, capsys, args, message):
    args = [a.replace("X.", str(tmp_path / "X.")).replace("DATA", str(dataset_dir)) for a in args]
    assert main(["view", bundles[0].source, *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not list(tmp_path.glob("X*"))


def test_cli_spawn_without_display(bundles, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert main(["view", bundles[0].source, "--spawn"]) == 2
    assert "--spawn needs a display" in capsys.readouterr().err


def _fake_viewer_cli(tmp_path: Path) -> tuple[Path, Path]:
    """A `rerun` for RERUN_CLI_PATH that records its arguments and runs the real CLI's gRPC
    server with them (`--serve-grpc`: the viewer's server without a window, which needs no
    display); exec keeps the pid, so its listening sockets are the process's own."""
    from rsclviz.viz.serve import rerun_cli_path

    real, args = rerun_cli_path(), tmp_path / "args.txt"
    fake = tmp_path / "rerun"
    fake.write_text(f'#!/bin/sh\nprintf "%s\\n" "$@" > "{args}"\nexec "{real}" --serve-grpc "$@"\n')
    fake.chmod(0o755)
    return fake, args


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the listening sockets in /proc")
def test_spawn_starts_the_viewer_on_loopback_only(tmp_path, bundles, monkeypatch, free_port):
    """Regression (issue 15): RecordingStream.spawn starts `rerun --port N`, whose gRPC server
    (the whole recording) listens on 0.0.0.0. The viewer is started with --bind 127.0.0.1, gets
    the recording and stays open after spawn_recording returns."""
    from rsclviz.viz.serve import listening_addresses

    fake, args = _fake_viewer_cli(tmp_path)
    monkeypatch.setenv("RERUN_CLI_PATH", str(fake))
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setenv("RERUN_ANALYTICS", "off")
    data = viewer.prepare([bundles[0]], n_phases=4)
    port = free_port()
    before = _children(os.getpid())
    viewer.spawn_recording(data, port=port)
    (pid,) = _children(os.getpid()) - before
    try:
        argv = args.read_text().splitlines()
        assert argv[argv.index("--bind") + 1] == "127.0.0.1"
        assert argv[argv.index("--port") + 1] == str(port) and "--expect-data-soon" in argv
        assert _listeners(port) == {("127.0.0.1", port)}
        assert listening_addresses(pid, (port,)) == {port: {"127.0.0.1"}}
        assert _refused("127.0.0.2", port)
        time.sleep(0.5)
        assert not _gone(pid)  # left open for the user
    finally:
        os.kill(pid, 15)
        os.waitpid(pid, 0)


def test_spawn_without_a_usable_display_is_one_line(bundles, monkeypatch, capsys, free_port):
    """DISPLAY set but no X server there: the viewer listens, then exits; the error is one line
    (the viewer's own) and no viewer is left running."""
    monkeypatch.setenv("DISPLAY", ":4242")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("RERUN_ANALYTICS", "off")
    monkeypatch.setattr(sys, "platform", "linux")
    port = free_port()
    before = _children(os.getpid())
    assert main(["view", bundles[0].source, "--spawn", "--phases", "4", "--grpc-port", str(port)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("rsclviz: error: the Rerun viewer "), err
    assert all(_gone(p) for p in _children(os.getpid()) - before)
    assert _listeners(port) == set()


def test_cli_spawn_port_in_use_is_checked_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DISPLAY", ":0")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        taken = s.getsockname()[1]
        assert main(["view", str(tmp_path / "missing.npz"), "--spawn", "--grpc-port", str(taken)]) == 2
    assert capsys.readouterr().err == (f"rsclviz: error: --grpc-port: {taken} is in use on 127.0.0.1 "
                                       "(another Rerun viewer?); close it or pick another port\n")


def test_dataset_mismatch_is_one_line(tmp_path, dataset_dir):
    b = Bundle(np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32), np.array([7, 7, 7]),
               np.array([0, 1, 2]), source=str(tmp_path / "b.npz"))
    b.save(tmp_path / "b.npz")
    with pytest.raises(RsclvizError, match="has no episode 7"):
        viewer.prepare([b], dataset=open_dataset(dataset_dir))
    b2 = Bundle(np.zeros((2, 2), np.float32), np.zeros((2, 2), np.float32), np.array([1, 1]),
                np.array([0, 50]))
    with pytest.raises(RsclvizError, match="episode 1 has 10 frames"):
        viewer.prepare([b2], dataset=open_dataset(dataset_dir))


def test_save_is_atomic(tmp_path, bundles, monkeypatch):
    data = viewer.prepare([bundles[0]], n_phases=4)
    out = tmp_path / "out" / "v.rrd"
    out.parent.mkdir()
    out.write_bytes(b"old")

    def boom(rec, d):
        raise RuntimeError("disk full")

    monkeypatch.setattr(viewer, "log_view", boom)
    with pytest.raises(RuntimeError):
        viewer.save_recording(data, out)
    assert out.read_bytes() == b"old" and [p.name for p in out.parent.iterdir()] == ["v.rrd"]


def _listeners(*ports: int) -> set[tuple[str, int]]:
    """(address, port) of every LISTEN socket on `ports`, any process (read from /proc/net)."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            c = line.split()
            host, port = c[1].rsplit(":", 1)
            if c[3] == "0A" and int(port, 16) in ports:
                raw = bytes.fromhex(host)
                raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
                fam = socket.AF_INET if len(raw) == 4 else socket.AF_INET6
                out.add((socket.inet_ntop(fam, raw), int(port, 16)))
    return out


def _refused(host: str, port: int) -> bool:
    try:
        socket.create_connection((host, port), timeout=2).close()
        return False
    except ConnectionRefusedError:
        return True


def _children(pid: int) -> set[int]:
    out = set()
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.add(int(d.name))
        except (OSError, IndexError, ValueError):
            continue
    return out


def _gone(pid: int) -> bool:
    try:
        return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) == "Z"
    except OSError:
        return True


@pytest.mark.parametrize("args, message", [
    ((0, 9090), "grpc_port: 0 is not a TCP port (1-65535)"),
    ((9876, 65536), "web_port: 65536 is not a TCP port (1-65535)"),
    ((True, 9090), "grpc_port: True is not a TCP port (1-65535)"),
    ((9090, 9090), "grpc_port, web_port: both are 9090; they must differ"),
    ((9876, 9090, "localhost:1"), "bind: 'localhost:1' is not an IP address (e.g. 127.0.0.1, or "
                                  "0.0.0.0 for every interface)"),
    ((9876, 9090, "192.0.2.7"), "bind: 192.0.2.7 is not an address of this machine"),
])
def test_check_serve_errors(args, message):
    from rsclviz.viz.serve import check_serve

    with pytest.raises(RsclvizError) as e:
        check_serve(*args)
    assert str(e.value) == message


@pytest.mark.parametrize("bind", ["127.0.0.1", "0.0.0.0"])
def test_check_serve_port_in_use(bind, free_port):
    from rsclviz.viz.serve import check_serve

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        taken, free = s.getsockname()[1], free_port()
        with pytest.raises(RsclvizError) as e:
            check_serve(free, taken, bind)
        assert str(e.value) == f"web_port: port {taken} is in use on {bind}"
    if _has_ipv6_loopback():
        assert check_serve(free, taken, "[::1]") == "::1"
    else:
        assert check_serve(free, taken, bind) == bind


def _has_ipv6_loopback() -> bool:
    """Whether ::1 is configured (socket.has_ipv6 only says Python was built with IPv6)."""
    if not socket.has_ipv6:
        return False
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.parametrize("args, message", [
    (["--grpc-port", "70000"], "--grpc-port: 70000 is not a TCP port (1-65535)"),
    (["--grpc-port", "9000", "--web-port", "9000"], "--grpc-port, --web-port: both are 9000"),
    (["--bind", "nowhere"], "--bind: 'nowhere' is not an IP address"),
])
def test_cli_serve_checks_before_any_work(tmp_path, capsys, args, message):
    # the bundle does not exist: the port/address error must come first
    assert main(["view", str(tmp_path / "missing.npz"), "--serve", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_cli_bind_only_with_serve(tmp_path, capsys):
    assert main(["view", str(tmp_path / "missing.npz"), "--save", str(tmp_path / "v.rrd"),
                 "--bind", "0.0.0.0"]) == 2
    assert capsys.readouterr().err == "rsclviz: error: --bind: only with --serve\n"


def test_exposure_warning_and_tunnel():
    from rsclviz.viz.serve import exposure_warning, tunnel_hint

    for lo in ("127.0.0.1", "127.0.0.2", "::1"):
        assert exposure_warning(lo, 9876, 9090) is None
    assert exposure_warning("0.0.0.0", 9876, 9090) == (
        "serving on every interface: any machine that can reach this one can open the web viewer "
        "(port 9090) and read the gRPC server (port 9876: the whole recording: embeddings, "
        "states, camera frames)")
    assert exposure_warning("10.1.2.3", 1, 2).startswith("serving on 10.1.2.3: ")
    assert tunnel_hint("0.0.0.0", 9876, 9090) is None
    hint = tunnel_hint("127.0.0.1", 9876, 9090)
    assert re.fullmatch(r"ssh -N -L 9090:127\.0\.0\.1:9090 -L 9876:127\.0\.0\.1:9876 \S+", hint)
    assert "-L 9090:[::1]:9090 -L 9876:[::1]:9876 " in tunnel_hint("::1", 9876, 9090)


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the listening sockets in /proc")
@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_serve_listens_on_loopback_only_and_stops(tmp_path, bundles, capsys, free_port):
    from rsclviz.viz.serve import check_serve, rerun_cli_path

    data = viewer.prepare([bundles[0]], n_phases=4)
    grpc, web = free_port(), free_port()
    lines: list[str] = []
    server = viewer.serve_recording(data, grpc_port=grpc, web_port=web, wait=False, echo=lines.append)
    try:
        assert _listeners(grpc, web) == {("127.0.0.1", grpc), ("127.0.0.1", web)}
        for port in (grpc, web):  # 127.0.0.2 reaches this machine too, but only a wildcard bind
            assert _refused("127.0.0.2", port)
            socket.create_connection(("127.0.0.1", port), timeout=5).close()
        assert capsys.readouterr().err == ""  # no exposure warning on loopback
        assert server.url == f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        assert lines[0] == f"serving {data.n_samples} samples: open {server.url}"
        assert f"ssh -N -L {web}:127.0.0.1:{web} -L {grpc}:127.0.0.1:{grpc} " in lines[1]
        with urllib.request.urlopen(server.url, timeout=30) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        # what a viewer gets from the proxy: record it with a second rerun (own loopback port)
        got_path = tmp_path / "served.rrd"
        reader = subprocess.Popen([rerun_cli_path(), server.uri, "--save", str(got_path), "--bind",
                                   "127.0.0.1", "--port", str(free_port())],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            size, stable, deadline = -1, 0, time.time() + 60
            while stable < 5 and time.time() < deadline:  # until the file stops growing for 1 s
                time.sleep(0.2)
                now = got_path.stat().st_size if got_path.exists() else -1
                stable, size = (stable + 1 if now == size and now > 0 else 0), now
        finally:
            reader.terminate()
            reader.wait(30)
        got, want = _read(got_path), _read(viewer.save_recording(data, tmp_path / "v.rrd"))
        assert {k: _rows(v) for k, v in got.items()} == {k: _rows(v) for k, v in want.items()}
    finally:
        server.stop()
    assert not server.running and _gone(server.pid)
    assert _listeners(grpc, web) == set()
    assert check_serve(grpc, web) == "127.0.0.1"  # both ports free again
    server.stop()  # idempotent


def test_the_child_between_fork_and_exec_only_calls_prctl(monkeypatch):
    """Regression: the preexec function imported ctypes and dlopen'ed libc in the forked child of
    a multithreaded parent (a deadlock risk); prctl is resolved in the parent, the child only
    calls it."""
    import builtins

    from rsclviz.viz import serve

    prctl = serve._prctl()
    assert prctl is not None and callable(prctl)  # Linux: resolved in this (the parent) process
    calls = []

    def no_imports(*a, **k):
        raise AssertionError(f"import in the child: {a[0]}")

    monkeypatch.setattr(builtins, "__import__", no_imports)
    serve._die_with_parent(os.getppid(), lambda *a: calls.append(a))
    monkeypatch.undo()
    assert calls == [(1, 15)]  # PR_SET_PDEATHSIG, SIGTERM


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="Linux: PDEATHSIG and /proc")
def test_a_killed_parent_leaves_no_server_and_nothing_on_disk(tmp_path, free_port):
    """SIGKILL to the serving process: its rerun dies with it (PDEATHSIG) and no log folder is
    left in the temp dir (regression: the log lived in an rsclviz-serve-* folder that only a
    finalizer removed)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    code = ("import os, signal, sys\n"
            "from rsclviz.viz.serve import start_server\n"
            f"s = start_server({free_port()}, {free_port()})\n"
            "assert os.readlink(f'/proc/{s.pid}/fd/1').endswith(' (deleted)')  # unnamed\n"
            "print(s.pid, flush=True)\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "TMPDIR": str(tmp), "RERUN_ANALYTICS": "off"})
    assert proc.returncode == -9, proc.stderr
    pid = int(proc.stdout.split()[0])
    deadline = time.time() + 20
    while not _gone(pid) and time.time() < deadline:
        time.sleep(0.1)
    assert _gone(pid)
    assert list(tmp.iterdir()) == []


def test_log_tail_reads_the_log_back_without_moving_the_childs_offset(tmp_path):
    from rsclviz.viz import serve

    log = __import__("tempfile").TemporaryFile()
    log.write(b"\x1b[32m INFO\x1b[0m first\n2026 ERROR something broke\nlast line\n")
    log.flush()
    end = log.tell()

    class P:
        pid, returncode = 0, None

        def poll(self):
            return None

    server = serve.RerunServer(P(), log, "127.0.0.1", 1, None)
    assert server.log_tail() == "last line"
    assert server._failure() == "2026 ERROR something broke"
    assert log.tell() == end  # the child appends where it left off
    server.release()
    assert log.closed and server.log_tail() == ""


def test_serve_refuses_a_port_taken_after_the_check(monkeypatch, free_port):
    """A rerun whose gRPC port is taken keeps running with only its web viewer (0.24, 0.26):
    the server is up only once its own process holds both sockets."""
    from rsclviz.viz import serve

    monkeypatch.setattr(serve, "check_serve", lambda g, w, b: b)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        taken, web = s.getsockname()[1], free_port()
        before = _children(os.getpid())
        with pytest.raises(RsclvizError, match="the rerun server (failed to start|exited at start)"):
            serve.start_server(taken, web, timeout=30)
        assert all(_gone(p) for p in _children(os.getpid()) - before)


_STOPPED_AT_THE_URL = """
import os, signal, sys
from rsclviz.bundle import Bundle
from rsclviz.viz import viewer
data = viewer.prepare([Bundle.load(sys.argv[1])], n_phases=4)
def echo(line):
    print(line, flush=True)
    if "open http" in line:  # a supervisor stopping us the moment it reads the URL
        os.kill(os.getpid(), signal.SIGTERM)
server = viewer.serve_recording(data, grpc_port=int(sys.argv[2]), web_port=int(sys.argv[3]), echo=echo)
print("running" if server.running else "stopped", server.pid, flush=True)
"""


def test_sigterm_right_after_the_url_is_a_normal_stop(tmp_path, bundles, free_port):
    """Regression (seen as a flaky CI failure of the test below, exit -15): the SIGTERM handler
    was installed only in RerunServer.wait(), after the URL and two more lines were printed, so
    a SIGTERM sent on reading the URL could kill the command with the default action."""
    viewer.prepare([bundles[0]], n_phases=4)  # phases into the (shared) cache
    proc = subprocess.run([sys.executable, "-c", _STOPPED_AT_THE_URL, bundles[0].source,
                           str(free_port()), str(free_port())], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "RERUN_ANALYTICS": "off"})
    assert proc.returncode == 0, proc.stderr
    last = proc.stdout.strip().splitlines()[-1].split()
    assert last[0] == "stopped" and _gone(int(last[1]))


@pytest.mark.slow
def test_cli_serve_prints_a_url_that_answers(tmp_path, bundles, free_port):
    grpc, web = free_port(), free_port()
    viewer.prepare([bundles[0]], n_phases=4)  # phases into the (shared) cache: no JIT in the child
    err = tmp_path / "stderr.txt"
    proc = subprocess.Popen([sys.executable, "-m", "rsclviz", "view", bundles[0].source, "--serve",
                             "--phases", "4", "--grpc-port", str(grpc), "--web-port", str(web)],
                            stdout=subprocess.PIPE, stderr=err.open("w"), text=True,
                            env={**os.environ, "RERUN_ANALYTICS": "off"})
    lines: queue.Queue = queue.Queue()  # read in a thread: a hung server fails, not hangs, the test
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    try:
        line = ""
        deadline = time.time() + 120
        while "open http" not in line:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                if proc.poll() is not None:
                    pytest.fail(f"view --serve exited: {err.read_text()}")
                if time.time() > deadline:
                    pytest.fail(f"view --serve printed no URL in 120 s: {err.read_text()}")
        url = line.split("open ", 1)[1].strip()
        assert url == f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        assert f"-L {web}:127.0.0.1:{web} -L {grpc}:127.0.0.1:{grpc}" in lines.get(timeout=10)
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        servers = _children(proc.pid)
        assert len(servers) == 1
    finally:
        proc.terminate()  # SIGTERM: the CLI stops its rerun server and exits normally
        proc.wait(30)
    assert proc.returncode == 0, err.read_text()
    assert all(_gone(p) for p in servers)  # no orphaned rerun


def test_bundle_missing_an_episode_and_scenes(tmp_path, bundles):
    a = bundles[0]
    keep = np.flatnonzero(a.episode != 2)
    sub = Bundle(a.embeddings[keep], a.states[keep], a.episode[keep], a.frame[keep],
                 meta={"name": "sub"}, source=str(tmp_path / "sub.npz"))
    data = viewer.prepare([a, sub], n_phases=4)
    got = _read(viewer.save_recording(data, tmp_path / "v.rrd"))
    ents = {e for e, _ in got}
    assert "/sub/phase/cloud" in ents and "/sub/scene/cloud" not in ents and "/alpha/scene/cloud" in ents
    strips = _column(got[("/sub/current_episode", False)], "LineStrips3D:strips")
    assert [len(s[0]) for s in strips] == [int((sub.episode == e).sum()) for e in range(4)]
    assert len(strips[2][0]) == 0  # the episode it lacks: an empty strip, not the previous one
