"""One flat configuration for the compact GR00T-N1.5-style VLA and its RS-CL trainer.

    cfg = TrainConfig.for_size("small")               # the default (~7M trainable parameters)
    cfg = TrainConfig.from_toml("cfg.toml", size="tiny")  # preset, then the file's keys on top
    cfg.replace(rscl=False, steps=100)

Every field has one meaning; `to_json` is saved next to every output the config produced.
Sizes: "small" (d_model 256, the default) and "tiny" (for tests, a few thousand parameters
per block). Model fields describe the trainable part (adapter, projector, DiT); the frozen
backbone has its own `BackboneConfig` (in `rsclviz.model.backbone`), saved with its weights.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass, fields
from typing import Any

from rsclviz.errors import RsclvizError
from rsclviz.io import one_line
from rsclviz.validate import MAX_SEED, MAX_THREADS, check_bool, check_choice, check_int, check_number

SIZES = ("tiny", "small")
SOFT_TARGETS = ("state", "none", "next_action", "next_action_seq")
AUGMENTATIONS = ("view", "token", "feature", "span", "none")
LAMBDA_SCHEDULES = ("cosine", "constant")
ACTION_NORMS = ("min_max", "mean_std")
PERCEIVED_TRAINING = ("head", "truth")


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    """A TOML file as a dict (RsclvizError, one line, if unreadable or invalid)."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise RsclvizError(f"{path}: cannot read config ({e.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise RsclvizError(f"{path}: invalid TOML ({one_line(e)})") from None


@dataclass
class TrainConfig:
    # -- model: adapter f_phi (GR00T vlln + vl_self_attention) -------------------------------
    size: str = "small"
    adapter_layers: int = 2           # pre-LN bidirectional self-attention blocks (2-4)
    adapter_heads: int = 4
    adapter_mlp_ratio: int = 2        # small MLPs keep the second (augmented) adapter pass cheap
    # -- projector g_psi ---------------------------------------------------------------------
    projector_hidden: int = 2048
    projection_dim: int = 128
    # -- action decoder D_theta (DiT) --------------------------------------------------------
    d_model: int = 256
    dit_layers: int = 6               # alternating cross-attention (even) / self-attention (odd)
    dit_heads: int = 4
    mlp_ratio: int = 4
    n_future_tokens: int = 8
    horizon: int = 16                 # action chunk length H
    state_hidden: int = 256           # state encoder MLP hidden width
    # -- flow matching (GR00T N1.5) ----------------------------------------------------------
    num_timestep_buckets: int = 1000
    noise_beta_alpha: float = 1.5
    noise_beta_beta: float = 1.0
    noise_s: float = 0.999
    num_inference_steps: int = 4
    mask_padded_actions: bool = True  # padded steps after the episode end do not count in L_FM
    action_norm: str = "min_max"      # min_max (GR00T: [min, max] -> [-1, 1]) | mean_std (z-score)
    oracle_objects: bool = False      # a diagnostic, not a policy: the state the decoder reads gets
    #                                   the task objects' true positions (relative to the TCP,
    #                                   annotated.oracle_objects) appended, so success measures the
    #                                   decoder given perfect perception; needs a generated dataset
    #                                   and rscl = false
    oracle_noise: float = 0.0         # with oracle_objects: std (m) of Gaussian noise added to each
    #                                   present object coordinate of every training sample (fresh
    #                                   per step), to measure how precise perception must be
    perceived_objects: bool = False   # the state the decoder reads gets the frozen backbone's own
    #                                   estimates of the task objects (its grounding head,
    #                                   rsclviz.model.readout) relative to the TCP appended: the
    #                                   oracle's coding, from the frames alone; needs a grounding
    #                                   backbone with its head
    perceived_training: str = "head"  # what that input holds in training: "head" (the head's
    #                                   estimates, as at evaluation) | "truth" (each training
    #                                   frame's own task objects at their true positions, from the
    #                                   generator's metadata; the head's estimates for the other
    #                                   tasks' objects). Evaluation always reads the head. Measured
    #                                   (oracle with noise, issue 11): a decoder trained on noisy
    #                                   positions relies on them less, costing more than the same
    #                                   noise at the decision only
    perceived_own_task: bool = False  # with perceived_objects: the decoder reads only the
    #                                   coordinates of the objects of the task each sample's
    #                                   instruction names (its episode's task in training), the
    #                                   others held at 0, mid-range; the head's estimates of
    #                                   objects absent from the scene are made up frame by frame
    #                                   (it is trained on present ones only; measured in
    #                                   analyses/results/perceived_objects_paper.md). Prediction
    #                                   needs the instructions (`Policy.predict(..., instructions=)`)
    perceived_wrist: bool = False     # with perceived_objects: each object's estimate moves to the
    #                                   wrist view's where the wrist camera sees it within ~6 cm of
    #                                   the TCP (rsclviz.model.wrist: its supervised keypoint, a
    #                                   depth read-out, the camera's mount and the TCP's rotation);
    #                                   needs a backbone pre-trained with --locate and a wrist
    #                                   camera (its wrist_head.safetensors)
    # -- RS-CL -------------------------------------------------------------------------------
    rscl: bool = True
    tau: float = 0.2
    beta: float = 1.0
    rscl_reduction: str = "mean"      # mean over anchors i (default) | sum over i as the paper's
    #                                   equation is written (B times stronger relative to L_FM)
    soft_target: str = "state"        # state | none | next_action | next_action_seq
    dtw_gamma: float = 10.0           # soft-DTW smoothing for soft_target = next_action_seq
    augmentation: str = "view"        # view | token | feature | span | none
    cutoff_ratio: float = 0.25        # fraction of tokens / features for token, feature, span
    lambda_init: float = 1.0
    lambda_schedule: str = "cosine"   # cosine (lambda_init -> 0) | constant
    # -- optimisation ------------------------------------------------------------------------
    # lr 1e-3 / 400 steps (measured, issue 11; quick, 3 seeds): final L_FM 0.164 +- 0.008 against
    # 0.279 with GR00T's fine-tuning rate 1e-4 / 200 steps, which under-fits this from-scratch
    # model (~0.35-0.75 s per step of "small" on 2 cores, quiet to loaded)
    steps: int = 400
    batch_size: int = 64              # global batch (split over ranks in distributed runs)
    lr: float = 1e-3
    adam_beta1: float = 0.95
    adam_beta2: float = 0.999
    weight_decay: float = 1e-5
    warmup_ratio: float = 0.05
    seed: int = 0
    threads: int = 1                  # torch threads per process (see README: 1 is faster and
    #                                   steadier than 2 when other processes share the 2 cores)
    # -- bookkeeping -------------------------------------------------------------------------
    log_every: int = 1
    ckpt_every: int = 100
    keep_checkpoints: int = 2

    # ------------------------------------------------------------------------------------------
    @classmethod
    def for_size(cls, size: str = "small", **overrides: Any) -> "TrainConfig":
        """The preset of `size` with `overrides` applied."""
        if size not in SIZES:
            raise RsclvizError(f"unknown model size {size!r}; expected one of {SIZES}")
        base: dict[str, Any] = {"size": size}
        if size == "tiny":
            base.update(adapter_layers=2, adapter_heads=2, projector_hidden=64, projection_dim=16,
                        d_model=32, dit_layers=2, dit_heads=2, mlp_ratio=2, n_future_tokens=2,
                        state_hidden=32, batch_size=16, steps=20, ckpt_every=10, lr=1e-4)
        base.update(overrides)
        return cls(**base).validate()

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "config") -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        if isinstance(d.get("extra"), dict):  # an unused field that runs before 2026-12-15 saved
            d = {k: v for k, v in d.items() if k != "extra"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise RsclvizError(f"{where}: unknown config key(s) {', '.join(unknown)}")
        size = d.get("size", "small")
        rest = {k: v for k, v in d.items() if k != "size"}
        return cls.for_size(size, **rest)

    @classmethod
    def from_toml(cls, path: str | os.PathLike, **overrides: Any) -> "TrainConfig":
        """Read a flat TOML file (keys = field names); `overrides` (e.g. CLI flags) win."""
        d = read_toml(path)
        d.update({k: v for k, v in overrides.items() if v is not None})
        return cls.from_dict(d, where=str(path))

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **changes).validate()

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> "TrainConfig":
        """Type and range of every field (before any work; bounds keep a run inside an ordinary
        machine: see LIMITS)."""
        w = "config"
        check_choice("size", self.size, SIZES, w)
        if self.rscl_reduction not in ("mean", "sum"):
            bad(f"rscl_reduction must be 'mean' or 'sum', got {self.rscl_reduction!r}")
        check_choice("soft_target", self.soft_target, SOFT_TARGETS, w)
        check_choice("augmentation", self.augmentation, AUGMENTATIONS, w)
        check_choice("lambda_schedule", self.lambda_schedule, LAMBDA_SCHEDULES, w)
        check_choice("action_norm", self.action_norm, ACTION_NORMS, w)
        for name in ("rscl", "mask_padded_actions", "oracle_objects", "perceived_objects"):
            check_bool(name, getattr(self, name), w)
        if self.oracle_objects and self.perceived_objects:
            bad("oracle_objects (true positions) and perceived_objects (the backbone's estimates) "
                "exclude each other")
        if self.oracle_objects and self.rscl:
            bad("oracle_objects is an action-only diagnostic (RS-CL's soft targets are defined on the "
                "proprioceptive state): set rscl = false (--no-rscl)")
        check_number("oracle_noise", self.oracle_noise, 0, 0.5, where=w)
        check_choice("perceived_training", self.perceived_training, PERCEIVED_TRAINING, w)
        if self.perceived_training != "head" and not self.perceived_objects:
            bad(f"perceived_training = {self.perceived_training!r} sets what the perceived objects' "
                "input holds in training and needs perceived_objects = true")
        check_bool("perceived_own_task", self.perceived_own_task, w)
        check_bool("perceived_wrist", self.perceived_wrist, w)
        if self.perceived_wrist and not self.perceived_objects:
            bad("perceived_wrist refines the perceived objects' input and needs perceived_objects = true")
        if self.perceived_own_task and not self.perceived_objects:
            bad("perceived_own_task masks the perceived objects' input and needs perceived_objects = true")
        if self.oracle_noise > 0 and not self.oracle_objects:
            bad("oracle_noise perturbs the oracle's object positions and needs oracle_objects = true")
        for name, hi in LIMITS.items():
            check_int(name, getattr(self, name), 1, hi, w)
        check_int("n_future_tokens", self.n_future_tokens, 0, LIMITS["horizon"], w)
        check_int("seed", self.seed, 0, MAX_SEED, w)
        check_int("threads", self.threads, 1, MAX_THREADS, w)
        if self.d_model % self.dit_heads:
            bad(f"d_model {self.d_model} is not divisible by dit_heads {self.dit_heads}")
        for name in ("tau", "beta", "lr", "dtw_gamma", "noise_beta_alpha", "noise_beta_beta"):
            check_number(name, getattr(self, name), 0, open_lo=True, where=w)
        check_number("noise_s", self.noise_s, 0, 1, open_lo=True, where=w)
        check_number("lambda_init", self.lambda_init, 0, where=w)
        check_number("weight_decay", self.weight_decay, 0, where=w)
        for name in ("adam_beta1", "adam_beta2"):
            check_number(name, getattr(self, name), 0, 1, open_hi=True, where=w)
        check_number("cutoff_ratio", self.cutoff_ratio, 0, 1, open_lo=True, open_hi=True, where=w)
        check_number("warmup_ratio", self.warmup_ratio, 0, 1, open_hi=True, where=w)
        return self


def bad(msg: str) -> None:
    raise RsclvizError(f"config: {msg}")


# Upper bounds of the integer fields (>= 1 each); a value above one is refused before any work.
# horizon 128 (default 16) and batch_size 4096 (default 64): the step's activations grow with
# batch_size x (horizon + n_future_tokens); TOML horizon = 100000 ran 11 min at 3.4 GB unbounded.
LIMITS = {
    "steps": 10_000_000, "batch_size": 4096, "horizon": 128, "d_model": 4096, "dit_layers": 64,
    "dit_heads": 64, "adapter_layers": 8, "adapter_heads": 64, "adapter_mlp_ratio": 16,
    "mlp_ratio": 16, "projection_dim": 4096, "projector_hidden": 65536, "state_hidden": 65536,
    "num_timestep_buckets": 1_000_000, "num_inference_steps": 1000, "log_every": 10_000_000,
    "ckpt_every": 10_000_000, "keep_checkpoints": 1000,
}
