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
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from rsclviz.errors import RsclvizError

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
    try:
        return load_file(str(path))
    except Exception as e:  # noqa: BLE001 - safetensors raises several types for bad files
        raise RsclvizError(f"{path}: not a readable safetensors file ({str(e).splitlines()[0]})") from None


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RsclvizError(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        raise RsclvizError(f"{path}: invalid JSON ({e})") from None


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
    from rsclviz.io import atomic_path, write_json

    ck_root = run / "checkpoints"
    ck_root.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:08d}"
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=ck_root))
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
    ptr = run / "checkpoints" / "latest.json"
    if not ptr.is_file():
        return None
    d = run / "checkpoints" / _read_json(ptr)["dir"]
    if not d.is_dir():
        raise RsclvizError(f"{ptr}: points to a missing checkpoint {d.name}")
    return d


def load_training_state(ck: Path, vla, opt) -> dict:
    """Restore weights and optimizer from a checkpoint directory; returns trainer_state.json."""
    _load_into(vla, _load_tensors(ck / MODEL), ck / MODEL)
    optimizer_from_tensors(opt, _load_tensors(ck / OPTIM), _read_json(ck / OPTIM_META))
    return _read_json(ck / TRAINER)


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

    @torch.no_grad()
    def embed_dataset(self, ds, cache_root: str | os.PathLike | None = None, stride: int = 1,
                      batch: int = 256) -> dict[str, Any]:
        """Embeddings of every `stride`-th frame of each episode of an opened dataset, through the
        feature cache (built under `cache_root` if needed; default RUN/backbone/cache or the
        backbone's own directory). Returns numpy arrays: "h_mean" [M, d] (adapter output h
        averaged over its N tokens), "w" [M, d] (summary token), "z" [M, p] (projector), "state"
        [M, S] (raw), "episode" [M], "frame" [M]."""
        import numpy as np

        from rsclviz.train.cache import FeatureCache
        from rsclviz.train.data import TrainData

        root = Path(cache_root) if cache_root is not None else Path(self.info.get("_backbone_dir", ".")) / "cache"
        cache = FeatureCache.open_or_build(ds, self.backbone, root)
        data = TrainData.from_cache(ds, cache, self.config.horizon)
        rows = np.flatnonzero(data.frame % stride == 0)
        out: dict[str, list] = {"h_mean": [], "w": [], "z": []}
        for s in range(0, len(rows), batch):
            e = self.vla.embed(data.tokens_fn(rows[s:s + batch]))
            out["h_mean"].append(e["h"].mean(dim=1).numpy())
            out["w"].append(e["w"].numpy())
            out["z"].append(e["z"].numpy())
        res: dict[str, Any] = {k: np.concatenate(v) for k, v in out.items()}
        res.update(state=data.states[rows], episode=data.episode[rows], frame=data.frame[rows],
                   cache=cache.status)
        return res


def load_policy(path: str | os.PathLike, backbone: str | os.PathLike | None = None) -> Policy:
    """Load RUN (its top-level model.safetensors) or a RUN/checkpoints/step-N directory.

    The backbone is RUN/backbone when present, else the path recorded in config.json (or
    `backbone` when given). Nothing is unpickled: a .pt/.pkl path is refused."""
    from rsclviz.model.backbone import load_backbone
    from rsclviz.model.config import TrainConfig
    from rsclviz.model.vla import VLA

    p = Path(path)
    refuse_pickle(p)
    if p.is_file():
        p = p.parent
    if not (p / CONFIG).is_file():
        raise RsclvizError(f"{p}: not a training run or checkpoint (no {CONFIG})")
    info = _read_json(p / CONFIG)
    if info.get("format") != FORMAT or "config" not in info or "model" not in info:
        raise RsclvizError(f"{p / CONFIG}: not an rsclviz training config")
    cfg = TrainConfig.from_dict(info["config"], where=str(p / CONFIG))
    vla = VLA.from_meta(cfg, info["model"])
    _load_into(vla, _load_tensors(p / MODEL), p / MODEL)
    vla.eval()
    if backbone is None:
        run = p if (p / "checkpoints").is_dir() or (p / "backbone").is_dir() else p.parent.parent
        local = run / "backbone"
        backbone = local if local.is_dir() else info["backbone"]["path"]
    bb = load_backbone(backbone, cameras=info["backbone"].get("cameras"))
    info["_backbone_dir"] = os.fspath(backbone)
    if bb.fingerprint != info["backbone"]["fingerprint"]:
        raise RsclvizError(f"{backbone}: backbone weights differ from the ones this run was trained with")
    return Policy(vla, bb, cfg, info)
