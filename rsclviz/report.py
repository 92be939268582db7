"""Report assembly: every measure for every representation, as JSON and as the paper's table.

`measure_bundle` computes, for one bundle (CKNNA against the bundle's own states):
- CKNNA with all neighbours and with same-episode neighbours excluded, each with its permutation
  null (whole equal-length episodes permuted when possible, else samples), plus mutual-kNN and
  unbiased linear CKA for context;
- task-phase KNN accuracy (DTW phase labels from the states, neighbours from other episodes of
  the same group) and scene KNN accuracy (neighbours from other episodes), with 95% episode
  bootstrap intervals and chance levels.
`build_report` collects several bundles with the protocol; `render_markdown` draws the table;
`write_report` writes both atomically. Figures and the viewer plug in on top of the same dict.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rsclviz import __version__
from rsclviz.bundle import Bundle
from rsclviz.errors import RsclvizError
from rsclviz.io import write_json, write_text
from rsclviz.metrics.cknna import cka, cknna_from_graphs, mutual_knn_from_graphs, null_from_graphs
from rsclviz.metrics.knn import phase_accuracy, scene_accuracy
from rsclviz.metrics.neighbors import knn_graph
from rsclviz.metrics.phase import PhaseLabels, phase_labels
from rsclviz.validate import MAX_SEED, check_choice, check_int

SCHEMA = "rsclviz.report/1"


@dataclass(frozen=True)
class Protocol:
    """The exact parameters of the measures (saved in every report)."""

    k_cknna: int = 10
    k_knn: int = 5
    n_phases: int = 32
    knn_metric: str = "euclidean"
    n_boot: int = 1000
    n_perm: int = 200
    seed: int = 0

    def __post_init__(self) -> None:
        for name, lo in (("k_cknna", 2), ("k_knn", 1), ("n_phases", 1), ("n_boot", 1), ("n_perm", 1)):
            check_int(name, getattr(self, name), lo, 1_000_000)
        check_int("seed", self.seed, 0, MAX_SEED)
        check_choice("knn_metric", self.knn_metric, ("euclidean", "cosine"))


def _null_mode(episode: np.ndarray) -> str:
    _, counts = np.unique(episode, return_counts=True)
    _, reps = np.unique(counts, return_counts=True)
    return "episode" if np.any(reps >= 2) else "sample"


def _memo(cache: dict | None, key: tuple, fn: Callable[[], Any]) -> Any:
    """fn() once per key when a cache dict is given (bundles of one dataset share their states)."""
    if cache is None:
        return fn()
    if key not in cache:
        cache[key] = fn()
    return cache[key]


def _key(*parts: Any) -> tuple:
    """A cache key of arrays (each by dtype, shape and bytes: equal bytes of another shape or
    dtype, e.g. states [N, 6] and [N/2, 12], are another key) and plain values."""
    return tuple(("ndarray", p.dtype.str, p.shape, np.ascontiguousarray(p).tobytes())
                 if isinstance(p, np.ndarray) else p for p in parts)


def _cknna_block(a: np.ndarray, b: np.ndarray, episode: np.ndarray, p: Protocol,
                 cache: dict | None = None) -> dict:
    k = p.k_cknna
    out: dict[str, Any] = {"k": k}
    mode = _null_mode(episode)
    for label, excl in (("all", None), ("cross_episode", episode)):
        ga = knn_graph(a, k, "cosine", exclude=excl)
        gb = _memo(cache, _key(b, episode, "graph", k, label),
                   lambda excl=excl: knn_graph(b, k, "cosine", exclude=excl))
        res = cknna_from_graphs(ga, gb, cross_episode=excl is not None)
        entry = {"value": res.value, "ties_embeddings": res.ties_a, "ties_states": res.ties_b}
        if excl is None or mode == "episode":
            null = null_from_graphs(ga, gb, episode, n_perm=p.n_perm, mode=mode, seed=p.seed)
            entry["null"] = {"mean": null.null_mean, "std": null.null_std, "p_value": null.p_value,
                             "n_perm": null.n_perm, "mode": null.mode}
        if excl is None:
            out.update(entry)  # the headline value: the paper's (Huh et al.) definition
            out["mutual_knn"] = mutual_knn_from_graphs(ga, gb)
        else:
            out["cross_episode"] = entry
    out["cka"] = cka(a, b)
    return out


def bundle_phases(bundles: list[Bundle], n_phases: int = 32,
                  status: Callable[[str], None] | None = None) -> list[PhaseLabels]:
    """`phase_labels` of each bundle, computed once per distinct (states, episode, groups):
    bundles of one dataset share their states, so an analysis aligns them (DTW) once and hands
    the labels to the report (`build_report(phases=...)`), the figures and the viewer.
    status: called with "<bundle name>: task phases (DTW)" before each alignment."""
    done: dict[tuple, PhaseLabels] = {}
    out = []
    for b in bundles:
        key = _key(b.states, b.episode, b.groups)
        if key not in done:
            if status is not None:
                status(f"{b.name}: task phases (DTW)")
            try:
                done[key] = phase_labels(b.states, b.episode, b.groups, n_phases)
            except ValueError as e:
                if isinstance(e, RsclvizError):
                    raise
                raise RsclvizError(f"{b.source or b.name}: {e}") from None
        out.append(done[key])
    return out


def check_measurable(bundle: Bundle, protocol: Protocol) -> None:
    """Fail fast (RsclvizError) on bundles the measures cannot use, before any work starts."""
    bundle.require(protocol.k_cknna, "k_cknna")
    bundle.require(protocol.k_knn, "k_knn")
    if bundle.n_episodes < 2:
        raise RsclvizError(f"{bundle.source or bundle.name}: KNN accuracy needs at least 2 episodes "
                           f"(found {bundle.n_episodes})")


def measure_bundle(bundle: Bundle, protocol: Protocol = Protocol(),
                   status: Callable[[str], None] | None = None, cache: dict | None = None,
                   phases: PhaseLabels | None = None) -> dict:
    """All measures for one bundle (see module doc); raises RsclvizError on unusable input.

    cache: an optional dict shared across calls, so bundles with the same states (all rows of
    one dataset) reuse the states' neighbour graphs and phase labels. phases: the bundle's
    task-phase labels when the caller already has them (`bundle_phases`)."""
    say = status or (lambda _msg: None)
    p = protocol
    check_measurable(bundle, p)
    try:
        say("CKNNA")
        ck = _cknna_block(bundle.embeddings, bundle.states, bundle.episode, p, cache)
        groups = bundle.groups
        if phases is None:
            say("task phases (DTW)")
            phases = _memo(cache, _key(bundle.states, bundle.episode, groups, "phases", p.n_phases),
                           lambda: phase_labels(bundle.states, bundle.episode, groups, p.n_phases))
        say("phase KNN")
        knn = dict(k=p.k_knn, metric=p.knn_metric, n_boot=p.n_boot, seed=p.seed)
        pa = phase_accuracy(bundle, n_phases=p.n_phases, phases=phases, **knn)
        sa = None
        if bundle.scene is not None:
            say("scene KNN")
            sa = scene_accuracy(bundle, **knn)
    except ValueError as e:  # measure-level input problems (too few candidates, ...)
        if isinstance(e, RsclvizError):
            raise
        raise RsclvizError(f"{bundle.source or bundle.name}: {e}") from None
    return {
        "name": bundle.name,
        "source": bundle.source,
        "meta": bundle.meta,
        "n_samples": bundle.n,
        "n_episodes": bundle.n_episodes,
        "n_groups": int(len(np.unique(groups))),
        "embedding_dim": int(bundle.embeddings.shape[1]),
        "state_dim": int(bundle.states.shape[1]),
        "cknna": ck,
        "phase_accuracy": pa.to_dict(),
        "scene_accuracy": None if sa is None else sa.to_dict(),
        "phase_reference_episodes": {str(k): v for k, v in phases.reference.items()},
    }


def build_report(bundles: list[Bundle], protocol: Protocol = Protocol(),
                 status: Callable[[str], None] | None = None,
                 phases: list[PhaseLabels] | None = None) -> dict:
    """Report dict for several bundles (names made unique in input order).

    phases: each bundle's task-phase labels when the caller computed them for other uses too
    (`bundle_phases(bundles, protocol.n_phases)`: the figures and the viewer take the same)."""
    if phases is not None and len(phases) != len(bundles):
        raise ValueError(f"phases: {len(phases)} entries for {len(bundles)} bundles")
    names: dict[str, int] = {}
    rows = []
    cache: dict = {}
    for i, b in enumerate(bundles):
        row = measure_bundle(b, protocol, status=(lambda m, n=b.name: status(f"{n}: {m}")) if status else None,
                             cache=cache, phases=None if phases is None else phases[i])
        base = row["name"]
        names[base] = names.get(base, 0) + 1
        if names[base] > 1:
            row["name"] = f"{base} ({names[base]})"
        rows.append(row)
    return {
        "schema": SCHEMA,
        "rsclviz_version": __version__,
        "protocol": {
            **asdict(protocol),
            "cknna": "Huh et al. 2024 definition: L2-normalised rows, linear kernels, directed top-k "
                     "masks (self excluded), unbiased HSIC, +1e-6; 'cross_episode' excludes "
                     "same-episode neighbours",
            "phase_labels": "per group: medoid episode by summed DTW (tslearn) on min-max "
                            "normalised states; mean aligned reference index / (T_ref-1), "
                            "n_phases equal bins",
            "knn": "neighbours from other episodes only (phase: same group only); majority vote, "
                   "ties to the nearer neighbour; 95% percentile bootstrap over episodes",
        },
        "representations": rows,
    }


def format_accuracy(entry: dict | None) -> str:
    """'acc [lo, hi]' in %, or 'mean ± std' over seeds when the entry was aggregated."""
    if not entry:
        return "n/a"
    if "value_std" in entry:
        return f"{100 * entry['value']:.1f} ± {100 * entry['value_std']:.1f}"
    lo, hi = entry["ci95"]
    return f"{100 * entry['value']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _fmt(x: float | None, digits: int = 3, std: float | None = None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{x:.{digits}f}" + ("" if std is None else f" ± {std:.{digits}f}")


def render_markdown(report: dict) -> str:
    """The paper-layout table: rows = representations; scene acc., task-progress acc., CKNNA."""
    p = report["protocol"]
    seeds = report.get("seeds")
    lines = [
        "# rsclviz representation report",
        "",
        *([f"Mean ± standard deviation over training seeds {seeds}; nulls and chance levels "
           f"from seed {seeds[0]}.", ""] if seeds else []),
        f"KNN k={p['k_knn']} ({p['knn_metric']}, cross-episode), {p['n_phases']} task phases, "
        f"CKNNA k={p['k_cknna']} against each bundle's states; 95% bootstrap intervals over "
        f"episodes ({p['n_boot']} resamples), CKNNA null from {p['n_perm']} permutations.",
        "",
        "| Representation | N | Scene acc. (%) | Task-progress acc. (%) | CKNNA | CKNNA cross-episode | CKNNA null (p) |"
        + (" Success (%) |" if any("success" in r for r in report["representations"]) else ""),
        "|---|---:|---:|---:|---:|---:|---:|"
        + ("---:|" if any("success" in r for r in report["representations"]) else ""),
    ]
    with_success = any("success" in r for r in report["representations"])
    for r in report["representations"]:
        c = r["cknna"]
        null = c.get("null")
        null_s = f"{_fmt(null['mean'])} (p={null['p_value']:.3f}, {null['mode']})" if null else "n/a"
        lines.append(
            f"| {r['name']} | {r['n_samples']} | {format_accuracy(r['scene_accuracy'])} | "
            f"{format_accuracy(r['phase_accuracy'])} | {_fmt(c['value'], std=c.get('value_std'))} | "
            f"{_fmt(c['cross_episode']['value'], std=c['cross_episode'].get('value_std'))} | {null_s} |"
            + ((f" {format_accuracy(r['success'])} |" if "success" in r else " n/a |") if with_success else ""))
    cfg = report.get("pipeline", {}).get("config", {})
    if with_success and cfg.get("eval_episodes"):
        lines += ["", f"Success: closed loop, {cfg['eval_episodes']} new initial states per task, model and "
                  f"seed, pooled over the tasks and seeds (Wilson 95%); {cfg.get('eval_execute', 16)} of "
                  "each predicted chunk's 16 actions executed before re-planning."]
    lines += ["", "Chance levels: majority label of the same candidate pool / guessing at the label "
              "frequencies:", ""]
    for r in report["representations"]:
        sc, pa = r["scene_accuracy"], r["phase_accuracy"]
        scene_chance = "n/a" if not sc else f"{100 * sc['chance']:.1f}% / {100 * sc['chance_prior']:.1f}%"
        lines.append(f"- {r['name']}: scene {scene_chance}, "
                     f"task progress {100 * pa['chance']:.1f}% / {100 * pa['chance_prior']:.1f}%; "
                     f"ties at the k-th neighbour: {r['cknna']['ties_embeddings']} (embeddings), "
                     f"{r['cknna']['ties_states']} (states)")
    return "\n".join(lines) + "\n"


def _json_safe(x: Any) -> Any:
    """NaN/inf -> None and numpy scalars -> Python, so the JSON is strict."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_report(out_dir: str | os.PathLike, report: dict) -> tuple[Path, Path]:
    """Write report.json and report.md into out_dir (each atomically)."""
    out = Path(out_dir)
    text = render_markdown(report)  # render first: a failure here writes nothing
    safe = _json_safe(report)
    write_json(out / "report.json", safe)
    write_text(out / "report.md", text)
    return out / "report.json", out / "report.md"
