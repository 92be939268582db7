"""Shared runner of the two ablation tables: train one RS-CL variant per setting on a pipeline's
data and backbone (same seed and steps as its RS-CL run), then measure each variant's
conditioning embeddings.

The paper's ablation tables report RoboCasa success rates; the compact setting reports what it
can measure without a closed-loop evaluation: task-phase KNN accuracy, scene accuracy, CKNNA
and the final flow-matching loss of each variant, next to the paper's success rates as anchors.
"""

from __future__ import annotations

import json

from common import load_report, parser, pct, provenance, write_markdown


def run_ablation(field: str, settings: list[tuple[str, dict]], paper: dict[str, float], title: str,
                 out_name: str, doc: str) -> None:
    ap = parser(doc)
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the pipeline's)")
    ap.add_argument("--size", default=None, help="model size (default: the pipeline's)")
    args = ap.parse_args()
    rep = load_report(args.run)
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.extract import checkpoint_bundle
    from rsclviz.model.config import TrainConfig
    from rsclviz.report import Protocol, build_report
    from rsclviz.train.trainer import train

    pcfg = rep["pipeline"]["config"]
    size = args.size or pcfg["size"]
    seed = pcfg["seeds"][0]
    stride = rep["pipeline"]["dataset"]["stride"]
    data, backbone = args.run / "data", args.run / "backbone"
    ds = open_dataset(data)
    bundles, losses = [], {}
    for label, overrides in settings:
        over = {"seed": seed, **overrides}
        if args.steps or pcfg.get("steps"):
            over["steps"] = args.steps or pcfg["steps"]
        cfg = TrainConfig.for_size(size, **over)
        run = args.run / "ablations" / f"{field}-{label.replace(' ', '_')}"
        if not (run / "model.safetensors").is_file():
            train(data, backbone, run, cfg, resume=run.exists(), cache_dir=args.run / "cache")
        summ = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
        losses[label] = summ.get("final_fm_mean10")
        b = checkpoint_bundle(run, ds, stride=stride)
        import dataclasses

        bundles.append(dataclasses.replace(b, meta={**b.meta, "name": label}))
    res = build_report(bundles, Protocol(seed=seed))
    table = []
    for label, r in zip([s[0] for s in settings], res["representations"]):
        fm = losses.get(label)
        table.append([label, pct(r["phase_accuracy"]), pct(r["scene_accuracy"]),
                      f"{r['cknna']['value']:.3f}", "n/a" if fm is None else f"{fm:.4f}",
                      f"{paper[label]:.1f}" if label in paper else "n/a"])
    write_markdown(args.out / f"{out_name}.md", title,
                   ["Setting", "task-progress acc. (%)", "scene acc. (%)", "CKNNA", "final FM loss (mean of last 10 logged)",
                    "paper SR % (RoboCasa, anchor)"], table,
                   [provenance(rep, args.run), f"variants trained with size={size}, seed={seed}",
                    "success rates need closed-loop evaluation (rsclviz evaluate, not yet available)"])
