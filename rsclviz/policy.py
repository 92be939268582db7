"""The inference API of a trained rsclviz run: `load_policy` -> `Policy`, the VLA with its frozen
backbone and config, in eval mode (the files are `rsclviz.train.checkpoint`'s).

    policy = load_policy("runs/rscl")                 # or a runs/rscl/checkpoints/step-N directory
    tokens = policy.encode(images, instructions)      # frozen backbone: uint8 views -> tokens
    e = policy.embed(tokens)                          # {"h": adapter output, "w": summary, "z": projector}
    actions = policy.predict(tokens, state, seed=0)   # raw-unit action chunks
    # (a perceived_own_task model also needs instructions=, the texts the tokens were encoded with)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from rsclviz.errors import RsclvizError
from rsclviz.io import one_line, refuse_pickle
from rsclviz.model.backbone import load_backbone
from rsclviz.model.config import TrainConfig
from rsclviz.model.vla import VLA
from rsclviz.train.checkpoint import CONFIG, MODEL, load_weights, read_config


@dataclass
class Policy:
    """A trained VLA with its frozen backbone. See `rsclviz.model.vla.VLA` for the parts."""
    vla: VLA
    backbone: Any          # rsclviz.model.backbone.Backbone or .hf_backbone.HFBackbone
    config: TrainConfig
    info: dict             # the run's config.json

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
                noise: torch.Tensor | None = None, instructions=None) -> torch.Tensor:
        """Raw-unit action chunks [B, H, A] from tokens and raw states [B, S] (4 Euler steps),
        starting from `noise` [B, H, A] (default: drawn from `seed`). `instructions` (B texts,
        those the tokens were encoded with) are needed by a `perceived_own_task` model: the decoder
        reads the objects of the task each names."""
        owners = None
        if self.config.perceived_own_task:
            if instructions is None:
                raise RsclvizError("this model reads only the objects of the instruction's task "
                                   "(perceived_own_task): pass predict(..., instructions=...)")
            if len(instructions) != tokens.shape[0]:
                raise RsclvizError(f"{len(instructions)} instructions for {tokens.shape[0]} samples")
            from rsclviz.sim.annotated import instruction_owners   # lazy: rsclviz.sim loads mujoco
            owners = torch.from_numpy(instruction_owners(list(instructions)))
        gen = None if noise is not None else torch.Generator().manual_seed(seed)
        return self.vla.predict(tokens, state, gen, noise=noise, owners=owners)


def load_policy(path: str | os.PathLike, backbone: str | os.PathLike | None = None) -> Policy:
    """Load RUN (its top-level model.safetensors) or a RUN/checkpoints/step-N directory.

    The backbone is RUN/backbone when present, else the path recorded in config.json (or
    `backbone` when given). Nothing is unpickled: a .pt/.pkl path is refused."""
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
    except (KeyError, TypeError, ValueError, ZeroDivisionError, RuntimeError) as e:
        raise RsclvizError(f"{p / CONFIG}: cannot build the model it describes ({one_line(e)})") from None
    load_weights(vla, p / MODEL)
    vla.eval()
    if cfg.oracle_objects:   # the state it reads: 10 proprioceptive dims + the oracle's objects
        from rsclviz.sim.annotated import LABEL_DIM
        if vla.state_dim != 10 + LABEL_DIM:
            raise RsclvizError(f"{p / CONFIG}: oracle_objects with a {vla.state_dim}-d state "
                               f"(expected {10 + LABEL_DIM}: 10 proprioceptive + {LABEL_DIM} object dims)")
    if cfg.perceived_objects != (vla.readout is not None):   # config and weights must agree
        raise RsclvizError(f"{p / CONFIG}: perceived_objects is {cfg.perceived_objects} but the model "
                           f"{'has no' if vla.readout is None else 'has an'} object readout")
    has_wrist = vla.readout is not None and vla.readout.wrist is not None
    if cfg.perceived_wrist != has_wrist:
        raise RsclvizError(f"{p / CONFIG}: perceived_wrist is {cfg.perceived_wrist} but the model "
                           f"{'has a' if has_wrist else 'has no'} wrist readout")
    if backbone is None:
        run = p if (p / "checkpoints").is_dir() or (p / "backbone").is_dir() else p.parent.parent
        local = run / "backbone"
        backbone = local if local.is_dir() else info["backbone"]["path"]
    bb = load_backbone(backbone, cameras=info["backbone"].get("cameras"))
    if bb.fingerprint != info["backbone"]["fingerprint"]:
        raise RsclvizError(f"{backbone}: backbone weights differ from the ones this run was trained with")
    ro = vla.readout
    if ro is not None and (ro.n_tokens != bb.num_tokens(len(bb.cameras)) or ro.image_slice[0] != bb.layout(len(bb.cameras))[0][1]):
        raise RsclvizError(f"{p / CONFIG}: the object readout expects {ro.n_tokens} tokens with the image tokens "
                           f"from {ro.image_slice[0]}, not {backbone}'s layout")
    return Policy(vla, bb, cfg, info)
