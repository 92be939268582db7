"""The interactive Rerun viewer: embedding bundles (+ their dataset's camera frames) as one
recording with a blueprint.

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

Timelines: `sample` = position of (episode, frame) in the union of the bundles' samples
(episodes in order of first appearance, frames ascending; for a single bundle whose episodes are
contiguous this is its row index), and `frame` = the dataset's global frame index (episode start
+ frame; without a dataset, episode starts are the cumulative max frame + 1). All temporal data
is sent with `send_columns`. Samples a bundle lacks show that bundle's previous sample.
"""

from __future__ import annotations

import colorsys
import io
import json
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rsclviz.bundle import Bundle
from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path, one_line

COLOURINGS = ("phase", "scene", "episode")
COLOURING_TITLES = {"phase": "task phase", "scene": "scene family", "episode": "episode"}
STATE_KEY = "observation.state"
APP_ID = "rsclviz_view"

GREY = (125, 125, 130)
BACKGROUND = (22, 22, 26)
HIGHLIGHT = (255, 60, 40)
EPISODE_HIGHLIGHT = (255, 190, 40)
TAB10 = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
         (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


@dataclass
class BundleView:
    """One bundle, ready to log: its entity key, display name, 3-D positions, class ids."""

    key: str
    name: str
    bundle: Bundle
    positions: np.ndarray                 # float32 [n, 3]: the projection
    sample: np.ndarray                    # int64 [n]: union sample index of each row
    classes: dict[str, np.ndarray]        # colouring -> class ids [n] (uint16)
    metrics: str = ""                     # markdown table row for the info panel


@dataclass
class ViewData:
    """Everything a recording holds, computed once (`prepare`); logging is `log_view`."""

    views: list[BundleView]
    episode: np.ndarray                   # int64 [U]: union samples
    frame: np.ndarray                     # int64 [U]: frame within the episode
    global_frame: np.ndarray              # int64 [U]: the `frame` timeline
    states: np.ndarray                    # float32 [U, s] (first bundle holding each sample)
    state_names: list[str]
    labels: dict[str, list[str]]          # colouring -> class labels (index = class id)
    colours: dict[str, np.ndarray]        # colouring -> uint8 [n_classes, 3]
    episode_text: dict[int, str]          # episode id -> markdown
    cameras: dict[str, list[bytes]] = field(default_factory=dict)  # camera -> JPEG per sample
    projection: str = "pca"
    window: int = 100                     # samples each side of the cursor in the state plot
    title: str = "rsclviz view"

    @property
    def n_samples(self) -> int:
        return int(len(self.episode))

    @property
    def colourings(self) -> list[str]:
        """The colourings present: phase and episode always, scene when a bundle has scenes."""
        return [c for c in COLOURINGS if any(c in v.classes for v in self.views)]


# ---- preparation ------------------------------------------------------------------------------

def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_]+", "_", text).strip("_").lower()
    return s or "bundle"


def entity_keys(bundles: list[Bundle]) -> list[str]:
    """Unique entity-path keys: the bundle file's stem (else its name), slugged; `_2`, ... on
    repeats; never one of the shared top-level paths."""
    keys: list[str] = []
    for b in bundles:
        base = _slug(Path(b.source).stem if b.source else b.name)
        if base in ("camera", "state", "info"):
            base = f"{base}_bundle"
        key, i = base, 1
        while key in keys:
            i += 1
            key = f"{base}_{i}"
        keys.append(key)
    return keys


def _union_samples(bundles: list[Bundle]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(episode [U], frame [U], per bundle: union index of each row); see the module doc."""
    ep_all = np.concatenate([b.episode for b in bundles])
    fr_all = np.concatenate([b.frame for b in bundles])
    _, first = np.unique(ep_all, return_index=True)
    order_eps = ep_all[np.sort(first)]                     # episodes by first appearance
    rank = {int(e): i for i, e in enumerate(order_eps)}
    ep_rank = np.array([rank[int(e)] for e in ep_all], dtype=np.int64)
    keys = np.stack([ep_rank, fr_all], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)   # sorted by (rank, frame)
    inverse = inverse.reshape(-1)
    episode = order_eps[uniq[:, 0]].astype(np.int64)
    frame = uniq[:, 1].astype(np.int64)
    per, start = [], 0
    for b in bundles:
        per.append(inverse[start:start + b.n].astype(np.int64))
        start += b.n
    return episode, frame, per


def _palette(n: int) -> np.ndarray:
    """n distinct colours: tab10, then golden-ratio hues."""
    cols = [TAB10[i] if i < len(TAB10) else tuple(int(255 * c) for c in colorsys.hsv_to_rgb(
        (i * 0.618033988749895) % 1.0, 0.65 if i % 2 else 0.85, 0.95 if i % 3 else 0.8))
            for i in range(n)]
    return np.array(cols, dtype=np.uint8).reshape(n, 3)


def _sequential(n: int) -> np.ndarray:
    """n colours along viridis (early phases dark blue, late phases yellow)."""
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    vals = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    return (np.asarray(cmap(vals))[:, :3] * 255).round().astype(np.uint8)


def _state_names(bundles: list[Bundle], dataset: Any) -> list[str]:
    s = bundles[0].states.shape[1]
    names = None
    if dataset is not None:
        spec = dataset.features.get(STATE_KEY, {})
        cand = spec.get("names")
        if isinstance(cand, dict):  # LeRobot sometimes nests {"motors": [...]}
            cand = next(iter(cand.values()), None)
        if isinstance(cand, list) and len(cand) == s:
            names = [str(c) for c in cand]
    names = names or [f"s{i}" for i in range(s)]
    out, seen = [], set()
    for nm in names:
        base = _slug(nm) or "s"
        k, i = base, 1
        while k in seen:
            i += 1
            k = f"{base}_{i}"
        seen.add(k)
        out.append(k)
    return out


def _fmt_acc(entry: Any) -> str:
    if not isinstance(entry, dict) or entry.get("value") is None:
        return "n/a"
    ci = entry.get("ci95") or [None, None]
    s = f"{100 * entry['value']:.1f}%"
    if None not in ci:
        s += f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"
    return s


def _fmt_num(x: Any) -> str:
    return "n/a" if not isinstance(x, (int, float)) else f"{x:.3f}"


def load_report(path: str | os.PathLike) -> dict:
    """A report.json written by `rsclviz analyze` (RsclvizError when unreadable)."""
    path = Path(path)
    if not path.is_file():
        raise RsclvizError(f"{path}: no such report (--report)")
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise RsclvizError(f"{path}: not a readable JSON report ({one_line(e)})") from None
    if not isinstance(report, dict) or not isinstance(report.get("representations"), list):
        raise RsclvizError(f"{path}: not an rsclviz report (no 'representations' list)")
    return report


def _report_row(report: dict, bundle: Bundle) -> dict | None:
    """The report row of a bundle: same source file, else same name."""
    rows = [r for r in report.get("representations", []) if isinstance(r, dict)]
    if bundle.source:
        for r in rows:
            src = r.get("source")
            try:
                if src and os.path.samefile(src, bundle.source):
                    return r
            except OSError:
                continue
    for r in rows:
        if r.get("name") == bundle.name:
            return r
    return None


def _metrics_row(bundle: Bundle, report: dict | None) -> str:
    """One markdown table row for the info panel: the bundle's size and, from a report, its
    scene / task-progress KNN accuracy and CKNNA (cross-episode)."""
    size = f"{bundle.n} × {bundle.embeddings.shape[1]}"
    row = _report_row(report, bundle) if report is not None else None
    if row is None:
        note = "" if report is None else " (not in the report)"
        return f"| {bundle.name}{note} | {size} | | | |"
    ck = row.get("cknna") or {}
    cross = ck.get("cross_episode") or {}
    return (f"| {bundle.name} | {size} | {_fmt_acc(row.get('scene_accuracy'))} | "
            f"{_fmt_acc(row.get('phase_accuracy'))} | {_fmt_num(ck.get('value'))} "
            f"({_fmt_num(cross.get('value'))}) |")


def _episode_markdown(e: int, task: str, scene: str | None, meta: dict, n_samples: int,
                      frames: np.ndarray, views: list[BundleView]) -> str:
    facts = []
    if scene is not None:
        facts.append(f"scene family **{scene}**"
                     + (f" (variant {meta['variant']})" if "variant" in meta else ""))
    if "success" in meta:
        facts.append(f"success: {'yes' if meta['success'] else 'no'}")
    facts.append(f"{n_samples} samples (frames {int(frames.min())}..{int(frames.max())})")
    lines = [f"**Episode {e}**: {task or 'n/a'}", "", " · ".join(facts), "",
             "| bundle | N × d | scene acc. | task-progress acc. | CKNNA (cross-ep.) |",
             "|---|---:|---:|---:|---:|"]
    lines += [v.metrics for v in views]
    return "\n".join(lines)


def _phases(b: Bundle, n_phases: int) -> np.ndarray:
    """DTW task-phase labels [n] of a bundle (`phase_labels`), cached on disk like projections
    (a `view` of large bundles need not align them again), for callers that have none at hand."""
    from rsclviz.metrics.phase import phase_labels
    from rsclviz.viz.projection import cached_array

    groups = b.groups
    return cached_array(
        "phases", [b.states, b.episode, groups], {"n_phases": n_phases, "v": 1},
        lambda: phase_labels(b.states, b.episode, groups, n_phases).labels.astype(np.int64),
        check=lambda y: y.dtype == np.int64 and y.shape == (b.n,)
        and bool(((y >= 0) & (y < n_phases)).all()))


def _jpeg(frames: np.ndarray, quality: int) -> list[bytes]:
    from PIL import Image

    out = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(f)).save(buf, format="JPEG", quality=quality)
        out.append(buf.getvalue())
    return out


def _read_cameras(dataset: Any, episode: np.ndarray, frame: np.ndarray, cameras: list[str],
                  quality: int, progress: bool) -> dict[str, list[bytes]]:
    """camera -> JPEG bytes of every union sample (episodes are decoded one at a time)."""
    from rsclviz.progress import track

    have = set(int(i) for i in dataset.episode_indices)
    missing = sorted(set(int(e) for e in np.unique(episode)) - have)
    if missing:
        span = f"{min(have)}..{max(have)}" if have else "none"
        raise RsclvizError(f"{dataset.root}: has no episode {missing[0]} that the bundle refers "
                           f"to (dataset episodes {span}); --data must be the bundle's dataset")
    out: dict[str, list[bytes]] = {c: [b""] * len(episode) for c in cameras}
    bounds = np.flatnonzero(np.diff(episode)) + 1
    segments = np.split(np.arange(len(episode)), bounds)
    for rows in track(segments, "camera frames", enabled=progress):
        e = int(episode[rows[0]])
        fr = frame[rows]
        length = dataset.episode_length(e)
        if fr.max() >= length:
            raise RsclvizError(f"{dataset.root}: episode {e} has {length} frames but the "
                               f"bundle refers to frame {int(fr.max())}")
        ep = dataset.load_episode(e, images=True, cameras=cameras, frames=fr)  # only the bundle's frames
        for c in cameras:
            for r, jpg in zip(rows, _jpeg(ep.images[c], quality)):
                out[c][int(r)] = jpg
    return out


def prepare(bundles: list[Bundle], dataset: Any = None, report: dict | None = None,
            projection: str = "pca", n_phases: int = 32, seed: int = 0,
            cameras: list[str] | None = None, jpeg_quality: int = 75, window: int = 100,
            progress: bool = False, status: Callable[[str], None] | None = None,
            phases: list | None = None) -> ViewData:
    """Compute what a recording shows (projections, phases, camera JPEGs, texts).

    dataset: an opened `rsclviz.datasets.reader.Dataset` (the bundles' `episode` are its
    episode indices and `frame` its frame indices) or None (no camera panels). cameras: a
    subset of the dataset's cameras (default: all). report: a loaded report.json (metrics).
    phases: each bundle's `PhaseLabels` when the caller has them (`rsclviz.report.bundle_phases`,
    as the report used); else they come from the on-disk cache or are computed.
    """
    from rsclviz.viz.projection import project

    say = status or (lambda _m: None)
    if not bundles:
        raise RsclvizError("view: no input bundles")
    if n_phases < 1:
        raise RsclvizError(f"--phases must be >= 1, got {n_phases}")
    if not 1 <= jpeg_quality <= 95:
        raise RsclvizError(f"--jpeg-quality must be in 1..95, got {jpeg_quality}")
    if window < 1:
        raise RsclvizError(f"--window must be >= 1, got {window}")
    from rsclviz.validate import MAX_SEED, check_int

    check_int("seed", seed, 0, MAX_SEED)   # before any projection
    widths = {b.states.shape[1] for b in bundles}
    if len(widths) != 1:
        raise RsclvizError(f"view: the bundles' states have different widths {sorted(widths)}; "
                           "bundles shown together must come from the same dataset")
    keys = entity_keys(bundles)
    episode, frame, per = _union_samples(bundles)
    u = len(episode)

    # states of each union sample, from the first bundle that holds it
    states = np.zeros((u, bundles[0].states.shape[1]), np.float32)
    filled = np.zeros(u, bool)
    for b, idx in zip(bundles, per):
        new = ~filled[idx]
        states[idx[new]] = b.states[new]
        filled[idx] = True

    # class labels shared by all views
    scenes = sorted({str(s) for b in bundles if b.scene is not None for s in np.unique(b.scene)})
    scene_id = {s: i for i, s in enumerate(scenes)}
    eps_order = list(dict.fromkeys(int(e) for e in episode))
    ep_id = {e: i for i, e in enumerate(eps_order)}
    labels = {"phase": [f"phase {i}" for i in range(n_phases)],
              "scene": scenes, "episode": [f"episode {e}" for e in eps_order]}
    colours = {"phase": _sequential(n_phases), "scene": _palette(len(scenes)),
               "episode": _palette(len(eps_order))}
    if len(eps_order) > 65535:
        raise RsclvizError(f"view: {len(eps_order)} episodes is more than the 65535 class ids")

    if phases is not None and (len(phases) != len(bundles)
                               or any(p.n_phases != n_phases for p in phases)):
        raise ValueError(f"phases: need {len(bundles)} entries computed with n_phases={n_phases}")
    views = []
    for i, (b, key, idx) in enumerate(zip(bundles, keys, per)):
        say(f"{b.name}: {projection} projection")
        pos = project(b.embeddings, method=projection, dim=3, seed=seed)
        say(f"{b.name}: task phases")
        ph = _phases(b, n_phases) if phases is None else phases[i].labels
        classes = {"phase": ph.astype(np.uint16),
                   "episode": np.array([ep_id[int(e)] for e in b.episode], np.uint16)}
        if b.scene is not None:
            classes["scene"] = np.array([scene_id[str(s)] for s in b.scene], np.uint16)
        views.append(BundleView(key=key, name=b.name, bundle=b, positions=pos, sample=idx,
                                classes=classes, metrics=_metrics_row(b, report)))

    # the `frame` timeline: global frame index
    starts: dict[int, int] = {}
    if dataset is not None:
        off = 0
        for i in dataset.episode_indices:
            starts[int(i)] = off
            off += int(dataset.episode_length(i))
    else:
        off = 0
        for e in sorted(eps_order):
            starts[e] = off
            off += int(frame[episode == e].max()) + 1
    global_frame = np.array([starts.get(int(e), 0) for e in episode], np.int64) + frame

    cams: dict[str, list[bytes]] = {}
    if dataset is not None:
        cam_list = list(dataset.cameras) if cameras is None else list(cameras)
        for c in cam_list:
            dataset.camera_key(c)  # one-line error for an unknown camera
        if cam_list:
            say("camera frames")
            cams = _read_cameras(dataset, episode, frame, cam_list, jpeg_quality, progress)
    elif cameras:
        raise RsclvizError("--cameras needs --data (the dataset holding the camera frames)")

    # per-episode text
    texts = {}
    for e in eps_order:
        rows = np.flatnonzero(episode == e)
        task, scene = "", None
        for b in bundles:
            hit = np.flatnonzero(b.episode == e)
            if len(hit):
                if b.task is not None and not task:
                    task = str(b.task[hit[0]])
                if b.scene is not None and scene is None:
                    scene = str(b.scene[hit[0]])
        meta = dataset.episode_meta(e) if dataset is not None else {}
        if not task and dataset is not None:
            task = (dataset.episode_tasks(e) or [""])[0]
        texts[e] = _episode_markdown(e, task, scene, meta, len(rows), frame[rows], views)

    title = " vs ".join(v.name for v in views)
    return ViewData(views=views, episode=episode, frame=frame, global_frame=global_frame,
                    states=states, state_names=_state_names(bundles, dataset), labels=labels,
                    colours=colours, episode_text=texts, cameras=cams, projection=projection,
                    window=window, title=title)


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
    from urllib.parse import quote

    from rsclviz.viz.rerun_compat import connect_grpc
    from rsclviz.viz.serve import exposure_warning, start_server, tunnel_hint

    server = start_server(grpc_port, web_port, bind, server_memory_limit=server_memory_limit)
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
        echo(f"serving {data.n_samples} samples: open {server.url}")
        tunnel = tunnel_hint(server.bind, grpc_port, web_port)
        if tunnel:
            echo(f"(from another machine, tunnel both ports first: {tunnel})")
        echo(f"(native viewer: rerun {uri}; Ctrl-C to stop)")
    except BaseException:
        server.stop()
        raise
    if wait:
        server.wait()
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
        raise RsclvizError("--spawn needs a display (DISPLAY/WAYLAND_DISPLAY are not set); "
                           "use --save FILE.rrd or --serve instead")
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
