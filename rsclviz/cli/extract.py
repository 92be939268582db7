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
    checkpoint: Annotated[Path, typer.Argument(help="training run or checkpoint directory")],
    data: Annotated[Path, typer.Option(help="LeRobot dataset")],
    out: Annotated[Path, typer.Option(help="output bundle (.npz)")],
    layer: Annotated[str, typer.Option(help="adapter (h, default), backbone, summary (w), projector (z)")] = "adapter",
    pool: Annotated[str, typer.Option(help="token pooling: mean, summary (w), flatten")] = "mean",
    stride: Annotated[int, typer.Option(help="every stride-th frame (16 = the paper's window)")] = 16,
    episodes: Annotated[Optional[str], typer.Option(help="episode indices, e.g. 0,3,5-8 (default: all)")] = None,
    batch_size: Annotated[int, typer.Option(help="frames per forward pass")] = 64,
) -> None:
    """Extract a checkpoint's conditioning embeddings on a dataset into an embedding bundle."""
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.extract import checkpoint_bundle

    ds = open_dataset(data)
    eps = parse_episodes(episodes)
    if eps is not None:
        unknown = sorted(set(eps) - set(ds.episode_indices))
        if unknown:
            raise RsclvizError(f"--episodes: {unknown[:5]} not in {data}")
    b = checkpoint_bundle(checkpoint, ds, layer=layer, pool=pool, stride=stride, episodes=eps,
                          batch_size=batch_size, progress=True)
    b.save(out)
    typer.echo(f"wrote {out}: N={b.n}, d={b.embeddings.shape[1]}, episodes={b.n_episodes}, "
               f"layer={layer}, pool={pool}")
