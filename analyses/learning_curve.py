"""Learning curves: closed-loop success of every kept checkpoint against the training minutes it
took, per task and model, next to the zero-action policy (the issue 11 deliverable).

For each training run of a pipeline (`RUN/runs/<model>-seed<s>/`) every checkpoint in
`checkpoints/step-N/` is scored with `rsclviz.evaluate.evaluate` on the same `--episodes`
evaluation episodes per task (the evaluation seed stream, training scene families, new initial
states). Training minutes at step N: the run's `metrics.jsonl` wall clock at the last logged step
<= N, summed over sessions (a resumed run restarts its clock; the earlier sessions' last times are
added). The pipeline keeps 2 checkpoints (every 100 steps); for a denser curve train into a new
`--out` with, e.g., `--train-config` holding `ckpt_every = 50` and `keep_checkpoints = 100` (a
finished run is kept whatever its checkpoint cadence: they do not change the weights).

Writes `learning_curve.json`, `learning_curve.md` and `learning_curve.png/.pdf` (success with 95%
Wilson intervals against minutes, one panel per task).

Usage:
    python analyses/learning_curve.py --run runs/quick [--episodes 20] [--tasks reach,open_door] [--execute 16,4]

(`--execute`: actions executed per predicted chunk before re-planning, each scored as its own
curve, "<model>, E = <e>", when more than one is given.)

(`--tasks` defaults to the pipeline's tasks.)
"""

from __future__ import annotations

import re
from pathlib import Path

from common import parser, save_success_panels, write_markdown

STEP_DIR = re.compile(r"^step-(\d+)$")


def training_minutes(metrics: list[dict]) -> list[tuple[int, float]]:
    """(step, cumulative training minutes) of each logged record, in log order. A record whose
    clock is below the previous one starts a new session (a resume): the earlier sessions' last
    clock readings are added to it. A step logged twice (redone after a resume) keeps its last,
    and the minutes spent on the lost steps are counted."""
    out: list[tuple[int, float]] = []
    offset, last = 0.0, 0.0
    for rec in metrics:
        t = float(rec["time_s"])
        if t < last:
            offset += last
        last = t
        out.append((int(rec["step"]), (offset + t) / 60.0))
    return out


def minutes_at(curve: list[tuple[int, float]], step: int) -> float | None:
    """Minutes at the last logged record of `step` or of the closest earlier step (None when
    nothing was logged up to it)."""
    best = None
    for s, m in curve:
        if s <= step and (best is None or s >= best[0]):
            best = (s, m)
    return None if best is None else best[1]


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """(step, directory) of a training run's kept checkpoints, by step."""
    root = run / "checkpoints"
    found = [(int(m.group(1)), p) for p in root.iterdir() if p.is_dir() and (m := STEP_DIR.match(p.name))] \
        if root.is_dir() else []
    return sorted(found)


def pipeline_tasks(run: Path) -> list[str]:
    """The tasks the pipeline at `run` generated (its pipeline.json), so that no model is scored
    on a task it never trained on; all three without a pipeline.json."""
    import json

    from rsclviz.pipeline import config_from_json
    from rsclviz.sim.tasks import TASK_NAMES

    meta = run / "pipeline.json"
    if not meta.is_file():
        return list(TASK_NAMES)
    return list(config_from_json(json.loads(meta.read_text())["config"]).generate_args().tasks)


def curve_table(points: list[dict]) -> tuple[list[str], list[list[str]]]:
    tasks = sorted({p["task"] for p in points})
    header = ["model", "step", "training min"] + [f"{t} success (%)" for t in tasks]
    rows = []
    for key in sorted({(p["model"], p["step"]) for p in points}, key=lambda k: (k[0] == "zero", k)):
        cells = {p["task"]: p for p in points if (p["model"], p["step"]) == key}
        first = next(iter(cells.values()))
        minutes = "" if first["minutes"] is None else f"{first['minutes']:.1f}"
        rows.append([key[0], "" if key[0] == "zero" else str(key[1]), minutes] + [
            f"{100 * c['success_rate']:.1f} [{100 * c['ci95'][0]:.1f}, {100 * c['ci95'][1]:.1f}] ({c['successes']}/{c['episodes']})"
            if (c := cells.get(t)) else "" for t in tasks])
    return header, rows


def plot(points: list[dict], path: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    tasks = sorted({p["task"] for p in points})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for model in sorted({p["model"] for p in points if p["model"] != "zero"}):
            ps = sorted((p for p in points if p["model"] == model and p["task"] == task),
                        key=lambda p: p["step"])
            xs = [p["minutes"] or 0.0 for p in ps]
            ax.plot(xs, [100 * p["success_rate"] for p in ps], "o-", label=model)
            ax.fill_between(xs, [100 * p["ci95"][0] for p in ps], [100 * p["ci95"][1] for p in ps], alpha=0.2)
        zero = [p for p in points if p["model"] == "zero" and p["task"] == task]
        if zero:
            ax.axhline(100 * zero[0]["success_rate"], color="grey", ls="--", lw=1, label="zero action")
        ax.set_xlabel("training minutes")
    return save_success_panels(fig, axes, tasks, path)


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task and checkpoint")
    ap.add_argument("--tasks", default=None, help="tasks to score (default: the pipeline's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed stream")
    ap.add_argument("--execute", default="16", help="comma list of actions executed per chunk (E) to score")
    args = ap.parse_args()
    from rsclviz.evaluate import evaluate
    from rsclviz.io import write_json
    from rsclviz.train.checkpoint import read_metrics

    try:
        horizons = [int(e) for e in args.execute.split(",") if e.strip()]
    except ValueError:
        horizons = []
    if not horizons or any(e < 1 or e > 16 for e in horizons):
        raise SystemExit(f"--execute {args.execute!r}: give actions per chunk in 1..16, e.g. 16,4")

    runs = sorted(p for p in (args.run / "runs").iterdir() if p.is_dir()) if (args.run / "runs").is_dir() else []
    if not runs:
        raise SystemExit(f"{args.run}/runs: no training runs; run `rsclviz pipeline --out {args.run}` first")
    tasks = pipeline_tasks(args.run) if args.tasks is None else [t.strip() for t in args.tasks.split(",") if t.strip()]
    points: list[dict] = []

    def score(model: str, step: int, minutes: float | None, target: str | Path, execute: int = 16) -> None:
        for task in tasks:
            r = evaluate(str(target), task, episodes=args.episodes, seed=args.seed, workers=args.workers,
                         progress=False, execute=execute)
            points.append({"model": model, "step": step, "minutes": minutes, "task": task, "execute": execute,
                           "successes": r["successes"], "episodes": r["episodes"],
                           "success_rate": r["success_rate"], "ci95": r["ci95"]})
            print(f"{model} step {step} ({'' if minutes is None else f'{minutes:.1f} min'}) {task}: "
                  f"{r['successes']}/{r['episodes']}", flush=True)

    score("zero", 0, None, "zero")
    for run in runs:
        curve = training_minutes(read_metrics(run / "metrics.jsonl"))
        for step, ck in checkpoints(run):
            for e in horizons:
                score(run.name if len(horizons) == 1 else f"{run.name}, E = {e}", step,
                      minutes_at(curve, step), ck, execute=e)

    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "learning_curve.json",
               {"run": str(args.run), "episodes": args.episodes, "seed": args.seed, "execute": horizons,
                "points": points})
    header, rows = curve_table(points)
    write_markdown(args.out / "learning_curve.md", "Closed-loop success against training minutes",
                   header, rows,
                   [f"{args.episodes} evaluation episodes per task and checkpoint (seed stream {args.seed}, "
                    "training scene families, new initial states); 95% Wilson intervals; "
                    f"E = {' / '.join(map(str, horizons))} of each predicted chunk's 16 actions executed before re-planning",
                    "training minutes: wall clock of the run's training loop up to that step "
                    "(summed over resumed sessions)"])
    paths = plot(points, args.out / "learning_curve")
    print("wrote", ", ".join(str(p) for p in paths))


if __name__ == "__main__":
    main()
