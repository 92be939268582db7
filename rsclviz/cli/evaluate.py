"""CLI: `rsclviz evaluate` (closed-loop success rate of a checkpoint in the MuJoCo tasks)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from rsclviz.cli.app import app
from rsclviz.errors import RsclvizError


@app.command("evaluate")
def evaluate(
    checkpoint: Annotated[str, typer.Argument(help="training run / checkpoint directory, or 'zero' (the zero-action policy)")],
    task: Annotated[str, typer.Option(help="open_door, pick_place or reach")] = "pick_place",
    episodes: Annotated[int, typer.Option(help="evaluation episodes")] = 50,
    families: Annotated[Optional[str], typer.Option(help="scene families (ids or names), default all")] = None,
    held_out: Annotated[bool, typer.Option("--held-out-scenes/--no-held-out-scenes", help="scene variants never used for training data")] = False,
    seed: Annotated[int, typer.Option(help="seed of the evaluation initial states and of the flow noise")] = 0,
    workers: Annotated[int, typer.Option(help="rollout worker processes")] = 2,
    execute: Annotated[int, typer.Option(help="actions executed per predicted chunk of 16")] = 16,
    batch: Annotated[int, typer.Option(help="episodes stepped together per worker (batched policy calls)")] = 8,
    out: Annotated[Optional[Path], typer.Option(help="output directory for eval.json")] = None,
    record_rrd: Annotated[bool, typer.Option(help="also write OUT/rollouts.rrd (cameras, states, actions)")] = False,
    states_from: Annotated[Optional[Path], typer.Option(
        help="evaluate on the initial states and scenes of this generated dataset's episodes "
             "(e.g. the training data) instead of new ones")] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
) -> None:
    """Roll the policy out from the expert's randomized initial states and score it."""
    from rsclviz.evaluate import evaluate as run_eval
    from rsclviz.evaluate import write_eval
    from rsclviz.sim.plan import parse_list
    from rsclviz.sim.scenes import FAMILIES

    fams: tuple[int, ...] = tuple(range(len(FAMILIES)))
    if families:
        items = parse_list(families, "families")
        try:
            fams = tuple(int(f) if f.isdigit() else list(FAMILIES).index(f) for f in items)
        except ValueError:
            raise RsclvizError(f"--families: unknown family in {families!r} (ids 0-{len(FAMILIES) - 1} "
                               f"or {', '.join(FAMILIES)})") from None
        if any(not 0 <= f < len(FAMILIES) for f in fams):
            raise RsclvizError(f"--families: ids must be in 0..{len(FAMILIES) - 1}")
    if record_rrd and out is None:
        raise RsclvizError("--record-rrd needs --out (the recording is written to OUT/rollouts.rrd)")
    if out is not None:
        from rsclviz.io import check_output_dir, check_output_file

        check_output_dir(out)   # before the rollouts, not after
        check_output_file(Path(out) / "eval.json")
    res = run_eval(checkpoint, task, episodes=episodes, families=fams, held_out=held_out,
                   seed=seed, workers=workers, execute=execute,
                   record_rrd=None if not record_rrd else Path(out) / "rollouts.rrd", states_from=states_from, batch=batch,
                   progress=progress)
    lo, hi = res["ci95"]
    typer.echo(f"{task}: {res['successes']}/{res['episodes']} = {100 * res['success_rate']:.1f}% "
               f"(95% Wilson [{100 * lo:.1f}, {100 * hi:.1f}]), mean length {res['mean_length']:.0f} steps")
    for name, f in res["per_family"].items():
        typer.echo(f"  {name}: {f['successes']}/{f['episodes']}")
    if out is not None:
        typer.echo(f"wrote {write_eval(out, res)}")
