"""CLI: `rsclviz generate` (MuJoCo demonstrations -> LeRobot v3.0 dataset).

The simulator is imported only when the command runs, so other commands start fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from rsclviz.cli.app import app


@app.command("generate")
def generate_cmd(
    out: Annotated[Path, typer.Option("--out", help="output dataset directory, e.g. data/NAME")],
    preset: Annotated[Optional[str], typer.Option(
        help="quick (24 episodes, the demo) or paper (240 episodes, the analysis setting); "
             "default quick")] = None,
    tasks: Annotated[Optional[str], typer.Option(
        help="comma-separated tasks (default all): open_door,pick_place,reach")] = None,
    episodes: Annotated[Optional[int], typer.Option(
        help="total episodes, spread evenly over tasks and scene families (default: the preset's)")] = None,
    families: Annotated[Optional[str], typer.Option(
        help="comma-separated scene families by id or name (default all): 0 wide_tabletop, "
             "1 stove_front_right, 2 stove_front, 3 oven_front")] = None,
    image_size: Annotated[int, typer.Option(help="square image size in pixels for every camera")] = 96,
    workers: Annotated[int, typer.Option(help="worker processes (each renders with its own GL context)")] = 2,
    seed: Annotated[int, typer.Option(help="seed of the episode randomization and scene variants")] = 0,
    replay_from: Annotated[Optional[Path], typer.Option(
        help="re-render the stored trajectories of this rsclviz dataset in new scenes "
             "(same motions; --families/--seed/--image-size pick the scenes)")] = None,
    expert: Annotated[str, typer.Option(
        help="scripted (a plan drawn per episode: via points, min-jerk timings) or feedback "
             "(capped proportional steps toward phase goals: each action follows from what the "
             "robot observes)")] = "scripted",
    pushes: Annotated[float, typer.Option(
        help="feedback expert: probability per control step that the arm is pushed off the "
             "expert's path for 3-8 steps while it approaches an object; the recorded actions stay "
             "the expert's corrections (recovery data, DART; 0: none)")] = 0.0,
    overwrite: Annotated[bool, typer.Option(help="replace an existing dataset at --out")] = False,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> None:
    """Generate multi-view demonstrations with scripted or feedback experts in MuJoCo (resumable: rerun the
    same command after an interruption to finish it)."""
    from rsclviz.sim.generate import generate
    from rsclviz.sim.plan import make_args

    args = make_args(preset=preset, episodes=episodes, tasks=tasks, families=families,
                     image_size=image_size, seed=seed,
                     replay_from=str(replay_from) if replay_from is not None else None, expert=expert,
                     pushes=pushes)
    result = generate(out, args, workers=workers, progress=progress, overwrite=overwrite)
    rates = ", ".join(f"{t} {ok}/{n}" for t, (ok, n) in result.success.items())
    resumed = result.episodes - result.made
    typer.echo(f"wrote {result.out}: {result.episodes} episodes, {result.frames} frames in "
               f"{result.seconds:.1f} s" + (f" ({resumed} resumed)" if resumed else "")
               + f"; expert success: {rates}")
