"""The composed VLA: frozen backbone tokens -> adapter f_phi -> (h, w); projector g_psi(w) = z;
DiT action decoder D_theta(h, state, noisy chunk, timestep) trained with flow matching.

    vla = VLA(cfg, d_cond=backbone.d, state_min=..., state_max=..., action_min=..., action_max=...)
    out = vla.embed(tokens)              # {"h": [B, N, d], "w": [B, d], "z": [B, 128]}
    loss = vla.flow_loss(h, state, actions, noise, s, mask)
    actions = vla.predict(tokens, state, generator)   # raw units [B, H, A], 4 Euler steps

States and actions enter the model min-max normalised to [-1, 1] (`state_norm`, `action_norm`,
whose statistics are saved in the state dict); `predict` returns un-normalised actions.
With a `readout` (`TrainConfig.perceived_objects`) the decoder's state token also reads the
backbone's own object estimates relative to the TCP (`rsclviz.model.readout`), normalised by
`object_norm`: `decoder_state(tokens, state)` is what the DiT sees; callers pass the raw
proprioceptive state as always (and, with `perceived_own_task`, which coordinates belong to each
sample's task: `owners`).
The frozen backbone is not a submodule: its tokens come from `Backbone.encode` or the feature
cache (`rsclviz.train.cache`), so `vla.state_dict()` holds exactly the trained parts.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn as nn

from rsclviz.errors import RsclvizError
from rsclviz.model.adapter import Adapter
from rsclviz.model.config import TrainConfig
from rsclviz.model.dit import ActionDecoder
from rsclviz.model.flow import euler_sample, fm_loss, interpolate, time_bucket
from rsclviz.model.normalize import MinMax
from rsclviz.model.projector import Projector
from rsclviz.model.readout import ObjectReadout
from rsclviz.model.wrist import WristReadout


class VLA(nn.Module):
    def __init__(self, cfg: TrainConfig, d_cond: int, state_min: Any, state_max: Any,
                 action_min: Any, action_max: Any, readout: ObjectReadout | None = None,
                 object_min: Any = None, object_max: Any = None):
        """`readout` with `object_min` / `object_max` [O]: the range of its outputs over the
        training frames (perceived_objects)."""
        super().__init__()
        self.cfg = cfg
        self.state_norm = MinMax(torch.as_tensor(state_min), torch.as_tensor(state_max))
        self.action_norm = MinMax(torch.as_tensor(action_min), torch.as_tensor(action_max))
        self.state_dim, self.action_dim = self.state_norm.dim, self.action_norm.dim
        self.d_cond = d_cond
        self.readout = readout
        self.object_norm = (MinMax(torch.as_tensor(object_min), torch.as_tensor(object_max))
                            if readout is not None else None)
        self.adapter = Adapter(d_cond, cfg.adapter_layers, cfg.adapter_heads, cfg.adapter_mlp_ratio)
        self.projector = Projector(d_cond, cfg.projector_hidden, cfg.projection_dim)
        extra = readout.dim if readout is not None else 0
        self.dit = ActionDecoder(cfg, d_cond, self.state_dim + extra, self.action_dim)

    def decoder_state(self, tokens: torch.Tensor, state: torch.Tensor,
                      truth: torch.Tensor | None = None, owners: torch.Tensor | None = None) -> torch.Tensor:
        """Raw states [B, S] (and the tokens [B, N, d] a readout reads) -> the normalised state
        the decoder reads [B, S (+ O)]. `owners` bool [B, O]: the coordinates of each sample's own
        task objects. With `truth` [B, O] (objects - TCP, as the readout's), the readout's
        estimates are replaced by `truth` where `owners` is True (training with
        perceived_training = "truth"); with `cfg.perceived_own_task` the coordinates where it is
        False are held at 0 (the middle of their normalised range), and `owners` is required."""
        state_n = self.state_norm(state)
        if self.readout is None:
            return state_n
        if owners is None and truth is not None:
            raise RsclvizError("decoder_state: truth needs owners (which coordinates it replaces)")
        if owners is None and self.cfg.perceived_own_task:
            raise RsclvizError("perceived_own_task: the decoder reads only the objects of each sample's task "
                               "and needs to know it (owners; Policy.predict(..., instructions=...))")
        obj = self.readout(tokens, state)
        if truth is not None:
            obj = torch.where(owners, truth, obj)
        obj_n = self.object_norm(obj)
        if self.cfg.perceived_own_task:
            obj_n = torch.where(owners, obj_n, torch.zeros_like(obj_n))
        return torch.cat([state_n, obj_n], dim=1)

    # -- representations ------------------------------------------------------------------------
    def embed(self, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        """{"h": adapter output [B, N, d], "w": summary token [B, d], "z": projector [B, p]}."""
        h, w = self.adapter(tokens)
        return {"h": h, "w": w, "z": self.projector(w)}

    # -- action prediction --------------------------------------------------------------------
    def velocity(self, h: torch.Tensor, state_n: torch.Tensor, x_s: torch.Tensor,
                 bucket: torch.Tensor) -> torch.Tensor:
        return self.dit(h, state_n, x_s, bucket)

    def flow_loss(self, h: torch.Tensor, state_n: torch.Tensor, actions_n: torch.Tensor,
                  noise: torch.Tensor, s: torch.Tensor, mask: torch.Tensor | None = None,
                  denom: torch.Tensor | float | None = None) -> torch.Tensor:
        """L_FM on normalised states [B, S] and chunks [B, H, A] with times s [B]."""
        x_s, target = interpolate(actions_n, noise, s)
        pred = self.velocity(h, state_n, x_s, time_bucket(s, self.cfg.num_timestep_buckets))
        return fm_loss(pred, target, mask if self.cfg.mask_padded_actions else None, denom)

    @torch.no_grad()
    def predict(self, tokens: torch.Tensor, state: torch.Tensor,
                generator: torch.Generator | None = None, normalized: bool = False,
                noise: torch.Tensor | None = None, owners: torch.Tensor | None = None) -> torch.Tensor:
        """Action chunk [B, H, A] (raw units unless `normalized`) from tokens and raw states [B, S],
        integrated from `noise` [B, H, A] (default: standard normal from `generator`); `owners`
        bool [B, O] as in `decoder_state` (required with `cfg.perceived_own_task`)."""
        h, _ = self.adapter(tokens)
        state_n = self.decoder_state(tokens, state, owners=owners)
        if noise is None:
            noise = torch.randn(tokens.shape[0], self.cfg.horizon, self.action_dim, generator=generator)
        elif noise.shape != (tokens.shape[0], self.cfg.horizon, self.action_dim):
            raise RsclvizError(f"noise of shape {tuple(noise.shape)}, expected "
                               f"{(tokens.shape[0], self.cfg.horizon, self.action_dim)}")
        a = euler_sample(lambda x, b: self.velocity(h, state_n, x, b), noise,
                         self.cfg.num_inference_steps, self.cfg.num_timestep_buckets)
        return a if normalized else self.action_norm.inverse(a)

    # -- bookkeeping ----------------------------------------------------------------------------
    def param_counts(self) -> dict[str, int]:
        n = lambda m: sum(p.numel() for p in m.parameters() if p.requires_grad)  # noqa: E731
        # (a readout holds buffers only: frozen, not counted)
        return {"adapter": n(self.adapter), "projector": n(self.projector), "dit": n(self.dit),
                "total": n(self)}

    def meta(self) -> dict[str, Any]:
        """Constructor arguments other than the config (saved in config.json)."""
        m: dict[str, Any] = {"d_cond": self.d_cond, "state_dim": self.state_dim, "action_dim": self.action_dim}
        if self.readout is not None:
            ro = self.readout
            m["readout"] = {"n_tokens": ro.n_tokens, "image_slice": list(ro.image_slice), "dim": ro.dim}
            if ro.wrist is not None:
                m["readout"]["wrist"] = {"slice": list(ro.wrist.wrist_slice), "objects": ro.wrist.n_objects}
        return m

    @classmethod
    def from_meta(cls, cfg: TrainConfig, meta: dict[str, Any]) -> "VLA":
        z_s, z_a = torch.zeros(meta["state_dim"]), torch.zeros(meta["action_dim"])
        ro, z_o = None, None
        if meta.get("readout") is not None:   # shapes only: the head's tensors come with the weights
            r = meta["readout"]
            wr = r.get("wrist")
            wrist = (WristReadout(int(r["n_tokens"]), tuple(wr["slice"]), meta["d_cond"], int(wr["objects"]))
                     if wr is not None else None)
            ro = ObjectReadout(int(r["n_tokens"]), tuple(r["image_slice"]), meta["d_cond"], int(r["dim"]), wrist)
            z_o = torch.zeros(ro.dim)
        return cls(cfg, meta["d_cond"], z_s, z_s, z_a, z_a, ro, z_o, z_o)   # statistics come with the weights
