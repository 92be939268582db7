"""The few places where the rerun-sdk versions rsclviz supports (>= 0.24) differ.

rsclviz runs beside lerobot 0.4.x, which pins `rerun-sdk>=0.24,<0.27`, and on current releases
(tests pass on 0.24, 0.26 and 0.41). Everything else it uses (RecordingStream, send_columns /
TimeColumn, Scalars / SeriesLines, EncodedImage, AnnotationContext, the blueprint containers and
views) is called the same way across that range. On 0.24 .. 0.26 the layout loses two
touches: the 3-D views' initial eye and (before 0.26) the time panel's timeline. `serve_grpc` /
`serve_web_viewer` take no bind address anywhere in the range (both listen on 0.0.0.0), nor
does `spawn` (its viewer's gRPC server listens on 0.0.0.0), so `--serve` and `--spawn` run the
bundled CLI instead (`rsclviz.viz.serve`).
"""

from __future__ import annotations

import os
from typing import Any

import rerun as rr

RERUN_VERSION: tuple[int, int] = tuple(int(x) for x in rr.__version__.split(".")[:2])  # type: ignore[assignment]


def connect_grpc(rec: Any, uri: str) -> None:
    """Stream the RecordingStream `rec` to the gRPC server at `uri`.

    rerun-sdk 0.24 (`connect_grpc(flush_timeout_sec=2.0)`; gone by 0.26) may drop data that a
    flush cannot send within that time; there a flush waits as long as it takes.
    """
    import inspect

    if "flush_timeout_sec" in inspect.signature(rec.connect_grpc).parameters:
        rec.connect_grpc(uri, flush_timeout_sec=None)
    else:
        rec.connect_grpc(uri)


def time_panel(state: str, timeline: str) -> Any:
    """The time panel in `state`, showing `timeline`.

    rerun-sdk < 0.26 (`TimePanel(expanded, state)` only, no blueprint component for it) cannot
    pick the timeline: there the viewer opens on a timeline of its choice.
    """
    import rerun.blueprint as rrb

    if RERUN_VERSION < (0, 26):
        return rrb.TimePanel(state=state)
    return rrb.TimePanel(state=state, timeline=timeline)


def eye_controls(position: list[float], look_target: list[float], eye_up: list[float]) -> Any:
    """An orbital 3-D eye at `position` looking at `look_target`.

    rerun-sdk < 0.27 (`EyeControls3D(kind, speed)` only) cannot place the eye from the
    blueprint: there the view keeps the viewer's automatic framing of the scene.
    """
    import rerun.blueprint as rrb

    if RERUN_VERSION < (0, 27):
        return rrb.EyeControls3D(kind="Orbital")
    return rrb.EyeControls3D(kind="Orbital", position=position, look_target=look_target,
                             eye_up=eye_up)


def read_recording(path: str | os.PathLike) -> dict[tuple[str, bool], list[Any]]:
    """The data of an .rrd's recording as {(entity path, static): [pyarrow record batches]}, one
    column per timeline (named after it) and per component (`Archetype:field`, e.g.
    `Points3D:positions`), one row per logged row. Used to check saved recordings.

    Where `rerun.chunk` exists (0.41; not yet in 0.24 .. 0.27) this reads the file's chunks
    (`RrdReader`). Before, the same rows come from the dataframe API
    (`rerun.dataframe.load_recording`; gone by 0.41), one entity at a time: one batch per
    entity, and of rows logged at one time point of an entity only the last is kept.
    """
    try:
        import rerun.chunk as rc
    except ImportError:  # rerun-sdk <= 0.27 at least (0.24, 0.26, 0.27 checked)
        return _read_dataframe(path)
    out: dict[tuple[str, bool], list[Any]] = {}
    for ch in rc.RrdReader(path).stream().to_chunks():
        out.setdefault((ch.entity_path, ch.is_static), []).append(ch.to_record_batch())
    return out


def _read_dataframe(path: str | os.PathLike) -> dict[tuple[str, bool], list[Any]]:
    import pyarrow as pa
    import rerun.dataframe as rdf

    rec = rdf.load_recording(str(path))
    schema = rec.schema()
    timelines = [c.name for c in schema.index_columns()]
    groups: dict[tuple[str, bool], list[Any]] = {}
    for c in schema.component_columns():
        groups.setdefault((c.entity_path, c.is_static), []).append(c)
    out: dict[tuple[str, bool], list[Any]] = {}
    for (entity, static), cols in groups.items():
        names = [c.component for c in cols]
        if static:
            view = rec.view(index=timelines[0] if timelines else None, contents=entity)
            table = view.select_static(columns=cols).read_all()
            batch = (pa.RecordBatch.from_arrays([a.combine_chunks() for a in table.columns],
                                                names=names) if table.num_rows else None)
        else:
            batch = None
            for t in timelines:  # the first timeline on which the entity has rows
                table = rec.view(index=t, contents=entity).select(
                    columns=[rdf.IndexColumnSelector(x) for x in timelines] + cols).read_all()
                if table.num_rows:
                    batch = pa.RecordBatch.from_arrays(
                        [a.combine_chunks() for a in table.columns], names=timelines + names)
                    break
        if batch is not None:
            out[(entity, static)] = [batch]
    return out
