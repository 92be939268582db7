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

    policy = load_policy("runs/rscl")          # VLA + frozen backbone + config, eval mode
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from rsclviz.errors import RsclvizError
from rsclviz.io import one_line

PICKLE_SUFFIXES = (".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".bin", ".joblib")
FORMAT = 1
MODEL, CONFIG, OPTIM, OPTIM_META, TRAINER = ("model.safetensors", "config.json", "optimizer.safetensors",
                                             "optimizer.json", "trainer_state.json")


def refuse_pickle(path: str | os.PathLike) -> None:
    """Raise RsclvizError for pickle-based files (or directories holding only such weights)."""
    p = Path(path)
    if p.suffix.lower() in PICKLE_SUFFIXES:
        raise RsclvizError(f"{p}: refusing to load a pickle-based file ({p.suffix}); rsclviz only "
                           "loads safetensors + JSON (convert it with safetensors.torch.save_file)")
    if p.is_dir():
        files = [q for q in p.iterdir() if q.is_file()]
        if any(q.suffix.lower() in PICKLE_SUFFIXES for q in files) and \
                not any(q.suffix == ".safetensors" for q in files):
            bad = next(q for q in files if q.suffix.lower() in PICKLE_SUFFIXES)
            raise RsclvizError(f"{bad}: refusing to load a pickle-based file ({bad.suffix}); "
                               "rsclviz only loads safetensors + JSON")


def _save_tensors(tensors: dict[str, torch.Tensor], path: Path) -> None:
    from safetensors.torch import save_file
    save_file({k: v.detach().contiguous().clone() for k, v in tensors.items()}, str(path))


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file
    refuse_pickle(path)
    if not path.is_file():
        raise RsclvizError(f"{path}: missing")
    check_safetensors(path)
    try:
        return load_file(str(path))
    except Exception as e:  # noqa: BLE001 - safetensors raises several types for bad files
        raise RsclvizError(f"{path}: not a readable safetensors file ({one_line(e)})") from None


def check_safetensors(path: Path) -> None:
    """Refuse a .safetensors file whose header is not what the format allows, before the
    library reads it: an 8-byte little-endian header size within the file and at most
    MAX_SAFETENSORS_HEADER, a JSON object header, and every tensor's byte range inside the file
    and consistent with its dtype and shape. Raises RsclvizError naming the file."""
    import struct

    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise RsclvizError(f"{path}: not a safetensors file ({size} bytes, shorter than its "
                                   "8-byte header size)")
            (n,) = struct.unpack("<Q", head)
            if n > MAX_SAFETENSORS_HEADER:
                raise RsclvizError(f"{path}: corrupt safetensors header: declares {n} header bytes, "
                                   f"more than the limit of {MAX_SAFETENSORS_HEADER}")
            if 8 + n > size:
                raise RsclvizError(f"{path}: truncated safetensors file: the header declares {n} "
                                   f"bytes but the file has {size - 8} after the size field")
            raw = f.read(n)
    except OSError as e:
        raise RsclvizError(f"{path}: cannot read ({e.strerror or one_line(e)})") from None
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise RsclvizError(f"{path}: corrupt safetensors header (not JSON: {one_line(e)})") from None
    if not isinstance(header, dict):
        raise RsclvizError(f"{path}: corrupt safetensors header (not a JSON object)")
    data = size - 8 - n
    for name, t in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (lo, hi) = t["dtype"], list(t["shape"]), t["data_offsets"]
            count = 1
            for d in shape:
                if isinstance(d, bool) or not isinstance(d, int) or d < 0:
                    raise ValueError
                count *= d
            lo, hi = int(lo), int(hi)
        except (TypeError, KeyError, ValueError):
            raise RsclvizError(f"{path}: corrupt safetensors header (tensor {name!r} has no valid "
                               "dtype, shape and data_offsets)") from None
        width = _ST_BYTES.get(dtype)
        if not 0 <= lo <= hi <= data or (width is not None and (hi - lo) != count * width):
            raise RsclvizError(f"{path}: truncated or corrupt: tensor {name!r} {dtype} {shape} "
                               f"declares bytes {lo}..{hi} of the {data} data bytes the file holds")


MAX_SAFETENSORS_HEADER = 100 << 20  # the safetensors library's own limit (100 MB)
_ST_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1,
             "U64": 8, "U32": 4, "U16": 2, "U8": 1, "BOOL": 1}


def _read_json(path: Path, expect: type | None = None) -> Any:
    """A JSON file (optionally of type `expect`); any problem is one RsclvizError naming it."""
    if not path.is_file():
        raise RsclvizError(f"{path}: missing" if not path.exists() else f"{path}: not a regular file")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise RsclvizError(f"{path}: cannot read ({e.strerror or one_line(e)})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RsclvizError(f"{path}: invalid JSON ({one_line(e)})") from None
    except RecursionError:
        raise RsclvizError(f"{path}: invalid JSON (nested too deeply)") from None
    if expect is not None and not isinstance(obj, expect):
        raise RsclvizError(f"{path}: expected a JSON {'object' if expect is dict else expect.__name__}, "
                           f"got {type(obj).__name__}")
    return obj


def read_config(path: Path) -> tuple[dict, Any]:
    """A run's or checkpoint's config.json -> (the JSON object, its validated TrainConfig).

    Every part the loaders use is checked: "format", "config" (a TrainConfig), "model"
    (state_dim, action_dim, d_cond: positive integers) and "backbone" (path, fingerprint)."""
    from rsclviz.model.config import TrainConfig

    info = _read_json(path, dict)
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
    from rsclviz.io import atomic_path, make_temp_dir, write_json

    ck_root = run / "checkpoints"
    ck_root.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:08d}"
    tmp = make_temp_dir(ck_root, name)
    try:
        _save_tensors(vla.state_dict(), tmp / MODEL)
        (tmp / CONFIG).write_text(json.dumps(config_json, indent=2) + "\n")
        tens, meta = optimizer_to_tensors(opt, param_names)
        _save_tensors(tens, tmp / OPTIM)
        (tmp / OPTIM_META).write_text(json.dumps(meta, indent=2) + "\n")
        (tmp / TRAINER).write_text(json.dumps(trainer_state | {"step": step}, indent=2) + "\n")
        final = ck_root / name
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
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
    latest = _read_json(ptr, dict)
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
    _load_into(vla, _load_tensors(ck / MODEL), ck / MODEL)
    meta = _read_json(ck / OPTIM_META, dict)
    try:
        optimizer_from_tensors(opt, _load_tensors(ck / OPTIM), meta)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as e:
        if isinstance(e, RsclvizError):
            raise RsclvizError(f"{ck / OPTIM_META}: {e}") from None
        raise RsclvizError(f"{ck / OPTIM_META}: does not describe this optimizer ({one_line(e)})") from None
    state = _read_json(ck / TRAINER, dict)
    step = state.get("step")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise RsclvizError(f"{ck / TRAINER}: 'step' must be a non-negative integer, got {step!r}")
    return state


def _load_into(vla, state: dict, where: Path) -> None:
    try:
        vla.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise RsclvizError(f"{where}: weights do not match the model ({str(e).splitlines()[0]})") from None


@dataclass
class Policy:
    """A trained VLA with its frozen backbone. See `rsclviz.model.vla.VLA` for the parts."""
    vla: Any
    backbone: Any
    config: Any
    info: dict

    @torch.no_grad()
    def encode(self, images, texts) -> torch.Tensor:
        """uint8 [B, V, H, W, 3] (views in backbone.cameras order), B instructions -> tokens [B, N, d]."""
        return self.backbone.encode(torch.as_tensor(images), list(texts)).tokens

    @torch.no_grad()
    def embed(self, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        """tokens [B, N, d] -> {"h": [B, N, d], "w": [B, d], "z": [B, p]}."""
        return self.vla.embed(tokens)

    @torch.no_grad()
    def predict(self, tokens: torch.Tensor, state: torch.Tensor, seed: int = 0,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        """Raw-unit action chunks [B, H, A] from tokens and raw states [B, S] (4 Euler steps),
        starting from `noise` [B, H, A] (default: drawn from `seed`)."""
        if noise is not None:
            return self.vla.predict(tokens, state, noise=noise)
        return self.vla.predict(tokens, state, torch.Generator().manual_seed(seed))


def load_policy(path: str | os.PathLike, backbone: str | os.PathLike | None = None) -> Policy:
    """Load RUN (its top-level model.safetensors) or a RUN/checkpoints/step-N directory.

    The backbone is RUN/backbone when present, else the path recorded in config.json (or
    `backbone` when given). Nothing is unpickled: a .pt/.pkl path is refused."""
    from rsclviz.model.backbone import load_backbone
    from rsclviz.model.vla import VLA

    p = Path(path)
    refuse_pickle(p)
    if p.is_file():
        if p.name not in (CONFIG, MODEL):
            raise RsclvizError(f"{p}: not a training run or checkpoint directory (a file)")
        p = p.parent
    if not (p / CONFIG).is_file():
        raise RsclvizError(f"{p}: not a training run or checkpoint (no {CONFIG})")
    info, cfg = read_config(p / CONFIG)
    try:
        vla = VLA.from_meta(cfg, info["model"])
    except (TypeError, ValueError, ZeroDivisionError, RuntimeError) as e:
        raise RsclvizError(f"{p / CONFIG}: cannot build the model it describes ({one_line(e)})") from None
    _load_into(vla, _load_tensors(p / MODEL), p / MODEL)
    vla.eval()
    if backbone is None:
        run = p if (p / "checkpoints").is_dir() or (p / "backbone").is_dir() else p.parent.parent
        local = run / "backbone"
        backbone = local if local.is_dir() else info["backbone"]["path"]
    bb = load_backbone(backbone, cameras=info["backbone"].get("cameras"))
    if bb.fingerprint != info["backbone"]["fingerprint"]:
        raise RsclvizError(f"{backbone}: backbone weights differ from the ones this run was trained with")
    return Policy(vla, bb, cfg, info)
