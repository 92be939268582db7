"""The interactive Rerun viewer: embedding bundles (+ their dataset's camera frames) as one
recording with a blueprint. What it shows is computed by `rsclviz.viz.viewer_data.prepare`
(re-exported here); this module lays it out and sends it (file, served web viewer, native viewer).

    from rsclviz.viz.viewer import prepare, save_recording
    data = prepare([Bundle.load("a.npz"), Bundle.load("b.npz")], dataset=open_dataset("data/"))
    save_recording(data, "view.rrd")          # or serve_recording(data) / spawn_recording(data)

What is logged (KEY = a bundle's entity key, from its file stem; several bundles side by side):
- `/KEY/phase/cloud`, `/KEY/scene/cloud`, `/KEY/episode/cloud` (static Points3D): the bundle's
  embeddings projected to 3-D (`rsclviz.viz.projection.project`), class ids = DTW task phase
  (`phase_labels` of the bundle's states), scene family, episode; each colouring has its own
  AnnotationContext at `/KEY/<colouring>` and its own tab in the layout;
- `/KEY/trajectories` (static LineStrips3D): one grey strip per episode, in frame order;
- `/KEY/current` (Points3D, one row per sample) and `/KEY/current_episode` (LineStrips3D, one
  row per episode): the highlighted sample and its episode's strip, which follow the cursor;
- `/camera/<camera>` (EncodedImage, JPEG via Pillow; media type static, blobs in bulk): the
  dataset's camera frame of every sample (only with a dataset);
- `/state/<dim>` (Scalars, names/colours via static SeriesLines): the proprioceptive state
  (dataset feature names when available), plotted in a window around the cursor;
- `/info` (TextDocument, markdown, one row per episode): the episode's task, scene (and episode
  metadata from the dataset), and each bundle's metrics from a report.json when given.

Timelines: `sample` (the union of the bundles' samples) and `frame` (the dataset's global frame
index), see `rsclviz.viz.viewer_data`. All temporal data is sent with `send_columns`.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path
from rsclviz.viz.serve import exposure_warning, sigterm_as_interrupt, start_server, tunnel_hint
from rsclviz.viz.viewer_data import COLOURING_TITLES, TAB10, ViewData
from rsclviz.viz.viewer_data import load_report, prepare  # noqa: F401 (re-exported: the viewer's API)

# rerun-sdk (the optional `viewer` extra), and rerun_compat which imports it, are imported inside
# the functions that send: this module, and `prepare` through it, load without it

APP_ID = "rsclviz_view"
GREY = (125, 125, 130)
BACKGROUND = (22, 22, 26)
HIGHLIGHT = (255, 60, 40)
EPISODE_HIGHLIGHT = (255, 190, 40)


# ---- blueprint --------------------------------------------------------------------------------

def _eye(positions: np.ndarray):
    """An orbit eye framing the cloud: looking at the centre of its robust bounding box (2nd to
    98th percentile per axis) from the PC1/PC2 side, a little above, at a distance that fits it."""
    from rsclviz.viz.rerun_compat import eye_controls

    p = np.asarray(positions, np.float64)
    lo, hi = np.quantile(p, [0.02, 0.98], axis=0) if len(p) else (np.zeros(3), np.ones(3))
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo)) / 2 or 1.0
    direction = np.array([0.3, -1.0, 0.75])
    eye = centre + 1.9 * radius * direction / np.linalg.norm(direction)
    return eye_controls(position=eye.tolist(), look_target=centre.tolist(), eye_up=[0.0, 0.0, 1.0])


def blueprint(data: ViewData):
    """The layout: tabs per colouring (one 3-D view per bundle side by side), cameras and the
    info text, the state plot (a window of `data.window` samples around the cursor)."""
    import rerun.blueprint as rrb

    from rsclviz.viz.rerun_compat import time_panel

    tabs = []
    for c in data.colourings:
        views3d = []
        for v in data.views:
            if c not in v.classes:
                continue
            views3d.append(rrb.Spatial3DView(
                origin=f"/{v.key}", name=f"{v.name} · {COLOURING_TITLES[c]}",
                contents=[f"+ /{v.key}/{c}/**", f"+ /{v.key}/trajectories",
                          f"+ /{v.key}/current_episode", f"+ /{v.key}/current"],
                background=BACKGROUND, line_grid=rrb.LineGrid3D(visible=False),
                eye_controls=_eye(v.positions)))
        tabs.append(rrb.Horizontal(*views3d, name=COLOURING_TITLES[c]))
    top = rrb.Tabs(*tabs, active_tab=0, name="embeddings")
    step = np.diff(data.frame)[np.diff(data.episode) == 0]
    fstep = int(np.median(step)) if len(step) else 1
    window = [
        rrb.VisibleTimeRange("sample", start=rrb.TimeRangeBoundary.cursor_relative(seq=-data.window),
                             end=rrb.TimeRangeBoundary.cursor_relative(seq=data.window)),
        rrb.VisibleTimeRange("frame",
                             start=rrb.TimeRangeBoundary.cursor_relative(seq=-data.window * fstep),
                             end=rrb.TimeRangeBoundary.cursor_relative(seq=data.window * fstep)),
    ]
    plot = rrb.TimeSeriesView(origin="/state", name="proprioceptive state", time_ranges=window)
    text = rrb.TextDocumentView(origin="/info", name="episode")
    if data.cameras:
        cams = rrb.Horizontal(*[rrb.Spatial2DView(origin=f"/camera/{c}", name=c)
                                for c in data.cameras])
        middle = rrb.Horizontal(cams, text, column_shares=[len(data.cameras), 2.2])
        body = rrb.Vertical(top, middle, plot, row_shares=[5.0, 2.6, 2.4])
    else:
        body = rrb.Vertical(top, rrb.Horizontal(plot, text, column_shares=[3, 1.2]),
                            row_shares=[6.0, 3.0])
    return rrb.Blueprint(body, rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         time_panel(state="collapsed", timeline="sample"))


# ---- logging ----------------------------------------------------------------------------------

def log_view(rec: Any, data: ViewData) -> None:
    """Log `data` into the RecordingStream `rec` (static data with `log`, everything temporal in
    bulk with `send_columns`)."""
    import rerun as rr

    rec.send_recording_name(data.title)
    u = data.n_samples
    sample_t = np.arange(u, dtype=np.int64)

    def times(rows: np.ndarray) -> list:
        return [rr.TimeColumn("sample", sequence=sample_t[rows]),
                rr.TimeColumn("frame", sequence=data.global_frame[rows])]

    ep_start = np.flatnonzero(np.r_[True, data.episode[1:] != data.episode[:-1]])
    for v in data.views:
        b = v.bundle
        for c, ids in v.classes.items():
            desc = [rr.AnnotationInfo(id=i, label=lab, color=tuple(int(x) for x in col))
                    for i, (lab, col) in enumerate(zip(data.labels[c], data.colours[c]))]
            rec.log(f"/{v.key}/{c}", rr.AnnotationContext(desc), static=True)
            rec.log(f"/{v.key}/{c}/cloud", rr.Points3D(v.positions, class_ids=ids, radii=-2.5),
                    static=True)
        # rows of each episode in frame order (bundle validation: frames increase within episode)
        order = np.argsort(v.sample, kind="stable")  # frame order within each episode
        strips = {}
        for e in dict.fromkeys(int(x) for x in b.episode[order]):
            strips[e] = v.positions[order][b.episode[order] == e]
        rec.log(f"/{v.key}/trajectories",
                rr.LineStrips3D(list(strips.values()), colors=GREY, radii=-0.6), static=True)
        # the current sample, one row per bundle row
        rec.log(f"/{v.key}/current", rr.Points3D.from_fields(colors=HIGHLIGHT, radii=-7.0),
                static=True)
        rows = np.argsort(v.sample, kind="stable")
        rec.send_columns(f"/{v.key}/current", indexes=times(v.sample[rows]),
                         columns=rr.Points3D.columns(positions=v.positions[rows]))
        # the current episode's strip, one row per episode start (empty where the bundle lacks it)
        rec.log(f"/{v.key}/current_episode",
                rr.LineStrips3D.from_fields(colors=EPISODE_HIGHLIGHT, radii=-1.6), static=True)
        cur = [strips.get(int(data.episode[s]), np.zeros((0, 3), np.float32)) for s in ep_start]
        rec.send_columns(f"/{v.key}/current_episode", indexes=times(ep_start),
                         columns=rr.LineStrips3D.columns(strips=cur))

    for cam, blobs in data.cameras.items():
        rec.log(f"/camera/{cam}", rr.EncodedImage.from_fields(media_type="image/jpeg"), static=True)
        rec.send_columns(f"/camera/{cam}", indexes=times(sample_t),
                         columns=rr.EncodedImage.columns(blob=blobs))

    for j, name in enumerate(data.state_names):
        col = TAB10[j % len(TAB10)]
        rec.log(f"/state/{name}", rr.SeriesLines(names=name, colors=col, widths=1.5), static=True)
        rec.send_columns(f"/state/{name}", indexes=times(sample_t),
                         columns=rr.Scalars.columns(scalars=data.states[:, j].astype(np.float64)))

    rec.send_columns("/info", indexes=times(ep_start), columns=rr.TextDocument.columns(
        text=[data.episode_text[int(data.episode[s])] for s in ep_start],
        media_type=["text/markdown"] * len(ep_start)))


def _stream() -> Any:
    import rerun as rr

    return rr.RecordingStream(APP_ID, send_properties=True)


def _send_all(rec: Any, data: ViewData) -> None:
    """Blueprint (made active at once, even where a viewer remembers another layout for this
    app id) and all data into `rec`, then flush and disconnect."""
    try:
        rec.send_blueprint(blueprint(data), make_active=True, make_default=True)
        log_view(rec, data)
        rec.flush()
    finally:
        rec.disconnect()


def save_recording(data: ViewData, path: str | os.PathLike) -> Path:
    """Write the recording (with its blueprint) to `path` (.rrd), atomically."""
    path = Path(path)
    if path.suffix != ".rrd":
        raise RsclvizError(f"{path}: the recording file must end in .rrd")
    if path.is_dir():
        raise RsclvizError(f"{path}: is a directory")
    with atomic_path(path, suffix=".rrd") as tmp:
        rec = _stream()
        rec.save(tmp)
        _send_all(rec, data)
    return path


def serve_recording(data: ViewData, grpc_port: int = 9876, web_port: int = 9090,
                    bind: str = "127.0.0.1", wait: bool = True,
                    echo: Callable[[str], None] = print, server_memory_limit: str = "1GiB") -> Any:
    """Serve the recording over gRPC plus a web viewer, both on `bind` (loopback by default; any
    other address prints a one-line warning on stderr), and print the URL to open (no browser is
    started). Returns the server's handle (`rsclviz.viz.serve.RerunServer`: `.url`, `.stop()`,
    a context manager). With `wait`, blocks until Ctrl-C / SIGTERM, then stops the server."""
    # SIGTERM is handled from before the URL is printed (a supervisor may stop us as soon as it
    # reads it): before the URL it interrupts (exit 130), after it it is a normal stop
    with sigterm_as_interrupt() if wait else contextlib.nullcontext():
        return _serve(data, grpc_port, web_port, bind, wait, echo, server_memory_limit)


def _serve(data: ViewData, grpc_port: int, web_port: int, bind: str, wait: bool,
           echo: Callable[[str], None], server_memory_limit: str) -> Any:
    from urllib.parse import quote

    from rsclviz.viz.rerun_compat import connect_grpc

    server = start_server(grpc_port, web_port, bind, server_memory_limit=server_memory_limit)
    announced = False
    try:
        warning = exposure_warning(server.bind, grpc_port, web_port)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
        rec = _stream()
        connect_grpc(rec, server.uri)
        _send_all(rec, data)
        host = f"[{server.url_host}]" if ":" in server.url_host else server.url_host
        uri = f"rerun+http://{host}:{grpc_port}/proxy"
        server.url = f"http://{host}:{web_port}/?url={quote(uri, safe='')}"
        announced = True  # from here a reader may have the URL: SIGTERM is a normal stop
        echo(f"serving {data.n_samples} samples: open {server.url}")
        tunnel = tunnel_hint(server.bind, grpc_port, web_port)
        if tunnel:
            echo(f"(from another machine, tunnel both ports first: {tunnel})")
        echo(f"(native viewer: rerun {uri}; Ctrl-C to stop)")
        if wait:
            server.wait()
    except KeyboardInterrupt:
        server.stop()
        if not (announced and wait):
            raise
    except BaseException:
        server.stop()
        raise
    return server


def has_display() -> bool:
    """Whether a native window can open (always assumed on macOS/Windows)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def spawn_recording(data: ViewData, port: int = 9876) -> None:
    """Open the native Rerun viewer and stream the recording to it (needs a display). The
    viewer's gRPC server listens on 127.0.0.1 only (`RecordingStream.spawn` leaves the CLI's
    0.0.0.0 default: the whole recording to every interface), so it is started here with the
    bundled CLI (`rsclviz.viz.serve.start_viewer`); it stays open after this returns."""
    if not has_display():
        raise RsclvizError("`spawn=True` needs a display (DISPLAY/WAYLAND_DISPLAY are not set); "
                           "use `save='FILE.rrd'` or `serve=True` instead")
    from rsclviz.viz.rerun_compat import connect_grpc
    from rsclviz.viz.serve import start_viewer

    viewer = start_viewer(port)
    try:
        rec = _stream()
        connect_grpc(rec, viewer.uri)
        _send_all(rec, data)
        viewer.check_alive("the Rerun viewer")
    except BaseException:
        viewer.stop()
        raise
    viewer.release()
