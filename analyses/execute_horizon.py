"""Closed-loop success against the execution horizon: how many actions E of each predicted chunk
of 16 a policy executes before it re-plans, per task and model, pooled over training seeds.

The paper executes all 16 actions of a chunk (Appendix F); the feedback experts the paper preset
can be generated with act on what they see at every step, so a policy that re-plans more often
can correct its own drift. This script scores every model of a pipeline (`RUN/runs/<model>-seed<s>`)
at each E with `rsclviz.evaluate.evaluate` on the pipeline's protocol: `--episodes` new initial
states per task, the models of training seed s on evaluation seed s's, the pipeline's models,
seeds and tasks. The pipeline's own evaluation (`RUN/eval/<model>-seed<s>/`) is reused when its
stamp says it was made of these weights with the same episodes and E; the others are written
under `OUT/execute_horizon/` with the weights' digest and reused when the script runs again on
the same weights.

Writes `execute_horizon.json`, `execute_horizon.md` (per model and E: successes pooled over the
seeds, Wilson 95%, each seed's count) and `execute_horizon.png/.pdf`.

Usage:
    python analyses/execute_horizon.py --run runs/quick [--execute 16,8,4,2] [--episodes 20]
"""

from __future__ import annotations

import json
from pathlib import Path

from common import parser, save_success_panels, write_markdown
from rscl_seeds import success_cells

def current(result: dict, episodes: int, seed: int, execute: int, weights: str | None) -> bool:
    """Whether an eval.json this script wrote holds this evaluation: the same weights (sha256
    prefix), episodes, seed, execution horizon, batching and protocol version."""
    from rsclviz.evaluate import BATCH, EVAL_PROTOCOL

    p = result.get("protocol", {})
    return (result.get("weights") == weights and weights is not None and result.get("episodes") == episodes
            and p.get("seed") == seed and p.get("execute") == execute and p.get("batch") == BATCH
            and p.get("version") == EVAL_PROTOCOL)


def plot(result: dict, path: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rsclviz.evaluate import wilson

    tasks, horizons = result["tasks"], result["execute"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for model, by_e in result["models"].items():
            k = [sum(by_e[str(e)][s][task]["successes"] for s in by_e[str(e)]) for e in horizons]
            n = [sum(by_e[str(e)][s][task]["episodes"] for s in by_e[str(e)]) for e in horizons]
            ci = [wilson(a, b) for a, b in zip(k, n)]
            ax.errorbar(horizons, [100 * a / b for a, b in zip(k, n)], capsize=3, marker="o",
                        label=result["titles"].get(model, model),
                        yerr=[[100 * (a / b - c[0]) for a, b, c in zip(k, n, ci)],
                              [100 * (c[1] - a / b) for a, b, c in zip(k, n, ci)]])
        ax.set_xscale("log", base=2)
        ax.set_xticks(horizons, [str(e) for e in horizons])
        ax.set_xlabel("actions executed per chunk of 16")
    return save_success_panels(fig, axes, tasks, path)


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--execute", default="16,8,4,2", help="execution horizons E, comma separated (1..16)")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task, model and E")
    ap.add_argument("--tasks", default=None, help="a subset of the pipeline's tasks (default: all of them)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from rsclviz.errors import RsclvizError

    try:
        run(args)
    except RsclvizError as e:
        raise SystemExit(f"error: {e}") from None


def run(args) -> None:
    from rsclviz.evaluate import evaluate, write_eval
    from rsclviz.io import write_json
    from rsclviz.pipeline import Stages, config_from_json, evaluation_inputs
    from rsclviz.validate import MAX_WORKERS, check_int

    check_int("--episodes", args.episodes, 1)
    check_int("--workers", args.workers, 1, MAX_WORKERS)
    try:
        horizons = sorted({int(e) for e in args.execute.split(",") if e.strip()}, reverse=True)
    except ValueError:
        raise SystemExit(f"error: --execute: expected integers like 16,4, got {args.execute!r}") from None
    if not horizons or not all(1 <= e <= 16 for e in horizons):
        raise SystemExit(f"error: --execute: each horizon must be in 1..16, got {args.execute!r}")
    meta = args.run / "pipeline.json"
    if not meta.is_file():
        raise SystemExit(f"error: {meta}: not found; run `rsclviz pipeline --out {args.run}` first")
    cfg = config_from_json(json.loads(meta.read_text())["config"])
    all_tasks = list(cfg.generate_args().tasks)
    tasks = all_tasks if args.tasks is None else [t.strip() for t in args.tasks.split(",") if t.strip()]
    if not tasks or set(tasks) - set(all_tasks):
        raise SystemExit(f"error: --tasks: expected some of the pipeline's tasks {', '.join(all_tasks)}, got {args.tasks!r}")
    runs = {kind: {s: args.run / "runs" / f"{kind}-seed{s}" for s in cfg.seeds} for kind, _, _ in cfg.models()}
    titles = {kind: title for kind, title, _ in cfg.models()}
    missing = [p.name for seeds in runs.values() for p in seeds.values() if not (p / "model.safetensors").is_file()]
    if missing:
        raise SystemExit(f"error: {args.run}/runs: {', '.join(missing)} not trained yet; run the pipeline to the end first")
    stages = Stages(args.run, lambda m: None)
    result: dict = {"run": str(args.run), "episodes": args.episodes, "tasks": tasks, "execute": horizons,
                    "titles": titles, "models": {}}
    rows = []
    for model, seeds in runs.items():
        # once per run: the weights' digest (hashed once, in the stage inputs) and whether the
        # pipeline's own evaluation is of these weights (its stamp matches)
        stamped, weights = {}, {}
        for s, run in seeds.items():
            inputs = evaluation_inputs(cfg, run, all_tasks)
            weights[s] = inputs["weights"]
            stamped[s] = stages.done(f"eval-{model}-seed{s}", inputs, [args.run / "eval" / f"{model}-seed{s}" / "eval.json"])
        for e in horizons:
            per_seed: dict[int, dict] = {}
            for s, run in sorted(seeds.items()):
                theirs = args.run / "eval" / f"{model}-seed{s}"
                pipeline_made = stamped[s] and cfg.eval_episodes == args.episodes and cfg.eval_execute == e
                for t in tasks:
                    mine = args.out / "execute_horizon" / f"{model}-seed{s}" / f"e{e}" / t / "eval.json"
                    if pipeline_made:
                        found = json.loads((theirs / t / "eval.json").read_text())
                    elif mine.is_file() and current(found := json.loads(mine.read_text()), args.episodes, s, e, weights[s]):
                        pass
                    else:
                        found = {**evaluate(run, t, episodes=args.episodes, seed=s, workers=args.workers,
                                            execute=e, progress=False), "weights": weights[s]}
                        write_eval(mine.parent, found)
                    per_seed.setdefault(s, {})[t] = {k: found[k] for k in ("successes", "episodes", "success_rate")}
                    print(f"{model} seed {s} E={e} {t}: {found['successes']}/{found['episodes']}", flush=True)
            result["models"].setdefault(model, {})[str(e)] = per_seed
            rows.append([titles[model], str(e)] + success_cells(per_seed, tasks))
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "execute_horizon.json", result)
    write_markdown(args.out / "execute_horizon.md", "Closed-loop success against the execution horizon",
                   ["model", "E (actions per chunk)"] + tasks, rows,
                   [f"{args.episodes} new initial states per task, model, seed and E; training seed s's "
                    f"models on evaluation seed s's (seeds {list(cfg.seeds)}); successes pooled over the "
                    "seeds, 95% Wilson intervals, each seed's count in brackets",
                    "E = 16 executes every predicted action before re-planning (the paper's protocol)"])
    paths = plot(result, args.out / "execute_horizon")
    print("wrote", ", ".join(str(p) for p in paths))


if __name__ == "__main__":
    main()
