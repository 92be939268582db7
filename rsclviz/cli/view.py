"""CLI: `rsclviz view` (embedding bundles -> an interactive Rerun recording)."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from rsclviz.cli.app import app
from rsclviz.errors import RsclvizError


@app.command("view")
def view(
    inputs: Annotated[list[Path], typer.Argument(
        help="embedding bundle(s) (.npz); several are shown side by side", metavar="INPUT...")],
    data: Annotated[Optional[Path], typer.Option(
        help="the bundles' LeRobot dataset, for the camera frames (omit: no camera panels)")] = None,
    save: Annotated[Optional[Path], typer.Option(help="write the recording to this .rrd file")] = None,
    serve: Annotated[bool, typer.Option(
        "--serve", help="serve it (gRPC + web viewer) and print the URL to open")] = False,
    spawn: Annotated[bool, typer.Option(
        "--spawn", help="open the native Rerun viewer (needs a display)")] = False,
    projection: Annotated[str, typer.Option(help="pca, umap or tsne (3-D, cached)")] = "pca",
    n_phases: Annotated[int, typer.Option("--phases", help="task phases for the phase colouring")] = 32,
    report: Annotated[Optional[Path], typer.Option(
        help="report.json of `rsclviz analyze`: metrics in the info panel")] = None,
    cameras: Annotated[Optional[str], typer.Option(
        help="comma-separated subset of the dataset's cameras (default: all)")] = None,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality of the camera frames")] = 75,
    window: Annotated[int, typer.Option(help="samples each side of the cursor in the state plot")] = 100,
    seed: Annotated[int, typer.Option(help="seed of UMAP / t-SNE")] = 0,
    grpc_port: Annotated[int, typer.Option(help="--serve/--spawn: gRPC port")] = 9876,
    web_port: Annotated[int, typer.Option(help="--serve: web viewer port")] = 9090,
    bind: Annotated[Optional[str], typer.Option(
        help="--serve: address to listen on (default 127.0.0.1; 0.0.0.0 = every interface)")] = None,
) -> None:
    """Show embedding bundles in Rerun: 3-D embedding clouds coloured by task phase / scene
    family / episode, trajectories, camera frames, states and metrics on one time cursor."""
    modes = [m for m, on in (("--save", save is not None), ("--serve", serve), ("--spawn", spawn)) if on]
    if len(modes) != 1:
        raise RsclvizError("view: choose exactly one of --save FILE.rrd, --serve or --spawn"
                           + (f" (got {' and '.join(modes)})" if modes else ""))
    if bind is not None and not serve:
        raise RsclvizError("--bind: only with --serve")
    if serve:  # ports and address before any work
        from rsclviz.viz.serve import check_serve

        try:
            bind = check_serve(grpc_port, web_port, "127.0.0.1" if bind is None else bind)
        except RsclvizError as e:
            names, _, rest = str(e).partition(": ")  # the parameters it names -> their flags
            flags = {"grpc_port": "--grpc-port", "web_port": "--web-port", "bind": "--bind"}
            raise RsclvizError(re.sub(r"\w+", lambda m: flags.get(m[0], m[0]), names)
                               + ": " + rest) from None
    if save is not None and save.suffix != ".rrd":
        raise RsclvizError(f"{save}: the recording file must end in .rrd")
    if save is not None:
        from rsclviz.io import check_output_file

        check_output_file(save)   # before the projections, not after
    from rsclviz.viz.projection import METHODS

    if projection not in METHODS:
        raise RsclvizError(f"--projection: unknown {projection!r}; expected one of {', '.join(METHODS)}")
    from rsclviz.viz import require_rerun

    require_rerun("rsclviz view")
    if spawn:
        from rsclviz.viz.viewer import has_display

        if not has_display():
            raise RsclvizError("--spawn needs a display (DISPLAY/WAYLAND_DISPLAY are not set); "
                               "use --save FILE.rrd or --serve instead")
        from rsclviz.viz.serve import check_port

        try:
            check_port(grpc_port)  # before any work
        except RsclvizError as e:
            raise RsclvizError("--grpc-port" + str(e)[len("port"):]) from None

    from rsclviz.bundle import Bundle
    from rsclviz.progress import make_progress
    from rsclviz.viz import viewer

    bundles = [Bundle.load(p) for p in inputs]
    ds = None
    if data is not None:
        from rsclviz.datasets.reader import open_dataset

        ds = open_dataset(data)
    rep = viewer.load_report(report) if report is not None else None
    cams = [c.strip() for c in cameras.split(",") if c.strip()] if cameras else None
    if cams and ds is not None:
        for c in cams:
            ds.camera_key(c)  # one-line error for an unknown camera, before any work
    kwargs = dict(dataset=ds, report=rep, projection=projection, n_phases=n_phases, seed=seed,
                  cameras=cams, jpeg_quality=jpeg_quality, window=window)
    if sys.stderr.isatty():  # a status line while projecting / reading frames
        with make_progress(transient=True) as bar:
            task = bar.add_task("view", total=None, info="")
            vd = viewer.prepare(bundles, **kwargs,
                                status=lambda m: bar.update(task, description=m))
    else:
        vd = viewer.prepare(bundles, **kwargs)
    if save is not None:
        viewer.save_recording(vd, save)
        size = save.stat().st_size / 1e6
        typer.echo(f"wrote {save}: {vd.n_samples} samples, {len(vd.views)} bundle(s), "
                   f"{len(vd.cameras)} camera(s), {size:.1f} MB; open it with: rerun {save}")
    elif serve:
        viewer.serve_recording(vd, grpc_port=grpc_port, web_port=web_port, bind=bind, echo=typer.echo)
    else:
        viewer.spawn_recording(vd, port=grpc_port)
        typer.echo(f"sent {vd.n_samples} samples to the Rerun viewer")
