"""CLI: embedding bundles (`bundle from-arrays`, `bundle info`) and the measures (`analyze`)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from rsclviz.bundle import Bundle, parse_meta
from rsclviz.cli.app import app, bundle_app
from rsclviz.errors import RsclvizError
from rsclviz.io import read_npy


def _load_npy(path: Path, what: str) -> np.ndarray:
    return read_npy(path, hint=f" (--{what})")  # an .npz is refused from its first bytes


def _frames_from_order(episode: np.ndarray) -> np.ndarray:
    """0..T-1 within each episode, in order of appearance."""
    frame = np.zeros(len(episode), dtype=np.int64)
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        frame[rows] = np.arange(len(rows))
    return frame


@bundle_app.command("from-arrays")
def bundle_from_arrays(
    embeddings: Annotated[Path, typer.Option(help="embeddings .npy, float [N, d]")],
    states: Annotated[Path, typer.Option(help="proprioceptive states .npy, float [N, s]")],
    episode: Annotated[Path, typer.Option(help="episode ids .npy, int [N]")],
    out: Annotated[Path, typer.Option(help="output bundle (.npz)")],
    frame: Annotated[Optional[Path], typer.Option(help="frame indices .npy, int [N] (default: order within episode)")] = None,
    scene: Annotated[Optional[Path], typer.Option(help="scene family labels .npy, int or str [N]")] = None,
    task: Annotated[Optional[Path], typer.Option(help="task strings .npy, str [N]")] = None,
    group: Annotated[Optional[Path], typer.Option(help="phase-alignment groups .npy, int [N] (default: by task)")] = None,
    meta: Annotated[Optional[str], typer.Option(help="JSON object (or @file.json) stored as provenance")] = None,
    name: Annotated[Optional[str], typer.Option(help="display name in reports")] = None,
) -> None:
    """Assemble a validated embedding bundle from .npy arrays."""
    ep = _load_npy(episode, "episode")
    arrays = dict(embeddings=_load_npy(embeddings, "embeddings"), states=_load_npy(states, "states"),
                  episode=ep,
                  frame=_load_npy(frame, "frame") if frame else _frames_from_order(ep))
    for key, path in (("scene", scene), ("task", task), ("group", group)):
        if path is not None:
            arrays[key] = _load_npy(path, key)
    meta_obj = parse_meta(meta)
    meta_obj.setdefault("source", "arrays")
    if name:
        meta_obj["name"] = name
    b = Bundle(**arrays, meta=meta_obj, source=str(out))
    b.save(out)
    typer.echo(f"wrote {out}: N={b.n}, d={b.embeddings.shape[1]}, s={b.states.shape[1]}, "
               f"episodes={b.n_episodes}")


@bundle_app.command("info")
def bundle_info(path: Annotated[Path, typer.Argument(help="bundle (.npz)")]) -> None:
    """Validate a bundle and print its shape, labels and provenance."""
    b = Bundle.load(path)
    typer.echo(f"{path}: N={b.n} samples, {b.n_episodes} episodes")
    typer.echo(f"  embeddings [{b.n}, {b.embeddings.shape[1]}] float32, states [{b.n}, {b.states.shape[1]}] float32")
    lengths = np.unique(b.episode, return_counts=True)[1]
    typer.echo(f"  samples per episode: min {lengths.min()}, median {int(np.median(lengths))}, max {lengths.max()}")
    if b.scene is not None:
        typer.echo(f"  scenes: {sorted(map(str, np.unique(b.scene)))}")
    if b.task is not None:
        typer.echo(f"  tasks: {sorted(map(str, np.unique(b.task)))}")
    typer.echo(f"  phase groups: {len(np.unique(b.groups))}")
    typer.echo(f"  meta: {json.dumps(b.meta, sort_keys=True)}")


@app.command("analyze")
def analyze(
    inputs: Annotated[list[Path], typer.Argument(help="embedding bundles (.npz) and/or checkpoints (run dirs)")],
    out: Annotated[Path, typer.Option(help="output directory (report.json, report.md, figures)")],
    data: Annotated[Optional[Path], typer.Option(help="dataset to extract checkpoints (and the state reference) on")] = None,
    references: Annotated[Optional[str], typer.Option(help="reference rows: backbone,proprio (default: those available) or none")] = None,
    stride: Annotated[int, typer.Option(help="extraction stride for checkpoint inputs and references")] = 16,
    k_cknna: Annotated[int, typer.Option("--k-cknna", help="neighbours for CKNNA")] = 10,
    k_knn: Annotated[int, typer.Option("--k-knn", help="neighbours for KNN accuracy")] = 5,
    n_phases: Annotated[int, typer.Option("--phases", help="task-phase classes")] = 32,
    knn_metric: Annotated[str, typer.Option(help="KNN distance: euclidean or cosine")] = "euclidean",
    n_boot: Annotated[int, typer.Option(help="bootstrap resamples for intervals")] = 1000,
    n_perm: Annotated[int, typer.Option(help="permutations for the CKNNA null")] = 200,
    seed: Annotated[int, typer.Option(help="seed for bootstrap, permutations and projections")] = 0,
    figures: Annotated[bool, typer.Option(help="write figures (PNG + PDF) next to the report")] = True,
    projections: Annotated[str, typer.Option(help="trajectory figures: comma list of tsne, umap, pca, or none")] = "tsne,umap",
    figure_task: Annotated[Optional[str], typer.Option(help="task (or group id) drawn in trajectory figures; default: the door task, else the first group")] = None,
    layer: Annotated[Optional[str], typer.Option(help="checkpoint layer: rsclviz adapter/backbone/summary/projector; LeRobot a module name (default per policy type)")] = None,
    layout: Annotated[Optional[str], typer.Option(help="LeRobot --layer output layout: batch-first or sequence-first")] = None,
    row_names: Annotated[Optional[list[str]], typer.Option("--name", help="row name of each input, in order: repeat once per input (default: the bundle's name or the run directory's)")] = None,
) -> None:
    """Compute CKNNA, task-phase and scene KNN accuracy for each input; write a report and figures.

    Inputs are bundles or checkpoints: rsclviz runs (extracted on --data at the adapter output)
    or LeRobot policies (at their conditioning layer); with --data the ground-truth state, and
    for rsclviz checkpoints the pre-trained backbone, are added as reference rows. Nothing is
    written to --out unless the whole report (and its figures) could be made."""
    from rsclviz.progress import make_progress
    from rsclviz.report import Protocol, build_report, check_measurable, render_markdown, write_report

    protocol = Protocol(k_cknna=k_cknna, k_knn=k_knn, n_phases=n_phases, knn_metric=knn_metric,
                        n_boot=n_boot, n_perm=n_perm, seed=seed)   # validates every value
    methods = tuple(m.strip() for m in projections.split(",") if m.strip() and m.strip() != "none")
    bad = [m for m in methods if m not in ("tsne", "umap", "pca")]
    if bad:
        raise RsclvizError(f"--projections: unknown method(s) {bad}; choose from tsne, umap, pca, none")
    from rsclviz.io import check_output_dir, check_output_file

    check_output_dir(out)     # before any work: a bad --out never costs the computation
    for name in ("report.json", "report.md"):
        check_output_file(out / name)
    if figures:
        from rsclviz.viz.figures import require_figure_dependencies

        require_figure_dependencies(methods)  # a missing library fails before any work
    refs = None if references is None else tuple(
        r.strip() for r in references.split(",") if r.strip() and r.strip() != "none")
    bundles = analysis_inputs(inputs, data=data, references=refs, stride=stride, progress=True,
                              layer=layer, layout=layout, names=row_names)   # checks names before any work
    for b in bundles:
        check_measurable(b, protocol)
        if figures and methods:
            from rsclviz.viz.figures import task_rows

            task_rows(b, figure_task)  # a bad --figure-task fails before any output
    stages_per = 4  # task phases (DTW; once per distinct states), CKNNA, phase KNN, scene KNN
    with make_progress() as progress:
        task = progress.add_task("analyze", total=stages_per * len(bundles), info="")

        def status(msg: str) -> None:
            progress.update(task, info=msg)
            progress.advance(task)

        from rsclviz.report import bundle_phases

        # once: the report and the figures share them
        phases = bundle_phases(bundles, protocol.n_phases, status=status)
        report = build_report(bundles, protocol, status=status, phases=phases)
        progress.update(task, completed=stages_per * len(bundles), info="done")
    from rsclviz.io import staged_outputs

    # report and figures are made in a staging directory and moved into --out only when all
    # of them exist: a failure leaves --out as it was
    with staged_outputs(out) as stage:
        write_report(stage, report)
        paths = []
        if figures:
            from rsclviz.viz.figures import report_figures

            paths = report_figures(bundles, report, stage, methods=methods, task=figure_task,
                                   seed=seed, phases=phases)
    typer.echo(render_markdown(report))
    typer.echo(f"wrote {out / 'report.json'} and {out / 'report.md'}")
    if paths:
        typer.echo(f"wrote {len(paths)} figure files in {out}: "
                   + ", ".join(sorted({p.stem for p in paths})))


def check_names(names: list[str] | None, inputs: list) -> list[str] | None:
    """The `--name` values, checked: one non-empty, distinct name per input (None: none given)."""
    if not names:
        return None
    if len(names) != len(inputs):
        raise RsclvizError(f"--name given {len(names)} time(s) for {len(inputs)} input(s): give one per input, in order")
    clean = [str(n).strip() for n in names]
    if any(not n for n in clean):
        raise RsclvizError("--name: a row name is empty")
    dup = sorted({n for n in clean if clean.count(n) > 1})
    if dup:
        raise RsclvizError(f"--name: {dup} given more than once; rows must be told apart")
    return clean


def analysis_inputs(inputs: list, data=None, references: tuple[str, ...] | None = None,
                    stride: int = 16, progress: bool = False, layer: str | None = None,
                    layout: str | None = None, names: list[str] | None = None) -> list[Bundle]:
    """The bundles to analyze, in the paper's row order: the pre-trained backbone reference,
    then each input (a bundle .npz, or a checkpoint extracted on `data` at its conditioning
    layer: rsclviz's adapter output, a LeRobot policy's per-type default, or `layer`), then the
    ground-truth state reference. `names` (one per input, `check_names`) replaces the inputs'
    display names (meta["name"]); the reference rows keep theirs.

    references None = automatic: "backbone" when an rsclviz checkpoint is among the inputs (its
    frozen pre-trained backbone; LeRobot policies fine-tune theirs, so they have none) and
    "proprio" when `data` is given; an explicit tuple must be satisfiable (else RsclvizError).
    """
    from rsclviz.checkpoints import checkpoint_kind
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.extract import checkpoint_bundle, extract_checkpoint, reference_bundle
    from rsclviz.validate import check_int

    check_int("stride", stride, 1)   # also when only bundles come (then it is unused)
    names = check_names(names, inputs)
    kinds = {}
    for p in inputs:
        if not Path(p).exists():
            raise RsclvizError(f"{p}: no such file or directory")
        kinds[p] = checkpoint_kind(p)  # unsupported directories and pickles fail here
    ckpts = [p for p in inputs if kinds[p] is not None]
    native = [p for p in ckpts if kinds[p] == "rsclviz"]
    if ckpts and data is None:
        raise RsclvizError(f"{ckpts[0]}: a checkpoint input needs --data (the dataset to extract on)")
    auto = references is None
    refs = (("backbone",) if native else ()) + (("proprio",) if data is not None else ()) if auto \
        else tuple(references)
    unknown = [r for r in refs if r not in ("backbone", "proprio")]
    if unknown:
        raise RsclvizError(f"--references: unknown {unknown}; choose from backbone, proprio, none")
    if "backbone" in refs and not native:
        raise RsclvizError("--references backbone needs an rsclviz checkpoint input (its frozen "
                           "pre-trained backbone; a LeRobot policy trains its own)")
    if "proprio" in refs and data is None:
        raise RsclvizError("--references proprio needs --data")
    if any(kinds[p] == "lerobot" for p in ckpts):
        from rsclviz.lerobot_policy import require_lerobot

        for p in ckpts:
            if kinds[p] == "lerobot":
                require_lerobot(p)  # a missing lerobot fails before any work
    ds = open_dataset(data) if data is not None else None
    out: list[Bundle] = []
    if "backbone" in refs:
        b = checkpoint_bundle(native[0], ds, layer="backbone", stride=stride, progress=progress)
        out.append(dataclasses.replace(b, meta={**b.meta, "name": "pre-trained backbone"}))
    for i, p in enumerate(inputs):
        if kinds[p] is None:
            b = Bundle.load(p)
        else:
            rs_layer = layer if kinds[p] == "lerobot" else (layer or "adapter")
            b = extract_checkpoint(p, ds, layer=rs_layer, layout=layout if kinds[p] == "lerobot" else None,
                                   stride=stride, progress=progress)
        out.append(dataclasses.replace(b, meta={**b.meta, "name": names[i]}) if names else b)
    if "proprio" in refs:
        out.append(reference_bundle(ds, "proprio", stride=stride, progress=progress))
    return out
