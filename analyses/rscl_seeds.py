"""What RS-CL does over seeds (issue 11, item 4): action-only against RS-CL (averaged over anchors,
and summed as the paper's equation is written) with identical data, backbone and budget.

Reads a multi-seed pipeline run, e.g.

    rsclviz pipeline --preset quick --out runs/seeds --seeds 0,1,2 --rscl-reductions mean,sum --evaluate 20
    python analyses/rscl_seeds.py --run runs/seeds

and writes `rscl_seeds.md` / `rscl_seeds.json`:
- the representation table, mean +- sd over seeds (scene and task-progress KNN accuracy, CKNNA with
  every neighbour and CKNNA with same-episode neighbours excluded);
- closed-loop success per task and model: successes pooled over seeds with a 95% Wilson interval,
  and each seed's count (the models of training seed s meet evaluation seed s's initial states);
- optimisation per model: final L_FM, and for RS-CL models the contrastive loss against its floor
  (the soft targets' entropy): gap = L_RS-CL - floor over the first and the last 10 steps, and
  their ratio (issue 11 item 3 asks for <= 0.3).
The paper's numbers are anchors, printed by `knn_phase_table.py` and `representation_table.py`.
"""

from __future__ import annotations

import json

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


def main() -> None:
    args = parser(__doc__).parse_args()
    from rsclviz.train.checkpoint import read_metrics

    rep = load_report(args.run)
    cfg = rep.get("pipeline", {}).get("config", {})
    seeds = list(cfg.get("seeds") or [0])
    from rsclviz.pipeline import PipelineConfig

    models = PipelineConfig(rscl_reductions=tuple(cfg.get("rscl_reductions") or ("mean",))).models()
    result: dict = {"run": str(args.run), "seeds": seeds, "models": {}}
    tasks = sorted({p.name for s in seeds for kind, _, _ in models
                    for p in (args.run / "eval" / f"{kind}-seed{s}").glob("*") if (p / "eval.json").is_file()})
    succ_rows, opt_rows, horizons = [], [], set()
    for kind, title, _ in models:
        evals, gaps = {}, []
        for s in seeds:
            ev_dir = args.run / "eval" / f"{kind}-seed{s}"
            evals[s] = {t: json.loads((ev_dir / t / "eval.json").read_text()) for t in tasks
                        if (ev_dir / t / "eval.json").is_file()}
            metrics = args.run / "runs" / f"{kind}-seed{s}" / "metrics.jsonl"
            if metrics.is_file():
                gaps.append(loss_gaps(read_metrics(metrics)))
        result["models"][kind] = {"title": title, "optimisation": gaps, "success": {
            s: {t: {k: e[k] for k in ("successes", "episodes", "success_rate", "ci95")} for t, e in ev.items()}
            for s, ev in evals.items()}}
        horizons |= {e["protocol"].get("execute", 16) for ev in evals.values() for e in ev.values()}
        if tasks:
            succ_rows.append([title] + success_cells(evals, tasks))
        if gaps:
            opt = [title, mean_sd([g["fm_final"] for g in gaps], digits=3)]
            if "gap_ratio" in gaps[0]:
                opt += [mean_sd([g["rscl_start"] for g in gaps], digits=3), mean_sd([g["rscl_end"] for g in gaps], digits=3),
                        mean_sd([g["floor_end"] for g in gaps], digits=3), mean_sd([g["gap_ratio"] for g in gaps], digits=2)]
            else:
                opt += ["", "", "", ""]
            opt_rows.append(opt)
    from rsclviz.io import write_json, write_text

    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "rscl_seeds.json", result)
    lines = ["# RS-CL against action-only over seeds", "", "## Representations", ""]
    lines += table_lines(["Representation", "scene acc. (%)", "task-progress acc. (%)", "CKNNA",
                          "CKNNA cross-episode"], representation_rows(rep, len(seeds)))
    lines += ["", f"- {provenance(rep, args.run).split(';')[0]}", "- mean ± sd over the training seeds (sd with ddof 1)",
              "- CKNNA cross-episode: same-episode neighbours excluded"]
    if succ_rows:
        lines += ["", "## Closed-loop success per task (pooled over seeds)", ""]
        lines += table_lines(["model"] + tasks, succ_rows)
        lines += ["", "- 95% Wilson intervals on the pooled counts; the models of training seed s meet the "
                  "same initial states, those of evaluation seed s",
                  f"- {' / '.join(map(str, sorted(horizons)))} of each predicted chunk's 16 actions executed before re-planning"]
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
