"""CLI: `rsclviz pipeline` (generate -> pre-train -> train action-only + RS-CL -> extract -> analyze)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from rsclviz.cli.app import app
from rsclviz.errors import RsclvizError


@app.command("pipeline")
def pipeline(
    out: Annotated[Path, typer.Option(help="output directory (data, backbone, runs, bundles, report, figures)")],
    preset: Annotated[str, typer.Option(help="quick (minutes) or paper (the paper's analysis scale)")] = "quick",
    seeds: Annotated[str, typer.Option(help="training seeds, comma separated")] = "0",
    size: Annotated[str, typer.Option(help="model size: small (default) or tiny")] = "small",
    steps: Annotated[Optional[int], typer.Option(help="training steps (default: the trainer's)")] = None,
    pretrain_steps: Annotated[Optional[int], typer.Option(help="backbone pre-training steps")] = None,
    backbone_objective: Annotated[str, typer.Option(help="backbone pre-training: simclr or grounding")] = "simclr",
    backbone_positives: Annotated[str, typer.Option(help="simclr's positive pairs: frame or episode")] = "frame",
    train_config: Annotated[Optional[Path], typer.Option(help="flat TOML of TrainConfig fields for every model")] = None,
    backbone_config: Annotated[Optional[Path], typer.Option(
        help="flat TOML of backbone pre-training options (steps, scenes, keypoints, locate, fuse, ...)")] = None,
    stride: Annotated[Optional[int], typer.Option(help="extraction stride (default 4 quick, 16 paper)")] = None,
    episodes: Annotated[Optional[int], typer.Option(help="override the preset's episode count")] = None,
    tasks: Annotated[Optional[str], typer.Option(help="override the preset's tasks")] = None,
    image_size: Annotated[int, typer.Option(help="camera resolution")] = 96,
    expert: Annotated[str, typer.Option(
        help="demonstrations: scripted (per-episode plans) or feedback (actions follow from the "
             "observation)")] = "scripted",
    pushes: Annotated[float, typer.Option(
        help="feedback expert: probability per control step that the arm is pushed off the "
             "expert's path for 3-8 steps while it approaches an object (recovery data, DART; 0: "
             "none)")] = 0.0,
    projections: Annotated[str, typer.Option(help="trajectory figures: tsne,umap,pca or none")] = "tsne,umap",
    workers: Annotated[int, typer.Option(help="generator and evaluation worker processes")] = 2,
    train_jobs: Annotated[int, typer.Option(
        help="models trained at once, one process each with the trainer's torch threads (1 by "
             "default: one core per model); the same weights as one after another")] = 1,
    evaluate: Annotated[int, typer.Option(help="closed-loop episodes per task and model (0: skip)")] = 0,
    execute: Annotated[int, typer.Option(
        help="evaluation: actions executed per predicted chunk of 16 before re-planning")] = 16,
    rscl_reductions: Annotated[str, typer.Option(
        help="RS-CL models per seed, by loss reduction over anchors: mean (default), sum (the "
             "paper's equation as written), or mean,sum")] = "mean",
) -> None:
    """Reproduce the representation analysis end to end (resumable: rerun to continue)."""
    from rsclviz.pipeline import PipelineConfig, run_pipeline
    from rsclviz.report import render_markdown

    try:
        seed_list = tuple(int(s) for s in seeds.split(",") if s.strip())
    except ValueError:
        raise RsclvizError(f"--seeds: expected integers like 0,1,2, got {seeds!r}") from None
    methods = tuple(m.strip() for m in projections.split(",") if m.strip() and m.strip() != "none")
    from rsclviz.model.config import read_toml
    from rsclviz.validate import check_int

    check_int("evaluate", evaluate, 0)   # named as the flags here: the config's fields are eval_*
    check_int("execute", execute, 1, 16)
    settings = tuple(sorted(read_toml(train_config).items())) if train_config is not None else ()
    bb_settings = tuple(sorted(read_toml(backbone_config).items())) if backbone_config is not None else ()
    cfg = PipelineConfig(train_settings=settings, backbone_settings=bb_settings, preset=preset, seeds=seed_list, size=size, steps=steps,
                         pretrain_steps=pretrain_steps, backbone_objective=backbone_objective,
                         backbone_positives=backbone_positives, stride=stride, episodes=episodes,
                         tasks=tasks, image_size=image_size, expert=expert, pushes=pushes, projections=methods,
                         eval_episodes=evaluate, eval_execute=execute,
                         rscl_reductions=tuple(r.strip() for r in rscl_reductions.split(",") if r.strip()))
    report = run_pipeline(out, cfg, workers=workers, log=lambda m: typer.echo(m, err=True),
                          train_jobs=train_jobs)
    typer.echo(render_markdown(report))
    typer.echo(f"wrote {out / 'report.md'}")
