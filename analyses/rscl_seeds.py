"""What RS-CL does over seeds (issue 11, item 4): action-only against RS-CL (averaged over anchors,
and summed as the paper's equation is written) with identical data, backbone and budget.

Reads a multi-seed pipeline run, e.g.

    rsclviz pipeline --preset quick --out runs/seeds --seeds 0,1,2 --rscl-reductions mean,sum --evaluate 20
    python analyses/rscl_seeds.py --run runs/seeds

or models trained and evaluated by hand, one `rsclviz analyze` output per training seed (each
listing the same kinds of model; rows are named from each checkpoint's config), e.g.

    rsclviz train ... --seed S --out AO_S --no-rscl; rsclviz train ... --seed S --out RSCL_S
    rsclviz evaluate AO_S --task reach --execute 4 --out AO_S/eval_e4_reach   # any subdirectory
    rsclviz analyze AO_S RSCL_S --data D --out AN_S
    python analyses/rscl_seeds.py --analyze AN_0 AN_1 AN_2 --execute 16,4

(or one output per seed and model: `rsclviz analyze AO_S --data D --out ANAO_S`, then
`--analyze ANAO_0 ANRS_0 ...`; with `--layer projector` / `summary` the table is of z / w)

and writes `rscl_seeds.md` / `rscl_seeds.json`:
- the representation table, mean +- sd over seeds (scene and task-progress KNN accuracy, CKNNA with
  every neighbour and CKNNA with same-episode neighbours excluded);
- closed-loop success per task and model: successes pooled over seeds with a 95% Wilson interval,
  and each seed's count (the models of training seed s meet evaluation seed s's initial states);
- for each RS-CL model, the paired comparison with action-only on each task: the same training
  seed and evaluation episode (task, family, variant, episode seed) for both, the episodes only
  action-only solved / only the RS-CL model solved, and the exact two-sided McNemar p (binomial
  on the discordant pairs), with the Bonferroni threshold over the comparisons in the table;
- optimisation per model: final L_FM, and for RS-CL models the contrastive loss against its floor
  (the soft targets' entropy): gap = L_RS-CL - floor over the first and the last 10 steps, and
  their ratio (issue 11 item 3 asks for <= 0.3).
The paper's numbers are anchors, printed by `knn_phase_table.py` and `representation_table.py`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from common import load_report, parser, provenance, table_lines

WINDOW = 10   # steps averaged at the start and at the end of training


def mean_sd(values: list[float], scale: float = 1.0, digits: int = 1) -> str:
    """'m +- sd' over seeds (sd with ddof 1; one value: just the value)."""
    v = np.asarray(values, float) * scale
    if len(v) == 0:
        return "n/a"
    if len(v) == 1:
        return f"{v[0]:.{digits}f}"
    return f"{v.mean():.{digits}f} ± {v.std(ddof=1):.{digits}f}"


def seed_values(entry: dict | None, key: str = "value") -> list[float]:
    """The per-seed values of a report entry (an aggregated multi-seed report keeps them in
    `<key>_seeds`; a one-seed report has the value only)."""
    if not entry or entry.get(key) is None:
        return []
    return list(entry.get(f"{key}_seeds") or [entry[key]])


def representation_rows(report: dict, n_seeds: int) -> list[list[str]]:
    rows = []
    for r in report["representations"]:
        ck = r.get("cknna") or {}
        cross = ck.get("cross_episode") or {}
        if not cross:
            cross_cell = "n/a"
        elif n_seeds > 1:   # the aggregated report keeps the mean and sd only
            cross_cell = f"{cross['value']:.3f} ± {cross['value_std']:.3f}"
        else:
            cross_cell = f"{cross['value']:.3f}"
        rows.append([r["name"], mean_sd(seed_values(r.get("scene_accuracy")), 100),
                     mean_sd(seed_values(r.get("phase_accuracy")), 100),
                     mean_sd(seed_values(ck), digits=3), cross_cell])
    return rows


def loss_gaps(metrics: list[dict], window: int = WINDOW) -> dict:
    """Final L_FM and, when the run logged L_RS-CL, its gap to the floor at the start and the end:
    {fm_final, rscl_start, rscl_end, floor_start, floor_end, gap_start, gap_end, gap_ratio}."""
    head, tail = metrics[:window], metrics[-window:]
    out = {"fm_final": float(np.mean([m["fm"] for m in tail]))}
    if all(m.get("rscl") is not None for m in metrics[:1] + tail):
        avg = lambda recs, k: float(np.mean([m[k] for m in recs]))  # noqa: E731
        out.update(rscl_start=avg(head, "rscl"), rscl_end=avg(tail, "rscl"),
                   floor_start=avg(head, "rscl_floor"), floor_end=avg(tail, "rscl_floor"))
        out["gap_start"] = out["rscl_start"] - out["floor_start"]
        out["gap_end"] = out["rscl_end"] - out["floor_end"]
        out["gap_ratio"] = out["gap_end"] / out["gap_start"] if out["gap_start"] > 0 else float("nan")
    return out


def success_cells(evals: dict[int, dict], tasks: list[str]) -> list[str]:
    """Per task: pooled 'k/n = p% [lo, hi] (per seed k1, k2, ...)' from {seed: {task: eval.json}}."""
    from rsclviz.pipeline import pooled_success

    cells = []
    for t in tasks:
        per = [evals[s][t] for s in sorted(evals) if t in evals[s]]
        if not per:
            cells.append("n/a")
            continue
        pool = pooled_success(per)
        k, n, (lo, hi) = pool["successes"], pool["episodes"], pool["ci95"]
        cells.append(f"{k}/{n} = {100 * pool['value']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] "
                     f"(seeds: {', '.join(str(e['successes']) for e in per)})")
    return cells


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Exact two-sided McNemar p of b = only_a, c = only_b discordant pairs: the binomial test of
    b successes in b + c trials at 1/2 (scipy's binomtest); 1.0 without discordant pairs."""
    from scipy.stats import binomtest

    n = int(only_a) + int(only_b)
    return 1.0 if n == 0 else float(binomtest(int(only_a), n, 0.5).pvalue)


def _episode_key(r: dict) -> tuple:
    """What fixes an evaluation episode's initial state: task, family, variant, episode seed."""
    return (r.get("task"), r["family"], r["variant"], r["seed"])


def paired_counts(base: dict[int, dict], other: dict[int, dict], task: str) -> tuple[int, int, int] | None:
    """(only base solved, only other solved, pairs) over the training seeds both were evaluated on
    for `task`, from {seed: {task: eval.json}} with per-episode results; each episode of seed s
    paired with the same episode of the other model's seed s. None unless every such seed's two
    evaluations hold the same episodes (another evaluation seed or count cannot be paired)."""
    only_a = only_b = pairs = 0
    seeds = sorted(s for s in base if task in base[s] and s in other and task in other[s])
    if not seeds:
        return None
    for s in seeds:
        ea, eb = base[s][task].get("per_episode"), other[s][task].get("per_episode")
        if not ea or not eb:
            return None
        a = {_episode_key(r): bool(r["success"]) for r in ea}
        b = {_episode_key(r): bool(r["success"]) for r in eb}
        if a.keys() != b.keys() or len(a) != len(ea) or len(b) != len(eb):   # same episodes, none twice
            return None
        only_a += sum(a[k] and not b[k] for k in a)
        only_b += sum(b[k] and not a[k] for k in a)
        pairs += len(a)
    return only_a, only_b, pairs


class Model(NamedTuple):
    """One trained model over seeds: its pipeline kind and report title, its run directory per
    seed, and its evaluations {E: {seed: {task: eval.json}}} (E: actions executed per chunk)."""
    kind: str
    title: str
    runs: dict[int, Path]
    evals: dict[int, dict[int, dict[str, dict]]]


def _read_evals(dirs: dict[int, Path]) -> dict[int, dict[int, dict[str, dict]]]:
    """{E: {seed: {task: eval.json}}} of the eval.json files in each seed's directory (one
    subdirectory per evaluation), grouped by their protocol's execution horizon."""
    out: dict[int, dict[int, dict[str, dict]]] = {}
    for seed, d in dirs.items():
        for f in sorted(d.glob("*/eval.json")):
            e = json.loads(f.read_text())
            horizon = int(e["protocol"].get("execute", 16))
            task = e["protocol"].get("task", f.parent.name)
            if task in out.setdefault(horizon, {}).setdefault(seed, {}):
                sys.exit(f"{f}: a second evaluation of {task} with {horizon} actions per chunk "
                         f"for training seed {seed}")
            out[horizon][seed][task] = e
    return out


def pipeline_models(run: Path) -> tuple[dict, list[int], list[Model]]:
    """The report, seeds and models of a `rsclviz pipeline` output (its eval/<kind>-seed<s>/)."""
    from rsclviz.pipeline import PipelineConfig

    rep = load_report(run)
    cfg = rep.get("pipeline", {}).get("config", {})
    seeds = list(cfg.get("seeds") or [0])
    kinds = PipelineConfig(rscl_reductions=tuple(cfg.get("rscl_reductions") or ("mean",))).models()
    models = [Model(kind, title, {s: run / "runs" / f"{kind}-seed{s}" for s in seeds},
                    _read_evals({s: run / "eval" / f"{kind}-seed{s}" for s in seeds}))
              for kind, title, _ in kinds]
    return rep, seeds, models


def _brief(evals: dict[int, dict[str, dict]]) -> dict[int, dict[str, dict]]:
    """{seed: {task: eval.json}} -> the same with each evaluation's counts and interval only."""
    return {s: {t: {k: e[k] for k in ("successes", "episodes", "success_rate", "ci95")} for t, e in per.items()}
            for s, per in evals.items()}


def _kind_of(checkpoint: Path) -> tuple[str, str, int]:
    """(pipeline kind, report title, training seed) of an rsclviz run, from its config.json."""
    from rsclviz.pipeline import ACTION_ONLY, RSCL_MODELS

    path = checkpoint / "config.json"
    if not path.is_file():
        sys.exit(f"{path}: not found; the analyze report names a checkpoint that is not here")
    cfg = json.loads(path.read_text())["config"]
    kind, title, _ = RSCL_MODELS[cfg.get("rscl_reduction", "mean")] if cfg.get("rscl") else ACTION_ONLY
    return kind, title, int(cfg["seed"])


MODEL_LAYERS = ("adapter", "projector", "summary")   # the layers of a model's own rows (not the backbone's)


def _kind_rank(kind: str) -> int:
    """Where a model kind goes in tables: action-only first, then the RS-CL reductions."""
    from rsclviz.pipeline import ACTION_ONLY, RSCL_MODELS

    order = [ACTION_ONLY[0]] + [k for k, _, _ in RSCL_MODELS.values()]
    return order.index(kind) if kind in order else len(order)


def _model_row(row: dict) -> tuple[Path, str] | None:
    """(checkpoint, layer) of a model's own row; None for a reference row (backbone, state)."""
    meta = row.get("meta") or {}
    if meta.get("layer") in MODEL_LAYERS and meta.get("checkpoint"):
        return Path(meta["checkpoint"]), meta["layer"]
    return None


def _main_values(row: dict) -> list[float]:
    """A row's scene and task-progress accuracy, CKNNA and cross-episode CKNNA (nan where absent)."""
    ck = row.get("cknna") or {}
    entries = (row.get("scene_accuracy"), row.get("phase_accuracy"), ck, ck.get("cross_episode"))
    return [float(e["value"]) if e and e.get("value") is not None else float("nan") for e in entries]


def analyze_models(dirs: list[Path]) -> tuple[dict, list[int], list[Model]]:
    """The models of `rsclviz analyze CKPT...` outputs of hand-trained checkpoints: one output per
    training seed listing every model, or several per seed (e.g. one per model: every measure of a
    row depends only on that row and the state, so one-model reports give the rows a joint one
    does); a reference row (backbone, state) given twice for a seed is taken from the first. Every
    seed must end with the same rows. A model's rows may be of any of its layers (adapter h,
    `--layer projector` z, `--layer summary` w); each is renamed to its model's title (", <layer>"
    added for z and w), and rows are put in one order: backbone, action-only, RS-CL models, the
    rest. A model's evaluations are its run's own subdirectories holding an eval.json (`rsclviz
    evaluate RUN ... --out RUN/<name>`). Returns the report aggregated over seeds
    (`rsclviz.pipeline.aggregate_seeds`: mean, sd and per-seed values)."""
    from rsclviz.pipeline import aggregate_seeds

    per_seed: dict[int, dict] = {}
    rows_of: dict[int, dict[tuple, dict]] = {}
    found: dict[str, tuple[str, dict[int, Path]]] = {}
    for d in dirs:
        rep = load_report(d)
        keyed, seeds = [], set()
        for row in rep["representations"]:
            # where the row goes in the merged table: (group, rank, kind or name, layer); group 1 the
            # models' own rows, action-only first; 0 / 2 the reference rows before (the backbone)
            # and after (the state) the model rows of their output
            model = _model_row(row)
            if model is None:
                key = (2 if seeds else 0, 0, row["name"], (row.get("meta") or {}).get("layer") or "")
            else:
                ckpt, layer = model
                kind, title, seed = _kind_of(ckpt)
                key = (1, _kind_rank(kind), kind, layer)
                row["name"] = title if layer == "adapter" else f"{title}, {layer}"
                seeds.add(seed)
                found.setdefault(kind, (title, {}))[1][seed] = ckpt
            keyed.append((key, row))
        if len(seeds) != 1:
            sys.exit(f"{d}: its checkpoints come from training seeds {sorted(seeds)}; give one "
                     "analyze output per training seed and model")
        seed = seeds.pop()
        merged = rows_of.setdefault(seed, {})
        for key, row in keyed:
            if key in merged and key[0] == 1:
                sys.exit(f"{d}: a second analyze output for training seed {seed} with the row "
                         f"{row['name']!r}")
            if key in merged and not np.allclose(_main_values(merged[key]), _main_values(row), equal_nan=True):
                sys.exit(f"{d}: its row {row['name']!r} differs from the same row of an earlier output "
                         f"for training seed {seed} (another dataset, stride or backbone?)")
            merged.setdefault(key, row)
        per_seed.setdefault(seed, rep)
    first: tuple | None = None
    for seed in sorted(rows_of):
        keys = tuple(sorted(rows_of[seed]))
        if first is not None and keys != first:
            ref = min(rows_of)
            sys.exit(f"training seed {seed}: its rows {[rows_of[seed][k]['name'] for k in keys]} differ "
                     f"from those of seed {ref} {[rows_of[ref][k]['name'] for k in first]}")
        first = first or keys
        per_seed[seed] = {**per_seed[seed], "representations": [rows_of[seed][k] for k in keys]}
    seeds = sorted(per_seed)
    rep = per_seed[seeds[0]] if len(seeds) == 1 else aggregate_seeds(per_seed)
    rep["seeds"] = seeds
    models = [Model(kind, title, runs, _read_evals(runs)) for kind, (title, runs) in
              sorted(found.items(), key=lambda kv: _kind_rank(kv[0]))]
    return rep, seeds, models


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--analyze", type=Path, nargs="+",
                    help="instead of --run: `rsclviz analyze` outputs of trained checkpoints, one per training "
                         "seed or one per seed and model; the evaluations are read from each run's subdirectories")
    ap.add_argument("--execute", default="",
                    help="comma list of execution horizons E to tabulate (default: every one evaluated)")
    args = ap.parse_args()
    from rsclviz.train.checkpoint import read_metrics

    rep, seeds, models = analyze_models(args.analyze) if args.analyze else pipeline_models(args.run)
    source = args.analyze[0] if args.analyze else args.run
    result: dict = {"run": str(args.run) if not args.analyze else [str(d) for d in args.analyze],
                    "seeds": seeds, "models": {}}
    if args.execute:
        keep = {int(e) for e in args.execute.split(",") if e.strip()}
        models = [m._replace(evals={h: ev for h, ev in m.evals.items() if h in keep}) for m in models]
    horizons = sorted({h for m in models for h in m.evals})
    tasks = sorted({t for m in models for ev in m.evals.values() for per in ev.values() for t in per})
    succ_rows, opt_rows = [], []
    for m in models:
        gaps = [loss_gaps(read_metrics(m.runs[s] / "metrics.jsonl")) for s in seeds
                if s in m.runs and (m.runs[s] / "metrics.jsonl").is_file()]
        result["models"][m.kind] = {"title": m.title, "optimisation": gaps,
                                    "success": _brief(m.evals[horizons[-1]]) if horizons and horizons[-1] in m.evals else {},
                                    "success_by_execute": {h: _brief(ev) for h, ev in m.evals.items()}}
        if gaps:
            opt = [m.title, mean_sd([g["fm_final"] for g in gaps], digits=3)]
            if "gap_ratio" in gaps[0]:
                opt += [mean_sd([g["rscl_start"] for g in gaps], digits=3), mean_sd([g["rscl_end"] for g in gaps], digits=3),
                        mean_sd([g["floor_end"] for g in gaps], digits=3), mean_sd([g["gap_ratio"] for g in gaps], digits=2)]
            else:
                opt += ["", "", "", ""]
            opt_rows.append(opt)
    base = next((m for m in models if m.kind == "action_only"), None)
    paired: dict = {}
    for h in reversed(horizons):   # the paper's protocol (16) first
        for m in models:
            if h in m.evals:
                label = m.title if len(horizons) == 1 else f"{m.title}, E = {h}"
                succ_rows.append([label] + success_cells(m.evals[h], tasks))
                if base is None or m is base or h not in base.evals:
                    continue
                cells = []
                for t in tasks:
                    c = paired_counts(base.evals[h], m.evals[h], t)
                    if c is None:
                        cells.append("n/a (not the same episodes)")
                        continue
                    p = mcnemar_exact(c[0], c[1])
                    paired.setdefault(m.kind, {}).setdefault(h, {})[t] = {
                        "only_action_only": c[0], "only_this": c[1], "pairs": c[2], "p": p}
                    cells.append(f"{c[0]} / {c[1]}, p = {p:.3f}")
                succ_rows.append(["paired vs action-only"] + cells)
    n_tests = sum(len(per) for by_h in paired.values() for per in by_h.values())
    for kind, by_h in paired.items():
        result["models"][kind]["paired_vs_action_only"] = by_h
    from rsclviz.io import write_json, write_text

    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "rscl_seeds.json", result)
    lines = ["# RS-CL against action-only over seeds", "", "## Representations", ""]
    lines += table_lines(["Representation", "scene acc. (%)", "task-progress acc. (%)", "CKNNA",
                          "CKNNA cross-episode"], representation_rows(rep, len(seeds)))
    lines += ["", f"- {provenance(rep, source).split(';')[0]}", "- mean ± sd over the training seeds (sd with ddof 1)",
              "- CKNNA cross-episode: same-episode neighbours excluded"]
    if succ_rows:
        lines += ["", "## Closed-loop success per task (pooled over seeds)", ""]
        lines += table_lines(["model"] + tasks, succ_rows)
        lines += ["", "- 95% Wilson intervals on the pooled counts; the models of one training seed meet the "
                  "same initial states",
                  f"- {' / '.join(map(str, horizons))} of each predicted chunk's 16 actions executed before re-planning"
                  + (" (E)" if len(horizons) > 1 else "")]
        if n_tests:
            lines += ["- paired vs action-only: the same training seed and evaluation episode for both; episodes "
                      "only action-only solved / only the model above solved, exact two-sided McNemar p; "
                      f"Bonferroni over the {n_tests} comparisons: p < {0.05 / n_tests:.4f}"]
    if opt_rows:
        lines += ["", f"## Optimisation (means over the first / last {WINDOW} steps)", ""]
        lines += table_lines(["model", "final L_FM", "L_RS-CL start", "L_RS-CL end", "floor (end)",
                              "gap end / gap start"], opt_rows)
        lines += ["", "- L_RS-CL as logged: averaged over anchors (a `sum` model optimises batch_size times it); "
                  "floor: the soft targets' mean entropy, the lowest value L_RS-CL can reach"]
    write_text(args.out / "rscl_seeds.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nwrote {args.out / 'rscl_seeds.md'}")


if __name__ == "__main__":
    main()
