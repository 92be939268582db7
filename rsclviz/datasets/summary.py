"""A JSON-able description of a dataset: what `rsclviz dataset info` prints."""

from __future__ import annotations

from collections import Counter
from typing import Any

from rsclviz.datasets.layout import STANDARD_FEATURES
from rsclviz.datasets.reader import Dataset


def summarize(ds: Dataset) -> dict[str, Any]:
    """Version, sizes, features, cameras, tasks and, when meta/rsclviz.json has per-episode
    "family" / "variant" / "success" entries, scene families and success rates."""
    feats = ds.features
    out: dict[str, Any] = {
        "path": str(ds.root),
        "version": ds.version,
        "robot_type": ds.info.get("robot_type"),
        "fps": ds.fps,
        "episodes": ds.num_episodes,
        "frames": ds.num_frames,
        "features": [{"key": k, "dtype": feats[k]["dtype"], "shape": list(feats[k]["shape"])}
                     for k in ds.feature_keys],
        "standard_columns": [k for k in STANDARD_FEATURES if k in feats],
        "cameras": [],
        "tasks": [],
    }
    for cam in ds.cameras:
        h, w = ds.camera_resolution(cam)
        key = ds.camera_key(cam)
        out["cameras"].append({"name": cam, "key": key, "height": h, "width": w,
                               "storage": feats[key]["dtype"]})
    per_task = Counter(t for i in ds.episode_indices for t in ds.episode_tasks(i)[:1])
    out["tasks"] = [{"task": t, "episodes": per_task.get(t, 0)} for t in ds.tasks]

    metas = [ds.episode_meta(i) for i in ds.episode_indices]
    if any("family" in m for m in metas):
        families: dict[str, dict[str, Any]] = {}
        for m in metas:
            fam = families.setdefault(str(m.get("family", "?")),
                                      {"episodes": 0, "variants": set(), "success": []})
            fam["episodes"] += 1
            if "variant" in m:
                fam["variants"].add(str(m["variant"]))
            if "success" in m:
                fam["success"].append(bool(m["success"]))
        out["families"] = [
            {"family": name, "episodes": f["episodes"], "variants": len(f["variants"]),
             "success_rate": _rate(f["success"])}
            for name, f in sorted(families.items())]
    successes = [bool(m["success"]) for m in metas if "success" in m]
    if successes:
        out["success"] = {"successes": sum(successes), "episodes": len(successes),
                          "rate": _rate(successes)}
    return out


def _rate(flags: list[bool]) -> float | None:
    return sum(flags) / len(flags) if flags else None


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def format_summary(s: dict[str, Any]) -> str:
    """The summary as aligned text lines."""
    seconds = s["frames"] / s["fps"] if s["fps"] else 0.0
    per_ep = s["frames"] / s["episodes"] if s["episodes"] else 0.0
    lines = [
        f"path       {s['path']}",
        f"version    {s['version']}" + (f"  (robot_type {s['robot_type']})" if s["robot_type"] else ""),
        f"episodes   {s['episodes']}",
        f"frames     {s['frames']}  ({per_ep:.1f} per episode, {s['fps']} fps, {seconds:.1f} s)",
        "features",
    ]
    width = max([len(f["key"]) for f in s["features"]] + [8])
    for f in s["features"]:
        lines.append(f"  {f['key']:<{width}}  {f['dtype']:<8} {f['shape']}")
    if s["standard_columns"]:
        lines.append(f"  (+ standard columns: {', '.join(s['standard_columns'])})")
    lines.append(f"cameras ({len(s['cameras'])})")
    for c in s["cameras"]:
        where = "bytes in parquet" if c["storage"] == "image" else "mp4"
        lines.append(f"  {c['name']:<{width}}  {c['height']}x{c['width']} (HxW)  {c['storage']}, "
                     f"{where}  [{c['key']}]")
    lines.append(f"tasks ({len(s['tasks'])})")
    for n, t in enumerate(s["tasks"]):
        lines.append(f"  {n:>3}  {t['task']}  ({_count(t['episodes'], 'episode')})")
    if "families" in s:
        lines.append(f"scene families ({len(s['families'])})")
        for f in s["families"]:
            rate = "" if f["success_rate"] is None else f"  success {100 * f['success_rate']:.1f}%"
            lines.append(f"  {f['family']:<8} {_count(f['episodes'], 'episode'):>13}  "
                         f"{_count(f['variants'], 'variant'):>12}{rate}")
    if "success" in s:
        sc = s["success"]
        lines.append(f"success    {sc['successes']}/{sc['episodes']} ({100 * sc['rate']:.1f}%)")
    return "\n".join(lines)
