"""The trainer: L = L_FM + lambda * L_RSCL on cached backbone tokens.

    summary = train(data="data/quick", backbone="backbones/quick", out="runs/rscl",
                    cfg=TrainConfig.for_size("small", rscl=True))

One step (global batch G, this rank's share b = G / world):
1. rows of the global batch from `global_rows(step)`; the flow-matching times s, noise and the
   cutoff choices are drawn for all G samples from generators seeded by (seed, step) and sliced,
   so the run is a function of (config, data, backbone) only: deterministic on one process,
   resumable without RNG state, and independent of how the batch is split over ranks;
2. adapter on the tokens -> h, w; on cutoff(tokens) -> w~ only (`Adapter.summarize`); projector
   -> z, z~ (no second backbone pass: the cutoff acts on the cached tokens);
3. L_FM = `VLA.flow_loss`: DiT velocity on x_s, masked MSE (padded steps after the episode end excluded);
4. L_RSCL over the global batch (see `rsclviz.train.distributed` for the gradient bookkeeping);
5. AdamW (no weight decay on norms and biases), lr warmup 5% + cosine, lambda cosine 1 -> 0.

metrics.jsonl records per logged step: loss (L_FM + lambda L_RSCL), fm, rscl, rscl_floor (the
mean entropy of the soft targets, the lowest value L_RSCL can reach: rscl - rscl_floor is the KL
still to learn), lambda, lr, time_s.

Outputs in OUT: metrics.jsonl (every logged step), checkpoints (see `checkpoint`), loss_curve.png,
summary.json, config.json + model.safetensors, and a copy of the backbone.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn as nn

from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.io import (atomic_dir, atomic_path, check_output_dir, check_safetensors, removed_on_failure,
                        write_json, write_text)
from rsclviz.model.backbone import load_backbone
from rsclviz.model.config import TrainConfig
from rsclviz.model.flow import sample_time
from rsclviz.model.normalize import MinMax
from rsclviz.model.readout import ObjectReadout
from rsclviz.model.wrist import WristReadout
from rsclviz.model.vla import VLA
from rsclviz.progress import make_progress
from rsclviz.train import checkpoint as ckpt
from rsclviz.train.augment import cutoff
from rsclviz.train.cache import FeatureCache
from rsclviz.train.data import TrainData, check_oracle_dataset, global_rows
from rsclviz.train.pretrain import HEAD, head_backbone, load_head
from rsclviz.train.distributed import DistInfo, all_reduce_sum, barrier, gather_keep_grad, init_from_env
from rsclviz.train.rscl import rscl_loss, soft_targets
from rsclviz.train.schedule import lambda_at, lr_at
from rsclviz.train.wrist_head import WRIST_HEAD, load_wrist_head

StepCallback = Callable[[int, dict], None]


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> tuple[torch.optim.AdamW, list[list[str]]]:
    """AdamW with weight decay on weight matrices only (not on norms, biases or 1-d params)."""
    decay, no_decay, dn, nn_ = [], [], [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.ndim < 2 or "norm" in name or name.endswith(".bias"):
            no_decay.append(p)
            nn_.append(name)
        else:
            decay.append(p)
            dn.append(name)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.lr, betas=(cfg.adam_beta1, cfg.adam_beta2))
    return opt, [dn, nn_]


class TrainStep(nn.Module):
    """What DDP wraps: one forward of adapter (+ augmented copy), projector and DiT.

    Returns (L_FM from `VLA.flow_loss`, z, z~); z and z~ are None without an augmented copy."""

    def __init__(self, vla: VLA):
        super().__init__()
        self.vla = vla

    def forward(self, tokens, aug, state_n, actions_n, noise, s, valid, denom):
        h, w = self.vla.adapter(tokens)
        z = z_aug = None
        if aug is not None:
            z = self.vla.projector(w)
            z_aug = z if aug is tokens else self.vla.projector(self.vla.adapter.summarize(aug))
        return self.vla.flow_loss(h, state_n, actions_n, noise, s, valid, denom), z, z_aug


def _step_generators(seed: int, step: int) -> tuple[np.random.Generator, torch.Generator, torch.Generator]:
    ss = np.random.SeedSequence([seed, step, 0xF10])
    a, b, c = ss.generate_state(3, dtype=np.uint64)
    return (np.random.default_rng(int(a)), torch.Generator().manual_seed(int(b) >> 1),
            torch.Generator().manual_seed(int(c) >> 1))


def train(data: str | os.PathLike, backbone: str | os.PathLike, out: str | os.PathLike,
          cfg: TrainConfig, resume: bool = False, cache_dir: str | os.PathLike | None = None,
          progress: bool = True, callback: StepCallback | None = None,
          use_cache: bool = True, dist: DistInfo | None = None,
          resume_steps: int | None = None) -> dict[str, Any]:
    """Train (or resume) a run; returns the summary (also written to OUT/summary.json on rank 0).

    With `resume`, the run's saved config is used (`cfg` is ignored) except that `resume_steps`,
    when given, sets a new total step count; a run without a checkpoint yet starts from `cfg`."""
    dist = dist or init_from_env()
    # Denormal floats (tiny Adam moments, small activations) made CPU steps up to 10x slower
    # here; flushing them to zero is set for the run and reset to torch's default afterwards.
    torch.set_flush_denormal(True)
    threads = torch.get_num_threads()
    try:
        if not isinstance(cfg, TrainConfig):
            raise RsclvizError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
        cfg.validate()
        if cache_dir is not None:
            check_output_dir(cache_dir)
        if resume and Path(out).is_dir() and ckpt.latest_checkpoint(Path(out)) is not None:
            # an interrupted run: what it wrote is resumed, never removed
            return _train(data, backbone, out, cfg, resume, cache_dir, progress, callback,
                          use_cache, dist, resume_steps)
        # a fresh run that fails (bad input found late, an error mid-run) removes what it
        # wrote, so the corrected rerun needs no --resume; an interruption keeps it to resume
        with removed_on_failure(out) if dist.is_main else contextlib.nullcontext():
            return _train(data, backbone, out, cfg, resume, cache_dir, progress, callback,
                          use_cache, dist, resume_steps)
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(threads)


def _train(data, backbone, out, cfg, resume, cache_dir, progress, callback, use_cache, dist,
           resume_steps) -> dict[str, Any]:
    out = Path(out)
    cfg, ck_dir = _run_config(out, cfg, resume, resume_steps)
    if cfg.batch_size % dist.world:
        raise RsclvizError(f"batch size {cfg.batch_size} is not divisible by {dist.world} ranks")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)   # the model's initial weights
    ds, bb, tdata, cache_info = _training_data(data, backbone, cfg, cache_dir, use_cache, dist, progress)
    vla = _model(ds, bb, cfg, tdata, backbone)
    opt, names = make_optimizer(vla, cfg)
    start = int(ckpt.load_training_state(ck_dir, vla, opt)["step"]) if ck_dir is not None else 0
    config_json = {"format": ckpt.FORMAT, "config": cfg.to_json(), "model": vla.meta(),
                   "backbone": {"path": os.fspath(Path(backbone).resolve()), "kind": bb.kind,
                                "fingerprint": bb.fingerprint, "cameras": bb.cameras, "d": bb.d},
                   "dataset": {"path": os.fspath(Path(ds.root).resolve()), "cameras": ds.cameras,
                               "frames": len(tdata)},
                   "cache": cache_info, "param_counts": vla.param_counts()}
    log = _prepare_out(out, backbone, bb, start) if dist.is_main else []
    model: nn.Module = TrainStep(vla)
    if dist.enabled:
        model = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=not cfg.rscl)
    model.train()

    t0 = time.perf_counter()
    first = _run_steps(out, model, vla, opt, names, tdata, cfg, config_json, dist, start, log,
                       progress, callback)
    barrier(dist)
    elapsed = time.perf_counter() - t0
    summary = {"steps": cfg.steps, "resumed_from": start, "time_s": round(elapsed, 2),
               "steps_per_s": round((cfg.steps - start) / elapsed, 3) if elapsed > 0 else None,
               "first": first, "last": log[-1] if log else None,
               "final_fm_mean10": float(np.mean([r["fm"] for r in log[-10:]])) if log else None,
               "param_counts": vla.param_counts(), "world": dist.world, "cache": cache_info,
               "rscl": cfg.rscl}
    if dist.is_main:
        plot_losses(log, out / "loss_curve.png", title=out.name)
        write_json(out / "summary.json", summary)
    summary["vla"] = vla
    return summary


def _run_config(out: Path, cfg: TrainConfig, resume: bool,
                resume_steps: int | None) -> tuple[TrainConfig, Path | None]:
    """The config to train with and the checkpoint to resume (None: a fresh start). A fresh run
    refuses an OUT that already holds one; a resumed run takes its saved config."""
    ck_dir = ckpt.latest_checkpoint(out) if out.is_dir() else None
    if not resume and out.is_dir() and (ck_dir is not None or (out / "metrics.jsonl").exists()):
        raise RsclvizError(f"{out}: a run already exists there (pass `resume=True` to continue it)")
    if ck_dir is None:
        return cfg, None
    cfg = ckpt.read_config(ck_dir / ckpt.CONFIG)[1]
    if resume_steps is not None:
        cfg = cfg.replace(steps=resume_steps)
    return cfg, ck_dir


def build_cache(data: str | os.PathLike, backbone: str | os.PathLike, cache_dir: str | os.PathLike,
                threads: int = 1, progress: bool = True) -> str:
    """Build (or check) the feature cache that `train(data, backbone, ..., cache_dir=cache_dir)`
    reads, with `threads` torch threads and denormals flushed as in `train` (so the tokens are the
    ones it would compute); returns the cache's status. Lets several training processes started
    afterwards open one cache instead of each encoding the dataset."""
    check_output_dir(cache_dir)
    ds, bb = _dataset_and_backbone(data, backbone)
    n = torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    try:
        return FeatureCache.open_or_build(ds, bb, Path(cache_dir), progress=progress).status
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(n)


def _dataset_and_backbone(data, backbone):
    """The dataset and the frozen backbone, its view order set from the dataset's cameras."""
    ds = open_dataset(data)
    bb = load_backbone(backbone)
    if not bb.cameras:
        bb.set_cameras(ds.cameras)
    return ds, bb


def _training_data(data, backbone, cfg: TrainConfig, cache_dir, use_cache: bool, dist: DistInfo,
                   progress: bool) -> tuple[Any, Any, TrainData, dict]:
    """(dataset, frozen backbone, training data, cache info): the backbone's tokens come from the
    feature cache (built by rank 0, opened by the others) or, without it, from the backbone."""
    ds, bb = _dataset_and_backbone(data, backbone)
    if bb.d % cfg.adapter_heads:
        raise RsclvizError(f"config: the backbone width {bb.d} is not divisible by adapter_heads "
                           f"{cfg.adapter_heads}")
    n_frames = sum(ds.episode_length(i) for i in ds.episode_indices)
    if n_frames < cfg.batch_size:
        raise RsclvizError(f"{ds.root}: {n_frames} frames, fewer than the batch_size {cfg.batch_size}")
    truth = cfg.oracle_objects or cfg.perceived_training == "truth"   # true positions in the states
    if truth:
        check_oracle_dataset(ds)   # before the frames are encoded
    if cfg.perceived_objects:
        object_readout(backbone, bb, len(bb.cameras), cfg.perceived_wrist)   # refused before the frames are encoded
    if not use_cache:
        return (ds, bb, _with_owners(ds, TrainData.from_backbone(ds, bb, cfg.horizon, truth), cfg),
                {"path": None, "status": "disabled (re-encoding every batch)"})
    root = Path(cache_dir) if cache_dir is not None else Path(backbone) / "cache"
    if dist.is_main:
        cache = FeatureCache.open_or_build(ds, bb, root, progress=progress)
    barrier(dist)
    if not dist.is_main:
        cache = FeatureCache.open_or_build(ds, bb, root, build=False)
    return (ds, bb, _with_owners(ds, TrainData.from_cache(ds, cache, cfg.horizon, truth), cfg),
            {"path": os.fspath(cache.path), "key": cache.key, "status": cache.status})


def _with_owners(ds, tdata: TrainData, cfg: TrainConfig) -> TrainData:
    """With perceived_training = "truth" or perceived_own_task, the training data's `owners`
    (`object_owners`): each frame's own task's object coordinates, which the decoder reads at
    their true positions (truth) and the only ones it reads (own task)."""
    if cfg.perceived_objects and (cfg.perceived_training == "truth" or cfg.perceived_own_task):
        tdata.owners = object_owners(ds, tdata)
    return tdata


def _model(ds, bb, cfg: TrainConfig, tdata: TrainData, backbone=None) -> VLA:
    """A new VLA for the backbone's width, normalising with the dataset's state range (and, with
    `oracle_objects`, the training frames' range of the appended object positions) and its action
    range (`action_norm` min_max) or mean and std (mean_std). With `perceived_objects`, the
    backbone directory's grounding head becomes the model's frozen `ObjectReadout`, normalised by
    the range of its estimates over the training frames."""
    st, ac = ds.stats or {}, ds.stats or {}
    if "observation.state" not in st or "action" not in ac:
        raise RsclvizError(f"{ds.root}: meta/stats.json lacks observation.state / action statistics")
    if cfg.action_norm == "mean_std":   # the z-score, as the min-max map of mean -+ std
        z = MinMax.from_mean_std(ac["action"], "action")
        a_lo, a_hi = z.lo, z.hi
    else:
        a_lo, a_hi = ac["action"]["min"], ac["action"]["max"]
    s_lo, s_hi = st["observation.state"]["min"], st["observation.state"]["max"]
    if cfg.oracle_objects:
        extra = tdata.states[:, len(s_lo):]
        s_lo, s_hi = [*s_lo, *extra.min(0).tolist()], [*s_hi, *extra.max(0).tolist()]
    if not cfg.perceived_objects:
        return VLA(cfg, bb.d, s_lo, s_hi, a_lo, a_hi)
    ro = object_readout(backbone, bb, len(bb.cameras), cfg.perceived_wrist)
    o_lo, o_hi = readout_range(ro, tdata, object_owners(ds, tdata))
    return VLA(cfg, bb.d, s_lo, s_hi, a_lo, a_hi, ro, o_lo, o_hi)


def object_readout(backbone, bb, n_views: int, wrist: bool = False) -> ObjectReadout:
    """The grounding head saved next to a native backbone (`pretrain-backbone --objective
    grounding`) as a frozen readout of the backbone's image tokens, relative to the TCP (the
    first three state dimensions, as in rsclviz datasets); with `wrist`, refined by the wrist
    head saved beside it (`rsclviz.model.wrist`; the TCP's 6D rotation in state dimensions 3-8)."""
    from rsclviz.sim.annotated import LABELS   # lazy: rsclviz.sim loads mujoco

    path = Path(backbone) / HEAD if backbone is not None else None
    if bb.kind != "native" or path is None or not path.is_file():
        raise RsclvizError(f"perceived_objects needs a grounding backbone with its head "
                           f"({path or 'BACKBONE/' + HEAD}; `rsclviz pretrain-backbone --objective grounding`)")
    check_safetensors(path)
    sha = head_backbone(path)
    if sha and sha != bb.fingerprint:
        raise RsclvizError(f"{path}: this head was trained on other backbone weights than {backbone}")
    try:
        head, mean, scale = load_head(path)
    except (KeyError, RuntimeError, IndexError) as e:
        raise RsclvizError(f"{path}: not a grounding head ({e})") from None
    text_slice, _ = bb.layout(n_views)
    n = bb.num_tokens(n_views)
    tcp_dim = torch.cat([torch.arange(k) for _, _, k in LABELS])
    wr = wrist_readout(backbone, bb, n_views) if wrist else None
    try:
        return ObjectReadout.from_head(head.weight, head.bias, mean, scale, n, (text_slice[1], n), bb.d, tcp_dim, wr)
    except ValueError as e:
        raise RsclvizError(f"{path}: {e} (a head from another backbone?)") from None


def wrist_readout(backbone, bb, n_views: int) -> WristReadout:
    """The wrist head saved next to a native backbone pre-trained with located keypoints and a
    wrist camera (`rsclviz.train.wrist_head`), on the wrist view's tokens."""
    path = Path(backbone) / WRIST_HEAD
    if not path.is_file():
        raise RsclvizError(f"perceived_wrist needs {path} (`rsclviz pretrain-backbone --objective grounding "
                           f"--keypoints 4 --locate 1` with a wrist camera writes it)")
    head, meta = load_wrist_head(path)
    if meta.get("backbone_sha256") and meta["backbone_sha256"] != bb.fingerprint:
        raise RsclvizError(f"{path}: this wrist head was fitted on other backbone weights than {backbone}")
    view = meta.get("view", "wrist")
    if view not in bb.cameras:
        raise RsclvizError(f"{path}: fitted on the {view!r} view, which {backbone} does not have")
    _, slices = bb.layout(n_views)
    kp = bb.encoder.kp_token
    try:
        return WristReadout.from_head(head, kp.weight, kp.bias, slices[bb.cameras.index(view)],
                                      bb.num_tokens(n_views), bb.d)
    except ValueError as e:
        raise RsclvizError(f"{path}: {e} (a wrist head from another backbone?)") from None


def object_owners(ds, tdata: TrainData) -> np.ndarray:
    """bool [M, LABEL_DIM]: the label coordinates of each training frame's own task objects
    (`annotated.label_mask` of its episode's task); every coordinate for an episode whose task
    has no annotated objects (a dataset the generator did not make)."""
    from rsclviz.sim.annotated import LABEL_DIM, TASKS, label_mask

    masks = {}
    for i in np.unique(tdata.episode):
        task = ds.episode_meta(int(i)).get("task_name")
        masks[int(i)] = label_mask(task) > 0 if task in TASKS else np.ones(LABEL_DIM, bool)
    return np.stack([masks[int(i)] for i in tdata.episode])


def readout_range(ro: ObjectReadout, tdata: TrainData, owners: np.ndarray | None = None,
                  chunk: int = 1024) -> tuple[list[float], list[float]]:
    """Per-dimension min and max of the readout's estimates over the training frames whose task
    owns that object (`owners` [M, O]; default every frame). The head is trained on each scene's
    own objects only, so what it says about absent ones is unconstrained: measured on the paper
    preset (4500-scene grounding backbone), counting those frames widens the ranges 1.1-3.4x
    (median 1.8x), squeezing the estimates that matter into about half of [-1, 1]."""
    lo = torch.full((ro.dim,), float("inf"))
    hi = torch.full((ro.dim,), float("-inf"))
    own = torch.ones(len(tdata), ro.dim, dtype=torch.bool) if owners is None else torch.from_numpy(owners)
    with torch.no_grad():
        for a in range(0, len(tdata), chunk):
            rows = np.arange(a, min(a + chunk, len(tdata)))
            est = ro(tdata.tokens_fn(rows), torch.from_numpy(tdata.states[rows]))
            m = own[rows]
            lo = torch.minimum(lo, torch.where(m, est, torch.inf).min(0).values)
            hi = torch.maximum(hi, torch.where(m, est, -torch.inf).max(0).values)
    if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise RsclvizError("perceived_objects: the readout gives non-finite estimates on the training frames "
                           "(or no frame shows one of the objects)")
    return lo.tolist(), hi.tolist()


def _prepare_out(out: Path, backbone, bb, start: int) -> list[dict]:
    """Rank 0: OUT with a copy of a native backbone, and metrics.jsonl cut back to the resumed
    step (removed on a fresh start); returns the records kept."""
    metrics_path = out / "metrics.jsonl"
    log: list[dict] = []
    out.mkdir(parents=True, exist_ok=True)
    if bb.kind == "native" and not (out / "backbone").is_dir():
        with atomic_dir(out / "backbone") as tmpb:
            for f in ("backbone.json", "backbone.safetensors"):
                shutil.copyfile(Path(backbone) / f, tmpb / f)
    if start and metrics_path.exists():   # drop lines logged after the checkpoint we resume
        log = [r for r in ckpt.read_metrics(metrics_path) if r["step"] <= start]
        write_text(metrics_path, "".join(json.dumps(r) + "\n" for r in log))
    elif metrics_path.exists():
        metrics_path.unlink()
    return log


def _run_steps(out: Path, model: nn.Module, vla: VLA, opt, names, tdata: TrainData, cfg: TrainConfig,
               config_json: dict, dist: DistInfo, start: int, log: list[dict], progress: bool,
               callback: StepCallback | None) -> dict | None:
    """Steps start+1 .. cfg.steps; rank 0 appends the logged records to metrics.jsonl and `log`,
    drives the progress bar and writes the checkpoints. Returns the first step's record."""
    first: dict | None = None
    t0 = time.perf_counter()
    mf = open(out / "metrics.jsonl", "a") if dist.is_main else None
    bar, task = None, None
    if progress and dist.is_main:
        bar = make_progress()
        bar.start()
        task = bar.add_task("train" + (" (RS-CL)" if cfg.rscl else ""), total=cfg.steps, completed=start, info="")
    try:
        for step in range(start + 1, cfg.steps + 1):
            rec = _step(step, model, vla, opt, tdata, cfg, dist) | {"time_s": round(time.perf_counter() - t0, 4)}
            if first is None:
                first = rec
            if dist.is_main:
                if step % cfg.log_every == 0 or step == cfg.steps or step == start + 1:
                    mf.write(json.dumps(rec) + "\n")
                    mf.flush()
                    log.append(rec)
                if bar is not None:
                    info = f"fm {rec['fm']:.4f}" + (f"  rscl {rec['rscl']:.3f}  λ {rec['lambda']:.3f}" if cfg.rscl else "")
                    bar.update(task, advance=1, info=info)
                if step % cfg.ckpt_every == 0 or step == cfg.steps:
                    ckpt.save_checkpoint(out, step, vla, opt, names, config_json,
                                         {"seed": cfg.seed, "time_s": rec["time_s"]},
                                         keep=cfg.keep_checkpoints)
            if callback is not None:
                callback(step, rec)
    finally:
        if bar is not None:
            bar.stop()
        if mf is not None:
            mf.close()
    return first


def oracle_noisy(state: torch.Tensor, std: float, seed: int, step: int, batch_size: int,
                 offset: int = 0) -> torch.Tensor:
    """An oracle model's training states [B, 10 + O] with Gaussian noise of `std` (m) on each
    object coordinate that is present (absent objects are exactly 0 in the oracle's coding and
    stay 0). Drawn for the global batch of `step` (its own stream: the other draws of the step
    are unchanged) and sliced at this rank's `offset`."""
    g = torch.Generator().manual_seed(int(np.random.SeedSequence([seed, step, 0x0B5]).generate_state(1)[0]))
    n = torch.randn(batch_size, state.shape[1] - 10, generator=g)[offset:offset + len(state)]
    out = state.clone()
    obj = out[:, 10:]
    out[:, 10:] = obj + std * n * (obj != 0)
    return out


def _step(step: int, model: nn.Module, vla: VLA, opt, tdata: TrainData, cfg: TrainConfig,
          dist: DistInfo) -> dict:
    """One optimisation step on this rank's share of global batch `step`; returns its record
    (step, loss, fm, rscl, rscl_floor, lambda, lr)."""
    local_b = cfg.batch_size // dist.world
    np_rng, g_noise, g_aug = _step_generators(cfg.seed, step)
    rows_g = global_rows(step, cfg.batch_size, len(tdata), cfg.seed)
    lo = dist.rank * local_b
    rows = rows_g[lo:lo + local_b]
    b = tdata.batch(rows)
    s = sample_time(cfg.batch_size, np_rng, cfg.noise_beta_alpha, cfg.noise_beta_beta,
                    cfg.noise_s)[lo:lo + local_b]
    noise = torch.randn(cfg.batch_size, cfg.horizon, vla.action_dim, generator=g_noise)[lo:lo + local_b]
    if cfg.oracle_noise > 0:
        b["state"] = oracle_noisy(b["state"], cfg.oracle_noise, cfg.seed, step, cfg.batch_size, lo)
    if cfg.perceived_objects and cfg.perceived_training == "truth":   # the states carry the true positions
        state_n = vla.decoder_state(b["tokens"], b["state"][:, :vla.state_dim],
                                    b["state"][:, vla.state_dim:], b["owners"])
    else:   # owners with perceived_own_task (None otherwise)
        state_n = vla.decoder_state(b["tokens"], b["state"], owners=b.get("owners"))
    actions_n = vla.action_norm(b["actions"])
    aug = None
    if cfg.rscl:
        if cfg.augmentation == "none":
            aug = b["tokens"]
        else:
            aug, _ = cutoff(b["tokens"], cfg.augmentation, tdata.view_slices, cfg.cutoff_ratio,
                            g_aug, offset=lo, total=cfg.batch_size)
    if cfg.mask_padded_actions:   # the global count: this rank's loss is its share of the global mean
        count = float(tdata.valid[rows_g].sum()) * vla.action_dim
    else:
        count = float(cfg.batch_size * cfg.horizon * vla.action_dim)
    l_fm_local, z, z_aug = model(b["tokens"], aug, state_n, actions_n, noise, s, b["valid"], count)
    lam = lambda_at(step, cfg.steps, cfg.lambda_init, cfg.lambda_schedule) if cfg.rscl else 0.0
    loss_bw = dist.world * l_fm_local
    l_rscl = torch.zeros(())
    h_w = None
    scale = 1.0
    if cfg.rscl:
        zg, zag = gather_keep_grad(z, dist), gather_keep_grad(z_aug, dist)
        bg = tdata.batch(rows_g) if dist.enabled else b
        w = soft_targets(cfg.soft_target, cfg.beta, state=vla.state_norm(bg["state"][:, :vla.state_dim]),
                         next_action=vla.action_norm(bg["next_action"]),
                         action_seq=vla.action_norm(bg["actions"]), gamma=cfg.dtw_gamma,
                         batch_size=cfg.batch_size)
        l_rscl = rscl_loss(zg, zag, w, cfg.tau)   # per-anchor mean: logged, vs its floor
        h_w = float(-(w * torch.log(w.clamp_min(1e-30))).sum(1).mean())   # L_RSCL's floor
        scale = float(zg.shape[0]) if cfg.rscl_reduction == "sum" else 1.0
        loss_bw = loss_bw + dist.world * lam * scale * l_rscl
    lr = lr_at(step, cfg.steps, cfg.lr, cfg.warmup_ratio)
    for grp in opt.param_groups:
        grp["lr"] = lr
    opt.zero_grad(set_to_none=True)
    loss_bw.backward()
    opt.step()
    fm = float(all_reduce_sum(l_fm_local.detach(), dist))
    rs = float(l_rscl.detach())
    return {"step": step, "loss": fm + lam * scale * rs, "fm": fm, "rscl": rs if cfg.rscl else None,
            "rscl_floor": h_w, "lambda": lam, "lr": lr}


def plot_losses(log: list[dict], path: Path, title: str = "") -> None:
    """Loss curves (L_FM, L_RSCL, lambda) to a PNG, atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not log:
        return
    steps = [r["step"] for r in log]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot(steps, [r["fm"] for r in log], label="L_FM")
    if any(r.get("rscl") is not None for r in log):
        ax.plot(steps, [r["rscl"] for r in log], label="L_RSCL")
        ax2 = ax.twinx()
        ax2.plot(steps, [r["lambda"] for r in log], "k:", lw=1, label="lambda")
        ax2.set_ylabel("lambda")
        ax2.set_ylim(0, max(1.0, max(r["lambda"] for r in log)) * 1.05)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.legend(loc="upper right")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
