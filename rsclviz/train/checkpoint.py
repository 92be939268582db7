"""Checkpoints: safetensors + JSON only; loading never unpickles.

Run directory (`rsclviz train --out RUN`):
    RUN/model.safetensors, RUN/config.json     the latest weights of the VLA (adapter, projector,
                                               DiT, normaliser statistics) and how to rebuild it
    RUN/backbone/                              copy of the frozen native backbone used
    RUN/checkpoints/step-00000050/             model.safetensors, config.json,
                                               optimizer.safetensors, optimizer.json, trainer_state.json
    RUN/checkpoints/latest.json                {"step": 50, "dir": "step-00000050"}

Each checkpoint directory is written under a temporary name and renamed when complete; latest.json
and the top-level files are replaced atomically afterwards, so a SIGKILL at any moment leaves the
previous complete checkpoint usable.

Loading a run for inference is `rsclviz.policy.load_policy`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch

from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_dir, atomic_path, load_tensors, one_line, read_json, save_tensors, write_json
from rsclviz.model.config import TrainConfig

FORMAT = 1
MODEL, CONFIG, OPTIM, OPTIM_META, TRAINER = ("model.safetensors", "config.json", "optimizer.safetensors",
                                             "optimizer.json", "trainer_state.json")


def read_config(path: Path) -> tuple[dict, Any]:
    """A run's or checkpoint's config.json -> (the JSON object, its validated TrainConfig).

    Every part the loaders use is checked: "format", "config" (a TrainConfig), "model"
    (state_dim, action_dim, d_cond: positive integers) and "backbone" (path, fingerprint)."""
    info = read_json(path, dict)
    if info.get("format") != FORMAT or "config" not in info or "model" not in info:
        raise RsclvizError(f"{path}: not an rsclviz training config")
    if not isinstance(info["config"], dict):
        raise RsclvizError(f"{path}: 'config' must be an object of TrainConfig fields")
    model = info["model"]
    for key in ("state_dim", "action_dim", "d_cond"):
        v = model.get(key) if isinstance(model, dict) else None
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= 1 << 20:
            raise RsclvizError(f"{path}: 'model' needs {key!r} as a positive integer, got {v!r}")
    bb = info.get("backbone")
    if not isinstance(bb, dict) or not isinstance(bb.get("path"), str) \
            or not isinstance(bb.get("fingerprint"), str):
        raise RsclvizError(f"{path}: needs 'backbone' with the backbone's 'path' and 'fingerprint'")
    cams = bb.get("cameras")
    if cams is not None and not (isinstance(cams, list) and all(isinstance(c, str) for c in cams)):
        raise RsclvizError(f"{path}: 'backbone' 'cameras' must be a list of camera names")
    try:
        cfg = TrainConfig.from_dict(info["config"], where=str(path))
    except (TypeError, ValueError, ZeroDivisionError, OverflowError) as e:
        if isinstance(e, RsclvizError) and str(path) in str(e):
            raise
        raise RsclvizError(f"{path}: invalid 'config' ({one_line(e)})") from None
    return info, cfg


# -- optimizer state <-> safetensors ---------------------------------------------------------------

def optimizer_to_tensors(opt: torch.optim.Optimizer, names: list[list[str]]) -> tuple[dict, dict]:
    """AdamW state by parameter name -> (tensors, json meta). `names`: param names per group."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    groups = []
    for g, gnames in zip(sd["param_groups"], names):
        groups.append({k: v for k, v in g.items() if k != "params"} | {"names": gnames})
        for idx, name in zip(g["params"], gnames):
            for key, val in sd["state"].get(idx, {}).items():
                t = val if torch.is_tensor(val) else torch.tensor(val)
                tensors[f"{name}::{key}"] = t.reshape(-1) if t.dim() == 0 else t
    return tensors, {"param_groups": groups}


def optimizer_from_tensors(opt: torch.optim.Optimizer, tensors: dict, meta: dict) -> None:
    sd = opt.state_dict()
    state: dict[int, dict[str, torch.Tensor]] = {}
    if len(meta["param_groups"]) != len(sd["param_groups"]):
        raise RsclvizError("optimizer state does not match the model (parameter groups differ)")
    groups = []
    for g, saved in zip(sd["param_groups"], meta["param_groups"]):
        if len(saved["names"]) != len(g["params"]):
            raise RsclvizError("optimizer state does not match the model (parameters differ)")
        for idx, name in zip(g["params"], saved["names"]):
            entry = {}
            for key in ("step", "exp_avg", "exp_avg_sq"):
                t = tensors.get(f"{name}::{key}")
                if t is not None:
                    entry[key] = t.reshape(()) if key == "step" else t
            if entry:
                state[idx] = entry
        groups.append({k: v for k, v in saved.items() if k != "names"} | {"params": g["params"]})
    opt.load_state_dict({"state": state, "param_groups": groups})


# -- save / load ------------------------------------------------------------------------------

def save_checkpoint(run: Path, step: int, vla, opt, param_names: list[list[str]],
                    config_json: dict, trainer_state: dict, keep: int = 2) -> Path:
    """Write RUN/checkpoints/step-N atomically, then latest.json and RUN/model.safetensors + config.json."""
    ck_root = run / "checkpoints"
    name = f"step-{step:08d}"
    with atomic_dir(ck_root / name) as tmp:
        save_tensors(vla.state_dict(), tmp / MODEL)
        (tmp / CONFIG).write_text(json.dumps(config_json, indent=2) + "\n")
        tens, meta = optimizer_to_tensors(opt, param_names)
        save_tensors(tens, tmp / OPTIM)
        (tmp / OPTIM_META).write_text(json.dumps(meta, indent=2) + "\n")
        (tmp / TRAINER).write_text(json.dumps(trainer_state | {"step": step}, indent=2) + "\n")
    final = ck_root / name
    write_json(ck_root / "latest.json", {"step": step, "dir": name})
    with atomic_path(run / MODEL, suffix=".safetensors") as t:
        shutil.copyfile(final / MODEL, t)
    write_json(run / CONFIG, config_json)
    olds = sorted(p for p in ck_root.glob("step-*") if p.is_dir() and p.name != name)
    for p in olds[: max(0, len(olds) - (keep - 1))]:
        shutil.rmtree(p, ignore_errors=True)
    return final


def latest_checkpoint(run: Path) -> Path | None:
    """RUN/checkpoints/<dir> named by latest.json (None without latest.json); the name must be
    a checkpoint directory inside RUN/checkpoints (no path separators, no "..")."""
    ptr = run / "checkpoints" / "latest.json"
    if not ptr.is_file():
        return None
    latest = read_json(ptr, dict)
    name = latest.get("dir")
    if not isinstance(name, str) or not name or name in (".", "..") or "/" in name \
            or "\\" in name or "\0" in name:
        raise RsclvizError(f"{ptr}: needs 'dir', the name of a checkpoint directory in "
                           f"{ptr.parent}, got {name!r}")
    d = run / "checkpoints" / name
    if not d.is_dir() or d.is_symlink():
        raise RsclvizError(f"{ptr}: points to a missing checkpoint {name}")
    return d


def read_metrics(path: Path) -> list[dict]:
    """A run's metrics.jsonl: one JSON object with an integer "step" per line."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise RsclvizError(f"{path}: cannot read ({getattr(e, 'strerror', None) or one_line(e)})") from None
    rows = []
    for n, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            row = None
        if not isinstance(row, dict) or isinstance(row.get("step"), bool) or not isinstance(row.get("step"), int):
            raise RsclvizError(f"{path}: line {n} is not a JSON object with an integer 'step'")
        rows.append(row)
    return rows


def load_training_state(ck: Path, vla, opt) -> dict:
    """Restore weights and optimizer from a checkpoint directory; returns trainer_state.json."""
    load_weights(vla, ck / MODEL)
    meta = read_json(ck / OPTIM_META, dict)
    try:
        optimizer_from_tensors(opt, load_tensors(ck / OPTIM), meta)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as e:
        if isinstance(e, RsclvizError):
            raise RsclvizError(f"{ck / OPTIM_META}: {e}") from None
        raise RsclvizError(f"{ck / OPTIM_META}: does not describe this optimizer ({one_line(e)})") from None
    state = read_json(ck / TRAINER, dict)
    step = state.get("step")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise RsclvizError(f"{ck / TRAINER}: 'step' must be a non-negative integer, got {step!r}")
    return state


def load_weights(vla, path: Path) -> None:
    """Load a model.safetensors into `vla` (strict: every tensor, matching shapes)."""
    state = load_tensors(path)
    try:
        vla.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise RsclvizError(f"{path}: weights do not match the model ({str(e).splitlines()[0]})") from None


def __getattr__(name: str):
    # Policy and load_policy moved to rsclviz.policy; the old import path keeps working. Lazy:
    # rsclviz.policy imports this module.
    if name in ("Policy", "load_policy"):
        from rsclviz import policy

        return getattr(policy, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
