"""Which kind of checkpoint a path is, and one clear error for the kinds rsclviz does not read.

Supported:
- "rsclviz": a run or checkpoint directory written by `rsclviz train` (config.json with the
  rsclviz training format, model.safetensors);
- "lerobot": a LeRobot policy (`save_pretrained` directory, a checkpoint step directory or a
  `lerobot-train` output directory with checkpoints/last/pretrained_model), see
  `rsclviz.lerobot_policy`.

Everything else that looks like a checkpoint (pickled weights, a bare .safetensors file, an
Isaac-GR00T or Hugging Face model directory, a LeRobot directory without its config) gets a
one-line RsclvizError that says which formats are supported and what to run instead.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from rsclviz.errors import RsclvizError
from rsclviz.io import refuse_pickle
from rsclviz.lerobot_policy import find_lerobot_checkpoint
from rsclviz.train.checkpoint import FORMAT

SUPPORTED = ("supported checkpoints: an rsclviz run or checkpoint directory, a LeRobot policy "
             "directory (config.json + model.safetensors + policy_preprocessor.json, or a "
             "lerobot-train output with checkpoints/last/pretrained_model)")
BUNDLE_HINT = ("for any other model, capture its conditioning embeddings with "
               "rsclviz.extract.capture (README: Extracting embeddings), save a bundle and analyze that")


def _read_config(path: Path) -> dict | None:
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


def checkpoint_kind(path: str | os.PathLike) -> str | None:
    """"rsclviz", "lerobot", or None for a path that is not a directory (a bundle file, say).

    A directory that is neither raises RsclvizError naming what it looks like and what to do."""

    p = Path(path)
    refuse_pickle(p)
    if p.is_file() and p.suffix == ".safetensors":
        raise RsclvizError(f"{p}: a bare weights file; pass the checkpoint directory that holds it "
                           f"with its config.json ({SUPPORTED})")
    if not p.is_dir():
        return None
    info = _read_config(p / "config.json") if (p / "config.json").is_file() else None
    if info is not None and info.get("format") == FORMAT and "config" in info and "model" in info:
        return "rsclviz"
    if find_lerobot_checkpoint(p) is not None:
        return "lerobot"
    raise RsclvizError(f"{p}: {_what_it_is(p, info)}; {SUPPORTED}; {BUNDLE_HINT}")


def _what_it_is(p: Path, info: dict | None) -> str:
    """A short description of an unsupported directory, for the error message."""
    text = json.dumps(info).lower() if info is not None else ""
    if info is not None and ("gr00t" in text or "eagle" in str(info.get("backbone_cfg", "")).lower()):
        return ("an Isaac-GR00T checkpoint, which needs Isaac-GR00T's own Gr00tPolicy "
                "(README: the GR00T N1.5 recipe)")
    if info is not None and ("model_type" in info or "architectures" in info):
        return f"a Hugging Face model ({info.get('model_type', 'unknown type')}), not a policy checkpoint"
    if info is not None:
        return "its config.json is neither an rsclviz training config nor a LeRobot policy config"
    if (p / "checkpoints").is_dir():
        return "a training output directory without a readable checkpoint (no checkpoints/last/pretrained_model)"
    return "not a checkpoint directory (no config.json)"
