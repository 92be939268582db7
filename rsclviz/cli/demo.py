"""CLI: `rsclviz demo` (generated data -> reference bundles -> report)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rsclviz.cli.app import app


@app.command("demo")
def demo(
    out: Annotated[Path, typer.Option(help="output directory (data/, bundles/, report.md, report.json)")],
    preset: Annotated[str, typer.Option(help="generator preset: quick or paper")] = "quick",
    workers: Annotated[int, typer.Option(help="generator worker processes")] = 2,
    stride: Annotated[int, typer.Option(help="take every stride-th frame of each episode")] = 4,
    seed: Annotated[int, typer.Option(help="generator and measurement seed")] = 0,
) -> None:
    """Generate MuJoCo demonstrations, build reference bundles, and write the measures' report."""
    from rsclviz.demo import run_demo
    from rsclviz.report import render_markdown

    report = run_demo(out, preset=preset, workers=workers, stride=stride, seed=seed)
    typer.echo(render_markdown(report))
    typer.echo(f"wrote {out / 'report.md'} and {out / 'report.json'}")
