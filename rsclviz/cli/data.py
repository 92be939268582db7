"""CLI: dataset inspection (`rsclviz dataset info PATH`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from rsclviz.cli.app import dataset_app
from rsclviz.datasets.reader import open_dataset
from rsclviz.datasets.summary import format_summary, summarize


@dataset_app.command("info")
def dataset_info(
    path: Annotated[Path, typer.Argument(help="dataset directory (LeRobot v3.0, v2.1 or v2.0)")],
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON")] = False,
) -> None:
    """Version, episodes, frames, features, cameras, tasks, scene families and success rate."""
    summary = summarize(open_dataset(path))
    typer.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
