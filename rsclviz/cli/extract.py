"""CLI: `rsclviz extract` (a trained checkpoint's embeddings on a dataset -> bundle)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from rsclviz.cli.app import app
from rsclviz.errors import RsclvizError


def parse_episodes(text: str | None) -> list[int] | None:
    """'0,3,5-8' -> [0, 3, 5, 6, 7, 8]."""
    if not text:
        return None
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part.strip()[1:]:
                a, b = part.split("-", 1)
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise RsclvizError(f"--episodes: cannot parse {text!r} (use e.g. 0,3,5-8)") from None
    return out


@app.command("extract")
def extract(
    checkpoint: Annotated[Path, typer.Argument(help="rsclviz run/checkpoint dir or LeRobot policy checkpoint")],
    data: Annotated[Path, typer.Option(help="LeRobot dataset")],
    out: Annotated[Path, typer.Option(help="output bundle (.npz)")],
    layer: Annotated[Optional[str], typer.Option(help="rsclviz: adapter (h, default), backbone, summary (w), projector (z); LeRobot: a module name (MODULE:ARG for an input), default per policy type")] = None,
    layout: Annotated[Optional[str], typer.Option(help="LeRobot --layer output layout: batch-first or sequence-first (default: the policy type's)")] = None,
    pool: Annotated[str, typer.Option(help="token pooling: mean, summary (w, rsclviz adapter), flatten")] = "mean",
    stride: Annotated[int, typer.Option(help="every stride-th frame (16 = the paper's window)")] = 16,
    episodes: Annotated[Optional[str], typer.Option(help="episode indices, e.g. 0,3,5-8 (default: all)")] = None,
    batch_size: Annotated[Optional[int], typer.Option(help="frames per forward pass (default 64 rsclviz, 32 LeRobot)")] = None,
) -> None:
    """Extract a checkpoint's conditioning embeddings on a dataset into an embedding bundle."""
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.checkpoints import checkpoint_kind
    from rsclviz.extract import extract_checkpoint
    from rsclviz.io import check_output_file

    check_output_file(out)
    if batch_size is not None:
        from rsclviz.extract import MAX_BATCH
        from rsclviz.validate import check_int

        check_int("batch_size", batch_size, 1, MAX_BATCH)
    kind = checkpoint_kind(checkpoint)
    if kind is None:
        raise RsclvizError(f"{checkpoint}: not a checkpoint directory (a bundle file needs no extraction)")
    if kind == "lerobot":
        from rsclviz.lerobot_policy import require_lerobot

        require_lerobot(checkpoint)
    ds = open_dataset(data)
    eps = parse_episodes(episodes)
    if eps is not None:
        unknown = sorted(set(eps) - set(ds.episode_indices))
        if unknown:
            raise RsclvizError(f"--episodes: {unknown[:5]} not in {data}")
    b = extract_checkpoint(checkpoint, ds, layer=layer, layout=layout, pool=pool, stride=stride,
                           episodes=eps, batch_size=batch_size, progress=True)
    b.save(out)
    typer.echo(f"wrote {out}: N={b.n}, d={b.embeddings.shape[1]}, episodes={b.n_episodes}, "
               f"layer={b.meta.get('layer')}, pool={pool}")
