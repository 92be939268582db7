"""Closed-loop success against the execution horizon: how many actions E of each predicted chunk
of 16 a policy executes before it re-plans, per task and model, pooled over training seeds.

The paper executes all 16 actions of a chunk (Appendix F); the feedback experts the paper preset
can be generated with act on what they see at every step, so a policy that re-plans more often
can correct its own drift. This script scores every model of a pipeline (`RUN/runs/<model>-seed<s>`)
at each E with `rsclviz.evaluate.evaluate` on the pipeline's protocol: `--episodes` new initial
states per task, the models of training seed s on evaluation seed s's. An evaluation the pipeline
already made (`RUN/eval/<model>-seed<s>/<task>/eval.json`, same episodes, seed and E) is reused;
the others are written under `OUT/execute_horizon/` and reused when the script runs again.

Writes `execute_horizon.json`, `execute_horizon.md` (per model and E: successes pooled over the
seeds, Wilson 95%, each seed's count) and `execute_horizon.png/.pdf`.

Usage:
    python analyses/execute_horizon.py --run runs/quick [--execute 16,8,4,2] [--episodes 20]
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from common import parser, write_markdown
from rscl_seeds import success_cells

RUN_DIR = re.compile(r"^(.+)-seed(\d+)$")


def model_runs(run: Path) -> dict[str, dict[int, Path]]:
    """{model kind: {training seed: run directory}} of a pipeline's finished training runs."""
    out: dict[str, dict[int, Path]] = {}
    root = run / "runs"
    for p in sorted(root.iterdir()) if root.is_dir() else []:
        m = RUN_DIR.match(p.name)
        if m and (p / "model.safetensors").is_file():
            out.setdefault(m.group(1), {})[int(m.group(2))] = p
    return out


def matches(result: dict, episodes: int, seed: int, execute: int) -> bool:
    """Whether an eval.json holds this evaluation (an eval.json without `execute` executed 16)."""
    p = result.get("protocol", {})
    return (result.get("episodes") == episodes and p.get("seed") == seed
            and p.get("execute", 16) == execute)


def plot(result: dict, path: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rsclviz.evaluate import wilson
    from rsclviz.viz.figures import save_figure

    tasks, horizons = result["tasks"], result["execute"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for model, by_e in result["models"].items():
            k = [sum(by_e[str(e)][s][task]["successes"] for s in by_e[str(e)]) for e in horizons]
            n = [sum(by_e[str(e)][s][task]["episodes"] for s in by_e[str(e)]) for e in horizons]
            ci = [wilson(a, b) for a, b in zip(k, n)]
            ax.errorbar(horizons, [100 * a / b for a, b in zip(k, n)], capsize=3, marker="o", label=model,
                        yerr=[[100 * (a / b - c[0]) for a, b, c in zip(k, n, ci)],
                              [100 * (c[1] - a / b) for a, b, c in zip(k, n, ci)]])
        ax.set_xscale("log", base=2)
        ax.set_xticks(horizons, [str(e) for e in horizons])
        ax.set_title(task)
        ax.set_xlabel("actions executed per chunk of 16")
        ax.set_ylim(-2, 102)
    axes[0][0].set_ylabel("success (%)")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--execute", default="16,8,4,2", help="execution horizons E, comma separated (1..16)")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task, model and E")
    ap.add_argument("--tasks", default="reach,open_door,pick_place")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from rsclviz.evaluate import evaluate, write_eval
    from rsclviz.io import write_json

    try:
        horizons = sorted({int(e) for e in args.execute.split(",") if e.strip()}, reverse=True)
    except ValueError:
        raise SystemExit(f"--execute: expected integers like 16,4, got {args.execute!r}") from None
    if not horizons or not all(1 <= e <= 16 for e in horizons):
        raise SystemExit(f"--execute: each horizon must be in 1..16, got {args.execute!r}")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    runs = model_runs(args.run)
    if not runs:
        raise SystemExit(f"{args.run}/runs: no finished training runs; run `rsclviz pipeline --out {args.run}` first")
    result: dict = {"run": str(args.run), "episodes": args.episodes, "tasks": tasks, "execute": horizons,
                    "models": {}}
    rows = []
    for model, seeds in runs.items():
        for e in horizons:
            per_seed: dict[int, dict] = {}
            for s, run in sorted(seeds.items()):
                for t in tasks:
                    mine = args.out / "execute_horizon" / f"{model}-seed{s}" / f"e{e}" / t / "eval.json"
                    theirs = args.run / "eval" / f"{model}-seed{s}" / t / "eval.json"
                    found = next((json.loads(p.read_text()) for p in (theirs, mine) if p.is_file()
                                  and matches(json.loads(p.read_text()), args.episodes, s, e)), None)
                    if found is None:
                        found = evaluate(run, t, episodes=args.episodes, seed=s, workers=args.workers,
                                         execute=e, progress=False)
                        write_eval(mine.parent, found)
                    per_seed.setdefault(s, {})[t] = {k: found[k] for k in ("successes", "episodes", "success_rate")}
                    print(f"{model} seed {s} E={e} {t}: {found['successes']}/{found['episodes']}", flush=True)
            result["models"].setdefault(model, {})[str(e)] = per_seed
            rows.append([model, str(e)] + success_cells(per_seed, tasks))
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "execute_horizon.json", result)
    seeds = sorted({s for m in runs.values() for s in m})
    write_markdown(args.out / "execute_horizon.md", "Closed-loop success against the execution horizon",
                   ["model", "E (actions per chunk)"] + [f"{t}" for t in tasks], rows,
                   [f"{args.episodes} new initial states per task, model, seed and E; training seed s's "
                    f"models on evaluation seed s's (seeds {seeds}); successes pooled over the seeds, 95% "
                    "Wilson intervals, each seed's count in brackets",
                    "E = 16 executes every predicted action before re-planning (the paper's protocol)"])
    paths = plot(result, args.out / "execute_horizon")
    print("wrote", ", ".join(str(p) for p in paths))


if __name__ == "__main__":
    main()
