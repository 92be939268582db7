"""GR00T-style `meta/modality.json`: named slices of the state/action vectors and camera keys.

Layout (GR00T N1.5):
    {"state":  {"eef_pos": {"start": 0, "end": 3, "original_key": "observation.state"}, ...},
     "action": {"eef_delta_pos": {"start": 0, "end": 3, "original_key": "action"}, ...},
     "video":  {"front": {"original_key": "observation.images.front"}, ...},
     "annotation": {"human.task_description": {"original_key": "task_index"}}}
`original_key` defaults to "observation.state" for state and "action" for action entries.
"""

from __future__ import annotations

import re
from typing import Any

from rsclviz.datasets.episode import IMAGE_PREFIX
from rsclviz.errors import RsclvizError

DEFAULT_KEYS = {"state": "observation.state", "action": "action"}
_INDEX_SUFFIX = re.compile(r"^(.+?)[._]?(\d+)$")  # joint_0, joint1, rot6d.3
_AXIS_SUFFIX = re.compile(r"^(.+)[._]([xyzw])$")  # pos_x, quat.w


def _group_of(key: str) -> str | None:
    if key == "action" or key.startswith("action."):
        return "action"
    if key.startswith("observation.") and not key.startswith(IMAGE_PREFIX):
        return "state"
    return None


def _base_name(key: str) -> str:
    """"observation.state" -> "state", "action.joints" -> "joints", "action" -> "action"."""
    return key.split(".", 1)[1] if "." in key else key


def _prefix(name: str) -> str:
    """Name of the group an element belongs to: "ee_pos_x" -> "ee_pos", "gripper" -> "gripper"."""
    for pattern in (_INDEX_SUFFIX, _AXIS_SUFFIX):
        m = pattern.match(name)
        if m:
            return m.group(1)
    return name


def _segments(names: list[str]) -> list[tuple[str, int, int]]:
    """Consecutive element names with one prefix -> (prefix, start, end) slices."""
    segs: list[tuple[str, int, int]] = []
    for i, name in enumerate(names):
        p = _prefix(str(name))
        if segs and segs[-1][0] == p and segs[-1][2] == i:
            segs[-1] = (p, segs[-1][1], i + 1)
        else:
            segs.append((p, i, i + 1))
    return segs


def default_modality(widths: dict[str, int], feature_names: dict[str, list[str]] | None,
                     cameras: list[str]) -> dict[str, Any]:
    """Derive modality.json from the numeric features' widths, their element names and cameras.

    `observation.*` features go to "state", `action` / `action.*` to "action". A feature with
    element names is split into runs of names sharing a prefix (ee_pos_x, ee_pos_y, ee_pos_z ->
    "ee_pos" [0:3]); one without names is a single entry named after the key.
    """
    feature_names = feature_names or {}
    out: dict[str, Any] = {"state": {}, "action": {}}
    for key, width in widths.items():
        group = _group_of(key)
        if group is None:
            continue
        names = feature_names.get(key)
        segs = _segments(names) if names else [(_base_name(key), 0, int(width))]
        for name, start, end in segs:
            entry_name = name
            if entry_name in out[group]:  # e.g. "gripper" in both observation.state and .joints
                entry_name = f"{_base_name(key)}_{name}"
            n = 2
            while entry_name in out[group]:
                entry_name = f"{_base_name(key)}_{name}_{n}"
                n += 1
            out[group][entry_name] = {"start": start, "end": end, "original_key": key}
    out["video"] = {cam: {"original_key": IMAGE_PREFIX + cam} for cam in cameras}
    out["annotation"] = {"human.task_description": {"original_key": "task_index"}}
    return out


def check_modality(modality: Any, widths: dict[str, int], where: str) -> None:
    """Raise `RsclvizError` unless every state/action slice names a numeric feature and fits it."""
    if not isinstance(modality, dict):
        raise RsclvizError(f"{where}: modality must be a JSON object, got {type(modality).__name__}")
    for group in ("state", "action"):
        entries = modality.get(group, {})
        if not isinstance(entries, dict):
            raise RsclvizError(f"{where}: modality[{group!r}] must be an object")
        for name in entries:
            key, start, end = resolve_slice(modality, group, name, where)
            if key not in widths:
                raise RsclvizError(f"{where}: {group}.{name} refers to {key!r}, which is not a "
                                   f"numeric feature (have {sorted(widths)})")
            if not 0 <= start < end <= widths[key]:
                raise RsclvizError(f"{where}: {group}.{name} slice [{start}:{end}] does not fit "
                                   f"{key!r} of width {widths[key]}")


def resolve_slice(modality: dict[str, Any], group: str, name: str, where: str) -> tuple[str, int, int]:
    """(feature key, start, end) of the entry `group`.`name`."""
    entries = modality.get(group)
    if not isinstance(entries, dict) or name not in entries:
        have = sorted(entries) if isinstance(entries, dict) else []
        raise RsclvizError(f"{where}: no {group!r} entry {name!r} (have {have})")
    entry = entries[name]
    try:
        start, end = int(entry["start"]), int(entry["end"])
    except (TypeError, KeyError, ValueError):
        raise RsclvizError(f"{where}: {group}.{name} needs integer 'start' and 'end'") from None
    key = entry.get("original_key") or DEFAULT_KEYS.get(group, group)
    return str(key), start, end
