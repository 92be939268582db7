"""CLI: `rsclviz pretrain-backbone` and `rsclviz train` (the compact VLA with or without RS-CL)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from rsclviz.cli.app import app


@app.command("pretrain-backbone")
def pretrain_backbone_cmd(
    data: Annotated[Path, typer.Option(help="LeRobot dataset directory (camera frames)")],
    out: Annotated[Path, typer.Option(help="output directory, e.g. backbones/NAME")],
    size: Annotated[str, typer.Option(help="backbone size: tiny or small")] = "small",
    steps: Annotated[Optional[int], typer.Option(help="optimisation steps (default: the size's preset)")] = None,
    batch_size: Annotated[Optional[int], typer.Option(help="frames per batch")] = None,
    seed: Annotated[int, typer.Option(help="random seed")] = 0,
    threads: Annotated[int, typer.Option(help="torch threads")] = 1,
    objective: Annotated[str, typer.Option(help="simclr (the dataset's frames) or grounding (annotated "
                                                "renders of fresh scenes: object positions)")] = "simclr",
    scenes: Annotated[Optional[int], typer.Option(help="grounding: annotated scenes to render (default: the size's)")] = None,
    workers: Annotated[int, typer.Option(help="grounding: render processes")] = 2,
    coords: Annotated[bool, typer.Option(help="CoordConv: x, y input planes beside RGB")] = False,
    jitter: Annotated[float, typer.Option(help="grounding: photometric jitter strength, 0..2 (0: off)")] = 0.0,
    positives: Annotated[Optional[str], typer.Option(
        help="simclr's positive pairs: frame (two augmentations of one frame) or episode (two frames "
             "of one episode and camera; default: the size's preset)")] = None,
    detect: Annotated[float, typer.Option(help="grounding: weight of the per-view detection term "
                                               "(each image token scores where each object is; 0: off)")] = 0.0,
    keypoints: Annotated[int, typer.Option(help="soft-argmax keypoints per view, carried by one more "
                                                "token per view (0: off)")] = 0,
    locate: Annotated[float, typer.Option(help="grounding: weight of the keypoint localisation term "
                                               "(keypoint k trained to where object k appears; needs "
                                               "--keypoints 4 or more; 0: off)")] = 0.0,
    fuse: Annotated[bool, typer.Option(help="one more token after the views, an MLP over every view's "
                                            "keypoints (needs --keypoints)")] = False,
    image_size: Annotated[Optional[int], typer.Option(help="square size the frames are resized to "
                                                           "(default: the size's, 64 for small)")] = None,
    own_arm: Annotated[float, typer.Option(help="grounding: fraction of annotated scenes showing the arm of an "
                                                "expert rollout in their own layout (0..1)")] = 0.0,
    own_noise: Annotated[float, typer.Option(help="grounding: half of the own-arm frames with each arm joint moved "
                                                  "within +-OWN_NOISE rad (0..1)")] = 0.0,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Pre-train the frozen backbone without robot states or actions (SimCLR or grounding)."""
    from rsclviz.errors import RsclvizError
    from rsclviz.model.backbone import META
    from rsclviz.train.pretrain import pretrain_backbone

    if (out / META).exists():
        raise RsclvizError(f"{out}: a backbone already exists there")
    summary = pretrain_backbone(data, out, size=size, steps=steps, batch_size=batch_size, seed=seed,
                                threads=threads, objective=objective, scenes=scenes, workers=workers,
                                coords=coords, jitter=jitter, positives=positives, detect=detect,
                                keypoints=keypoints, locate=locate, fuse=fuse, image_size=image_size, own_arm=own_arm,
                                own_noise=own_noise,
                                progress=progress)
    typer.echo(json.dumps(summary, indent=2))
    typer.echo(f"wrote {out}")


@app.command("train")
def train_cmd(
    data: Annotated[Path, typer.Option(help="LeRobot dataset directory")],
    backbone: Annotated[Path, typer.Option(help="backbone directory (pretrain-backbone output or a "
                                                "Hugging Face vision model directory)")],
    out: Annotated[Path, typer.Option(help="run directory, e.g. runs/NAME")],
    rscl: Annotated[Optional[bool], typer.Option("--rscl/--no-rscl", help="add the RS-CL loss")] = None,
    steps: Annotated[Optional[int], typer.Option(help="optimisation steps")] = None,
    batch_size: Annotated[Optional[int], typer.Option(help="global batch size")] = None,
    seed: Annotated[Optional[int], typer.Option(help="random seed")] = None,
    config: Annotated[Optional[Path], typer.Option(help="flat TOML file of TrainConfig fields")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue from OUT's last checkpoint")] = False,
    size: Annotated[Optional[str], typer.Option(help="model size: tiny or small")] = None,
    threads: Annotated[Optional[int], typer.Option(help="torch threads per process (default 1)")] = None,
    cache_dir: Annotated[Optional[Path], typer.Option(help="feature cache root (default BACKBONE/cache)")] = None,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="no progress bar")] = False,
) -> None:
    """Train the VLA with flow matching (and RS-CL); writes metrics.jsonl, checkpoints, loss_curve.png.

    With --resume the run's saved config is used (only --steps may change it)."""
    from rsclviz.model.config import TrainConfig
    from rsclviz.train.trainer import train

    flags = {"rscl": rscl, "steps": steps, "batch_size": batch_size, "seed": seed, "size": size,
             "threads": threads}
    flags = {k: v for k, v in flags.items() if v is not None}
    if config is not None:
        cfg = TrainConfig.from_toml(config, **flags)
    else:
        cfg = TrainConfig.for_size(flags.pop("size", "small"), **flags)
    summary = train(data, backbone, out, cfg, resume=resume, cache_dir=cache_dir,
                    progress=not no_progress, resume_steps=steps)
    summary.pop("vla", None)
    if summary.get("world", 1) == 1 or _is_main():
        typer.echo(json.dumps(summary, indent=2))
        typer.echo(f"wrote {out}")


def _is_main() -> bool:
    import os
    return os.environ.get("RANK", "0") == "0"
