"""Publication figures (matplotlib, PNG + PDF, one shared style).

- `trajectory_figure`: one panel per representation, 2-D projection (t-SNE / UMAP / PCA) of the
  samples, points coloured by task progress (viridis, one shared colorbar) or by scene family,
  grey lines joining consecutive samples of each episode (the paper's Fig. 2 / Fig. 10).
- `measures_figure`: bar charts of CKNNA (with the permutation-null mean) and of the task-phase
  and scene KNN accuracies with their 95% bootstrap intervals, from a report dict.
"""

from __future__ import annotations

import os
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path
from rsclviz.viz.projection import project, use_numba_cache

os.environ.setdefault("MPLBACKEND", "Agg")

STYLE = {
    "font.size": 8,
    "axes.titlesize": 9,
    "axes.labelsize": 8,
    "legend.fontsize": 7,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "savefig.dpi": 200,
    "pdf.fonttype": 42,  # editable text in the PDF
    "font.family": "DejaVu Sans",
}
SCENE_COLORS = ["#4477AA", "#EE6677", "#228833", "#CCBB44", "#66CCEE", "#AA3377", "#BBBBBB"]


@dataclass(frozen=True)
class Panel:
    """One representation to draw: xy [N, 2], progress [N] in [0, 1], episode [N], scene [N]|None."""

    title: str
    xy: np.ndarray
    progress: np.ndarray
    episode: np.ndarray
    scene: np.ndarray | None = None


FIGURE_MODULES = {"matplotlib": "matplotlib", "tsne": "openTSNE", "umap": "umap"}


def require_figure_dependencies(methods: tuple[str, ...]) -> None:
    """Check now that the figures' libraries are there, so a missing one fails before any work
    or output (RsclvizError naming the package and `figures=False`).

    umap is found, not imported: importing umap-learn compiles pynndescent's and umap's numba
    functions, ~2 min on a cold numba cache on a 2-core machine, which a run that fails later
    for another reason (a bad --out) must not pay. numba itself is imported (under 1 s), which
    catches the usual broken install, a numba too old for the installed numpy."""
    import importlib
    import importlib.util

    wanted = ["matplotlib"] + [m for m in methods if m in FIGURE_MODULES]
    for key in wanted:
        module = FIGURE_MODULES[key]
        try:
            if key == "umap":
                use_numba_cache()   # before numba's first import: it reads the directory then
                for name in ("umap", "pynndescent"):
                    if importlib.util.find_spec(name) is None:   # also None in sys.modules
                        raise ImportError(f"No module named {name!r}")
                importlib.import_module("numba")
            else:
                importlib.import_module(module)
        except ImportError as e:
            pkg = {"openTSNE": "openTSNE", "umap": "umap-learn"}.get(module, module)
            what = "figures need" if key == "matplotlib" else f"{key} figures need"
            raise RsclvizError(f"{what} {pkg}, which cannot be imported here ({e}); install it "
                               "(pip install " + pkg + ") or pass `figures=False`"
                               + ("" if key == "matplotlib" else " or `projections` without it")) from None


def save_figure(fig, path: Path) -> list[Path]:
    """Save PNG and PDF next to each other atomically; returns both paths."""
    out = []
    for ext in (".png", ".pdf"):
        target = path.with_suffix(ext)
        with atomic_path(target, suffix=ext) as tmp:
            fig.savefig(tmp, bbox_inches="tight", format=ext[1:])
        out.append(target)
    return out


def _episode_lines(ax, xy: np.ndarray, episode: np.ndarray) -> None:
    from matplotlib.collections import LineCollection

    segs = []
    for e in np.unique(episode):
        pts = xy[episode == e]  # rows of an episode are in time order in a bundle
        if len(pts) > 1:
            segs.append(pts)
    ax.add_collection(LineCollection(segs, colors="0.6", linewidths=0.4, alpha=0.6, zorder=1))


# A panel is 2.6 in wide; at the 9 pt title size about 30 characters fit on one line. Longer
# titles (analyze --name "action-only, truth-trained, wrist, seed 0") are wrapped, not left to
# run into the neighbouring panel's.
TITLE_CHARS = 30


def trajectory_axes(panels: list[Panel], color_by: str = "progress", method: str = "t-SNE"):
    """The figure of `trajectory_figure`, not yet saved (the caller closes it)."""
    import matplotlib.pyplot as plt

    if color_by not in ("progress", "scene"):
        raise ValueError("color_by must be 'progress' or 'scene'")
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n + 0.6, 2.7), squeeze=False)
    sc = None
    for ax, p in zip(axes[0], panels):
        _episode_lines(ax, p.xy, p.episode)
        if color_by == "progress" or p.scene is None:
            sc = ax.scatter(p.xy[:, 0], p.xy[:, 1], c=p.progress, cmap="viridis", vmin=0, vmax=1,
                            s=4, linewidths=0, zorder=2)
        else:
            names = np.unique(p.scene)
            for i, name in enumerate(names):
                m = p.scene == name
                ax.scatter(p.xy[m, 0], p.xy[m, 1], s=4, linewidths=0, zorder=2,
                           color=SCENE_COLORS[i % len(SCENE_COLORS)], label=str(name))
            ax.legend(loc="best", markerscale=2.5, frameon=False, handletextpad=0.2)
        ax.set_title(textwrap.fill(p.title, TITLE_CHARS, break_on_hyphens=False))
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel(f"{method} 1")
        ax.set_ylabel(f"{method} 2")
        ax.autoscale_view()
    if sc is not None and color_by == "progress":
        cb = fig.colorbar(sc, ax=axes[0].tolist(), fraction=0.025, pad=0.02)
        cb.set_label("task progress")
    return fig, axes


def trajectory_figure(panels: list[Panel], path: str | os.PathLike, color_by: str = "progress",
                      method: str = "t-SNE") -> list[Path]:
    """Draw the panels side by side and write path.png and path.pdf."""
    import matplotlib.pyplot as plt

    with plt.rc_context(STYLE):
        fig, _ = trajectory_axes(panels, color_by, method)
        paths = save_figure(fig, Path(path))
        plt.close(fig)
    return paths


def accuracy_bar(entry: dict | None, over_seeds: bool) -> tuple[float, float, float]:
    """(value, lower, upper error-bar lengths) in percent of a report's accuracy entry.

    One seed's report: the bootstrap 95% interval. A report aggregated over seeds
    (`rsclviz.pipeline.aggregate_seeds`) holds the mean over seeds but the first seed's interval,
    which need not contain the mean: its bars are +- the sd over seeds instead. No entry: nan, 0, 0.
    """
    if not entry:
        return float("nan"), 0.0, 0.0
    v = 100 * entry["value"]
    if over_seeds:
        sd = 100 * float(entry.get("value_std", 0.0))
        return v, sd, sd
    return v, v - 100 * entry["ci95"][0], 100 * entry["ci95"][1] - v


def measures_figure(report: dict, path: str | os.PathLike) -> list[Path]:
    """Bars: CKNNA (all / cross-episode, null mean as a tick) and KNN accuracies with 95% CIs
    (with +- sd over seeds for a report aggregated over seeds)."""
    import matplotlib.pyplot as plt

    rows = report["representations"]
    over_seeds = len(report.get("seeds") or ()) > 1
    names = [r["name"] for r in rows]
    x = np.arange(len(rows))
    with plt.rc_context(STYLE):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(max(6.0, 1.6 * len(rows) + 2.5), 2.8))
        w = 0.38
        for off, key, label, color in ((-w / 2, None, "all neighbours", "#4477AA"),
                                       (w / 2, "cross_episode", "cross-episode", "#66CCEE")):
            vals = [((r["cknna"] if key is None else r["cknna"][key])["value"] or 0.0) for r in rows]
            ax1.bar(x + off, vals, w, label=label, color=color)
            nulls = [(r["cknna"] if key is None else r["cknna"][key]).get("null") for r in rows]
            for xi, nl in zip(x + off, nulls):
                if nl and nl.get("mean") is not None:
                    ax1.plot([xi - w / 2, xi + w / 2], [nl["mean"]] * 2, color="k", lw=1)
        ax1.set_ylabel("CKNNA with proprioception")
        ax1.set_title("alignment (black: permutation-null mean)", pad=16)
        ax1.set_ylim(top=max(1.0, ax1.get_ylim()[1]))
        ax1.legend(frameon=False, ncol=2, loc="lower center", bbox_to_anchor=(0.5, 0.99),
                   borderaxespad=0)
        for off, key, label, color in ((-w / 2, "scene_accuracy", "scene", "#EE6677"),
                                       (w / 2, "phase_accuracy", "task progress", "#228833")):
            vals, lo, hi, chance = [], [], [], []
            for r in rows:
                e = r.get(key)
                v, l, h = accuracy_bar(e, over_seeds)
                vals.append(v)
                lo.append(l)
                hi.append(h)
                chance.append(100 * e["chance_prior"] if e and "chance_prior" in e else np.nan)
            ax2.bar(x + off, vals, w, yerr=[lo, hi], capsize=2, label=label, color=color,
                    error_kw={"lw": 0.8})
            for xi, c in zip(x + off, chance):
                if np.isfinite(c):
                    ax2.plot([xi - w / 2, xi + w / 2], [c, c], color="k", lw=1, ls=":")
        ax2.set_ylabel("KNN accuracy (%)")
        spread = f"mean ± sd over {len(report['seeds'])} seeds" if over_seeds else "95% CI"
        ax2.set_title(f"cross-episode KNN ({spread}; dotted: prior chance)", pad=16)
        ax2.legend(frameon=False, ncol=2, loc="lower center", bbox_to_anchor=(0.5, 0.99),
                   borderaxespad=0)
        for ax in (ax1, ax2):
            ax.set_xticks(x)
            ax.set_xticklabels(names, rotation=20, ha="right")
        fig.tight_layout()
        paths = save_figure(fig, Path(path))
        plt.close(fig)
    return paths


def report_figures(bundles: list, report: dict, out_dir: str | os.PathLike,
                   methods: tuple[str, ...] = ("tsne", "umap"), task: str | None = None,
                   seed: int = 0, *, phases: list) -> list[Path]:
    """All figures of a report: `measures` bars, and per projection method a trajectory figure
    coloured by task progress and one coloured by scene family, for one task group.

    task: the task whose episodes are drawn (a `task` string or a `group` id as text); default:
    the first task containing "door" (the paper's analysis task) else the first group.
    Projections come from `rsclviz.viz.projection.project` (seeded, cached on disk). phases:
    each bundle's `PhaseLabels`, the ones the report used (`rsclviz.report.bundle_phases`).
    """
    out = Path(out_dir)
    paths = measures_figure(report, out / "measures")
    if not methods:
        return paths
    label = {"tsne": "t-SNE", "umap": "UMAP", "pca": "PCA"}
    first = bundles[0]
    task_rows(first, task)  # validate the choice before any projection work
    if len(phases) != len(bundles):
        raise ValueError(f"phases: {len(phases)} entries for {len(bundles)} bundles")
    progress = [ph.progress for ph in phases]
    for method in methods:
        panels = []
        for b, r, prog in zip(bundles, report["representations"], progress):
            sel = task_rows(b, task)
            xy = project(b.embeddings[sel], method=method, dim=2, seed=seed)
            panels.append(Panel(r["name"], xy, prog[sel], b.episode[sel],
                                None if b.scene is None else b.scene[sel]))
        paths += trajectory_figure(panels, out / f"{method}_progress", "progress", label[method])
        if first.scene is not None:
            paths += trajectory_figure(panels, out / f"{method}_scene", "scene", label[method])
    return paths


def task_rows(bundle, task: str | None) -> np.ndarray:
    """Row indices of the chosen task group (see `report_figures`)."""
    groups = bundle.groups
    if task is None:
        if bundle.task is not None:
            door = [t for t in np.unique(bundle.task) if "door" in str(t)]
            if door:
                return np.flatnonzero(bundle.task == door[0])
        return np.flatnonzero(groups == groups.min())
    if bundle.task is not None and task in set(bundle.task.tolist()):
        return np.flatnonzero(bundle.task == task)
    if task.lstrip("-").isdigit() and np.any(groups == int(task)):
        return np.flatnonzero(groups == int(task))
    raise RsclvizError(f"figure_task: {task!r} is no task or group in {bundle.source or 'bundle'}")
