"""What the Rerun viewer shows, computed once from embedding bundles (+ their dataset):
`prepare` -> `ViewData` (3-D projections, task-phase / scene / episode classes, camera frames as
JPEG, state series, per-episode info text). Sending it to Rerun is `rsclviz.viz.viewer`; this
module needs no rerun-sdk.

    data = prepare([Bundle.load("a.npz"), Bundle.load("b.npz")], dataset=open_dataset("data/"))

The union of samples: the `sample` timeline is the position of (episode, frame) in the union of
the bundles' samples (episodes in order of first appearance, frames ascending; for a single
bundle whose episodes are contiguous this is its row index), and `frame` the dataset's global
frame index (episode start + frame; without a dataset, episode starts are the cumulative max
frame + 1). Samples a bundle lacks show that bundle's previous sample.
"""

from __future__ import annotations

import colorsys
import io
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from PIL import Image

from rsclviz.bundle import Bundle
from rsclviz.errors import RsclvizError
from rsclviz.io import one_line
from rsclviz.metrics.phase import phase_labels
from rsclviz.progress import track
from rsclviz.validate import MAX_SEED, check_int
from rsclviz.viz.projection import cached_array, project

COLOURINGS = ("phase", "scene", "episode")
COLOURING_TITLES = {"phase": "task phase", "scene": "scene family", "episode": "episode"}
STATE_KEY = "observation.state"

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
    """Everything a recording holds, computed once (`prepare`); sending it is `rsclviz.viz.viewer`."""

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
        raise RsclvizError(f"{path}: no such report (`report`)")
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
    groups = b.groups
    return cached_array(
        "phases", [b.states, b.episode, groups], {"n_phases": n_phases, "v": 1},
        lambda: phase_labels(b.states, b.episode, groups, n_phases).labels.astype(np.int64),
        check=lambda y: y.dtype == np.int64 and y.shape == (b.n,)
        and bool(((y >= 0) & (y < n_phases)).all()))


def encode_jpeg(frames: np.ndarray, quality: int) -> list[bytes]:
    """uint8 frames [T, H, W, 3] -> JPEG bytes each (Pillow: much faster than rerun's own
    compression)."""

    out = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(f)).save(buf, format="JPEG", quality=quality)
        out.append(buf.getvalue())
    return out


def _read_cameras(dataset: Any, episode: np.ndarray, frame: np.ndarray, cameras: list[str],
                  quality: int, progress: bool) -> dict[str, list[bytes]]:
    """camera -> JPEG bytes of every union sample (episodes are decoded one at a time)."""
    have = set(int(i) for i in dataset.episode_indices)
    missing = sorted(set(int(e) for e in np.unique(episode)) - have)
    if missing:
        span = f"{min(have)}..{max(have)}" if have else "none"
        raise RsclvizError(f"{dataset.root}: has no episode {missing[0]} that the bundle refers "
                           f"to (dataset episodes {span}); `dataset` must be the bundle's dataset")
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
            for r, jpg in zip(rows, encode_jpeg(ep.images[c], quality)):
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
    say = status or (lambda _m: None)
    _check(bundles, n_phases, jpeg_quality, window, seed)
    episode, frame, per = _union_samples(bundles)
    eps_order = list(dict.fromkeys(int(e) for e in episode))
    labels, colours, ids = _classes(bundles, eps_order, n_phases)
    if phases is not None and (len(phases) != len(bundles)
                               or any(p.n_phases != n_phases for p in phases)):
        raise ValueError(f"phases: need {len(bundles)} entries computed with n_phases={n_phases}")
    views = [_bundle_view(b, key, idx, ids, report, projection, n_phases, seed, say,
                          None if phases is None else phases[i].labels)
             for i, (b, key, idx) in enumerate(zip(bundles, entity_keys(bundles), per))]
    cams = _camera_frames(dataset, cameras, episode, frame, jpeg_quality, progress, say)
    texts = {e: _episode_text(e, bundles, dataset, episode, frame, views) for e in eps_order}
    return ViewData(views=views, episode=episode, frame=frame,
                    global_frame=_global_frame(dataset, episode, frame, eps_order),
                    states=_union_states(bundles, per, len(episode)),
                    state_names=_state_names(bundles, dataset), labels=labels,
                    colours=colours, episode_text=texts, cameras=cams, projection=projection,
                    window=window, title=" vs ".join(v.name for v in views))


def _check(bundles: list[Bundle], n_phases: int, jpeg_quality: int, window: int, seed: int) -> None:
    if not bundles:
        raise RsclvizError("view: no input bundles")
    if n_phases < 1:
        raise RsclvizError(f"n_phases must be >= 1, got {n_phases}")
    if not 1 <= jpeg_quality <= 95:
        raise RsclvizError(f"jpeg_quality must be in 1..95, got {jpeg_quality}")
    if window < 1:
        raise RsclvizError(f"window must be >= 1, got {window}")
    check_int("seed", seed, 0, MAX_SEED)   # before any projection
    widths = {b.states.shape[1] for b in bundles}
    if len(widths) != 1:
        raise RsclvizError(f"view: the bundles' states have different widths {sorted(widths)}; "
                           "bundles shown together must come from the same dataset")


def _union_states(bundles: list[Bundle], per: list[np.ndarray], u: int) -> np.ndarray:
    """The state of each union sample, from the first bundle that holds it."""
    states = np.zeros((u, bundles[0].states.shape[1]), np.float32)
    filled = np.zeros(u, bool)
    for b, idx in zip(bundles, per):
        new = ~filled[idx]
        states[idx[new]] = b.states[new]
        filled[idx] = True
    return states


def _classes(bundles: list[Bundle], eps_order: list[int], n_phases: int):
    """Class labels and colours shared by all views, per colouring, and the scene / episode ->
    class id maps."""
    scenes = sorted({str(s) for b in bundles if b.scene is not None for s in np.unique(b.scene)})
    labels = {"phase": [f"phase {i}" for i in range(n_phases)],
              "scene": scenes, "episode": [f"episode {e}" for e in eps_order]}
    colours = {"phase": _sequential(n_phases), "scene": _palette(len(scenes)),
               "episode": _palette(len(eps_order))}
    if len(eps_order) > 65535:
        raise RsclvizError(f"view: {len(eps_order)} episodes is more than the 65535 class ids")
    ids = {"scene": {s: i for i, s in enumerate(scenes)},
           "episode": {e: i for i, e in enumerate(eps_order)}}
    return labels, colours, ids


def _bundle_view(b: Bundle, key: str, idx: np.ndarray, ids: dict, report: dict | None,
                 projection: str, n_phases: int, seed: int, say: Callable[[str], None],
                 phase: np.ndarray | None) -> BundleView:
    """One bundle's 3-D projection, class ids per colouring (task phases: `phase` when given)
    and metrics row."""
    say(f"{b.name}: {projection} projection")
    pos = project(b.embeddings, method=projection, dim=3, seed=seed)
    say(f"{b.name}: task phases")
    ph = _phases(b, n_phases) if phase is None else phase
    classes = {"phase": ph.astype(np.uint16),
               "episode": np.array([ids["episode"][int(e)] for e in b.episode], np.uint16)}
    if b.scene is not None:
        classes["scene"] = np.array([ids["scene"][str(s)] for s in b.scene], np.uint16)
    return BundleView(key=key, name=b.name, bundle=b, positions=pos, sample=idx,
                      classes=classes, metrics=_metrics_row(b, report))


def _global_frame(dataset: Any, episode: np.ndarray, frame: np.ndarray,
                  eps_order: list[int]) -> np.ndarray:
    """The `frame` timeline: the dataset's global frame index (episode start + frame)."""
    starts: dict[int, int] = {}
    off = 0
    if dataset is not None:
        for i in dataset.episode_indices:
            starts[int(i)] = off
            off += int(dataset.episode_length(i))
    else:
        for e in sorted(eps_order):
            starts[e] = off
            off += int(frame[episode == e].max()) + 1
    return np.array([starts.get(int(e), 0) for e in episode], np.int64) + frame


def _camera_frames(dataset: Any, cameras: list[str] | None, episode: np.ndarray, frame: np.ndarray,
                   jpeg_quality: int, progress: bool, say: Callable[[str], None]) -> dict[str, list[bytes]]:
    """camera -> JPEG of every union sample ({} without a dataset)."""
    if dataset is None:
        if cameras:
            raise RsclvizError("`cameras` needs `dataset` (the dataset holding the camera frames)")
        return {}
    cam_list = list(dataset.cameras) if cameras is None else list(cameras)
    for c in cam_list:
        dataset.camera_key(c)  # one-line error for an unknown camera
    if not cam_list:
        return {}
    say("camera frames")
    return _read_cameras(dataset, episode, frame, cam_list, jpeg_quality, progress)


def _episode_text(e: int, bundles: list[Bundle], dataset: Any, episode: np.ndarray,
                  frame: np.ndarray, views: list[BundleView]) -> str:
    """The info panel's markdown for episode `e`: task and scene from the first bundle that
    names them (else the dataset), the dataset's episode metadata, the bundles' metrics."""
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
    return _episode_markdown(e, task, scene, meta, len(rows), frame[rows], views)
