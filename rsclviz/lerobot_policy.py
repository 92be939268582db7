"""Conditioning embeddings of LeRobot policy checkpoints (lerobot is imported lazily: an extra).

A LeRobot checkpoint is a `save_pretrained` directory (config.json with the policy "type",
model.safetensors, policy_preprocessor.json + its normalizer state) or a `lerobot-train` output
directory holding `checkpoints/last/pretrained_model`. Extraction runs the policy the way it
runs at inference, once per sample and never through its action queue:

    sample rows (every stride-th frame of each episode, as for rsclviz checkpoints)
      -> observation batch from the dataset (images float32 [B, 3, H, W] in [0, 1], state,
         environment state, task strings; n_obs_steps > 1 stacks the preceding frames, the
         first frame repeated at an episode's start as LeRobot's observation queue does)
      -> the checkpoint's saved pre-processor (normalization lives there in lerobot >= 0.4,
         not in the policy; leaving it out changes the embeddings silently)
      -> the policy's chunk prediction, with a forward hook on the conditioning layer
         (`rsclviz.extract.capture`; the rest of the forward pass is skipped once it ran).

Default conditioning layer per policy type (`--layer` overrides it with any dotted module
name, `MODULE:ARG` for an input argument of a module's forward):

| type | layer | captured | layout |
|---|---|---|---|
| act | `model.encoder` | transformer-encoder output: latent, state, (env state) and camera-feature tokens, which the action decoder cross-attends to | sequence-first [S, B, D] |
| diffusion | `diffusion.unet:global_cond` | the global conditioning vector the 1-D U-Net is FiLM-conditioned on: n_obs_steps x (state, camera features, env state) | [B, D] |

pi0, pi05 and SmolVLA have no single conditioning module (the action expert attends to the
VLM's per-layer keys and values) and their processors need hub tokenizers: give `--layer`
(untested). lerobot's `groot`, `vqbet` and `tdmpc` are refused with the reason (`REFUSED`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.io import file_sha256

PRETRAINED_SUBDIR = Path("checkpoints") / "last" / "pretrained_model"
STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
IMAGES_KEY = "observation.images"


@dataclass(frozen=True)
class LayerSpec:
    """Where a policy type's conditioning embedding is captured (see the module table)."""

    layer: str
    layout: str
    what: str


DEFAULT_LAYERS = {
    "act": LayerSpec("model.encoder", "sequence-first",
                     "ACT transformer-encoder output (latent, state, env-state and camera tokens)"),
    "diffusion": LayerSpec("diffusion.unet:global_cond", "batch-first",
                           "Diffusion Policy global conditioning vector of the U-Net"),
}

# Policy types refused with a reason (their inference path is not one rsclviz can reproduce here).
REFUSED = {
    "groot": ("lerobot's GR00T wrapper rebuilds its pre-processor from dataset statistics and "
              "loads the base model's hub weights; use the Isaac-GR00T recipe in the README "
              "(hook action_head.vl_self_attention with rsclviz.extract.capture)"),
    "vqbet": "its chunk prediction reads an observation queue rsclviz does not fill",
    "tdmpc": "its chunk prediction reads an observation queue rsclviz does not fill",
}


def lerobot_config(path: Path) -> dict | None:
    """The parsed config.json of a LeRobot policy directory, or None when it is not one."""
    cfg = path / "config.json"
    if not cfg.is_file():
        return None
    try:
        info = json.loads(cfg.read_text())
    except (OSError, ValueError):
        return None
    if isinstance(info, dict) and isinstance(info.get("type"), str) and "input_features" in info:
        return info
    return None


def find_lerobot_checkpoint(path: str | os.PathLike) -> Path | None:
    """The pretrained-model directory of a LeRobot checkpoint at `path`, or None.

    Accepts the directory itself, a checkpoint step directory (its `pretrained_model/`) or a
    `lerobot-train` output directory (`checkpoints/last/pretrained_model`)."""
    p = Path(path)
    if not p.is_dir():
        return None
    for cand in (p, p / "pretrained_model", p / PRETRAINED_SUBDIR):
        if lerobot_config(cand) is not None:
            return cand
    return None


def display_name(path: str | os.PathLike, pretrained: Path) -> str:
    """The training output's name for a checkpoint inside `OUT/checkpoints/...`, else the
    directory's own name."""
    p = Path(path).absolute()
    for q in (p, *p.parents):
        if q.name == "checkpoints" and q.parent != q:
            return q.parent.name
    if (p / "checkpoints").is_dir():
        return p.name
    return p.name if p.name != "pretrained_model" else p.parent.name


def _import_lerobot(where: Path, policy_type: str):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # rsclviz never downloads: a missing file fails
    try:
        import lerobot  # noqa: F401
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    except ImportError as e:
        raise RsclvizError(
            f"{where}: a LeRobot {policy_type} checkpoint; reading it needs lerobot in this "
            f"environment (pip install lerobot, or rsclviz[lerobot]) ({e})") from None
    return PreTrainedConfig, get_policy_class, make_pre_post_processors


def require_lerobot(path: str | os.PathLike) -> None:
    """RsclvizError (one line, what to install) when lerobot cannot be imported for the LeRobot
    checkpoint at `path`; called before any other work."""
    p = find_lerobot_checkpoint(path) or Path(path)
    info = lerobot_config(p) or {}
    _import_lerobot(p, str(info.get("type", "policy")))


@dataclass
class LeRobotPolicy:
    """A loaded LeRobot policy with its pre-processor, on the CPU, in eval mode."""

    policy: object
    preprocessor: object
    config: object
    path: Path
    type: str
    version: str


def load_lerobot_policy(path: str | os.PathLike) -> LeRobotPolicy:
    """Load a LeRobot checkpoint (see `find_lerobot_checkpoint`) and its saved pre-processor.

    Offline and on the CPU: torchvision backbone weights named in the config are not fetched
    (the checkpoint's own weights replace them), the device processor is pointed at the CPU."""
    p = find_lerobot_checkpoint(path)
    if p is None:
        raise RsclvizError(f"{path}: not a LeRobot policy checkpoint (no config.json with a policy type)")
    info = lerobot_config(p)
    ptype = info["type"]
    if not (p / "model.safetensors").is_file():
        raise RsclvizError(f"{p}: a LeRobot {ptype} config without model.safetensors")
    if not (p / "policy_preprocessor.json").is_file():
        raise RsclvizError(
            f"{p}: no policy_preprocessor.json: the policy's input normalization is saved there "
            "(lerobot >= 0.4); a checkpoint from an older lerobot is not supported")
    if ptype in REFUSED:
        raise RsclvizError(f"{p}: LeRobot {ptype!r} policies are not supported: {REFUSED[ptype]}")
    _check_processor_files(p)
    PreTrainedConfig, get_policy_class, make_pre_post_processors = _import_lerobot(p, ptype)
    import lerobot
    import torch

    try:
        cfg = PreTrainedConfig.from_pretrained(p, local_files_only=True)
        cfg.device = "cpu"
        cfg.pretrained_path = p
        if getattr(cfg, "pretrained_backbone_weights", None) is not None:
            # the checkpoint holds the trained backbone; building it with torchvision's
            # ImageNet weights first would only download them
            cfg.pretrained_backbone_weights = None
        policy = get_policy_class(cfg.type).from_pretrained(p, config=cfg, local_files_only=True)
        pre, _post = make_pre_post_processors(
            cfg, pretrained_path=str(p.resolve()),  # absolute: never taken for a hub repo id
            preprocessor_overrides={"device_processor": {"device": "cpu"}})
    except RsclvizError:
        raise
    except Exception as e:  # lerobot's own errors (missing files, hub access, bad config)
        raise RsclvizError(f"{p}: lerobot could not load this {ptype} checkpoint: "
                           f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
    policy.to(torch.device("cpu"))
    policy.eval()
    return LeRobotPolicy(policy, pre, cfg, p, ptype, getattr(lerobot, "__version__", "?"))


def _check_processor_files(p: Path) -> None:
    """Every state file policy_preprocessor.json names must be in the checkpoint (lerobot would
    otherwise look for it on the hub)."""
    try:
        spec = json.loads((p / "policy_preprocessor.json").read_text())
    except (OSError, ValueError) as e:
        raise RsclvizError(f"{p / 'policy_preprocessor.json'}: unreadable ({e})") from None
    steps = spec.get("steps", []) if isinstance(spec, dict) else []
    for step in steps:
        name = step.get("state_file") if isinstance(step, dict) else None
        if not name:
            continue
        # lexical: in the hub cache the state files are symlinks to ../../blobs/<sha>
        if not isinstance(name, str):
            raise RsclvizError(f"{p}: policy_preprocessor.json: state_file must be a file name, "
                               f"got {name!r}")
        if os.path.isabs(name) or name.startswith("/") or ".." in Path(os.path.normpath(name)).parts:
            raise RsclvizError(f"{p}: policy_preprocessor.json names {name}, which is outside "
                               "the checkpoint directory; refusing to load it")
        if not (p / name).is_file():
            raise RsclvizError(f"{p}: policy_preprocessor.json names {name}, which is missing")


def _features(cfg) -> tuple[list[str], str | None, str | None]:
    """(image feature keys, state key or None, env-state key or None) the policy reads."""
    images = list(getattr(cfg, "image_features", {}) or {})
    state = STATE_KEY if getattr(cfg, "robot_state_feature", None) is not None else None
    env = ENV_KEY if getattr(cfg, "env_state_feature", None) is not None else None
    return images, state, env


def _camera_of(dataset, key: str) -> str:
    for cam in dataset.cameras:
        if dataset.camera_key(cam) == key:
            return cam
    raise RsclvizError(f"{dataset.root}: the policy reads camera {key!r}, which the dataset lacks "
                       f"(its cameras: {[dataset.camera_key(c) for c in dataset.cameras]})")


def _check_inputs(lp: LeRobotPolicy, dataset) -> tuple[dict[str, str], str | None, str | None]:
    """The dataset's camera for each image feature the policy reads, and its state keys; every
    input's shape must be the one the policy was trained on (else a one-line error)."""
    images, state, env = _features(lp.config)
    cams = {key: _camera_of(dataset, key) for key in images}
    for key in (state, env):
        if key is None:
            continue
        if key not in dataset.feature_keys:
            raise RsclvizError(f"{dataset.root}: the policy reads {key!r}, which the dataset lacks")
        want = tuple(lp.config.input_features[key].shape)
        have = tuple(dataset.features[key]["shape"])
        if want != have:
            raise RsclvizError(f"{dataset.root}: {key!r} has shape {list(have)}, the policy was "
                               f"trained on {list(want)}")
    for key, cam in cams.items():
        want = tuple(lp.config.image_features[key].shape)
        h, w = dataset.camera_resolution(cam)
        if want[-2:] != (h, w):
            raise RsclvizError(f"{dataset.root}: camera {key!r} is {h}x{w}, the policy was trained "
                               f"on {want[-2]}x{want[-1]}")
    if STATE_KEY not in dataset.feature_keys:  # the bundle's states (whatever the policy reads)
        raise RsclvizError(f"{dataset.root}: no {STATE_KEY!r} feature for the bundle's states")
    return cams, state, env


def _runner(lp: LeRobotPolicy):
    """How a pre-processed batch is run: the policy's own chunk prediction, per sample."""
    import torch

    pol = lp.policy
    if lp.type == "diffusion":
        # predict_action_chunk reads its observation queue; generate_actions is what it calls,
        # on a batch whose n_obs_steps history we built ourselves.
        def run(batch):
            b = dict(batch)
            keys = list(pol.config.image_features)
            if keys:
                b[IMAGES_KEY] = torch.stack([b[k] for k in keys], dim=-4)
            return pol.diffusion.generate_actions(b)
        return run

    def run(batch):
        if hasattr(pol, "reset"):
            pol.reset()  # empty queues: every call predicts a fresh chunk for these samples
        return pol.predict_action_chunk(batch)
    return run


def lerobot_bundle(path: str | os.PathLike, dataset, layer: str | None = None,
                   layout: str | None = None, pool: str = "mean", stride: int = 16,
                   episodes: Iterable[int] | None = None, batch_size: int = 32,
                   progress: bool = False):
    """Embeddings of a LeRobot policy checkpoint on every `stride`-th frame of `dataset`.

    layer: a dotted module name (`MODULE:ARG` = an input argument of its forward), default the
    policy type's (module doc); layout: "batch-first" / "sequence-first" (default: the type's
    for its default layer, else batch-first); pool: "mean" over tokens or "flatten".
    Returns an rsclviz Bundle: embeddings [N, d], raw (unnormalized) states, episode, frame,
    scene (family from the dataset's rsclviz metadata, by episode index), task, group, meta.
    """
    import torch

    # lazy: rsclviz.extract imports this module (extract_checkpoint dispatches here) and
    # checkpoint_kind needs only find_lerobot_checkpoint, without torch
    from rsclviz.extract import SampleRows, _pool, capture, require_module
    from rsclviz.progress import track

    if stride < 1:
        raise RsclvizError(f"stride must be >= 1, got {stride}")
    if pool not in ("mean", "flatten"):
        raise RsclvizError(f"pool must be mean or flatten for a LeRobot checkpoint, got {pool!r}")
    lp = load_lerobot_policy(path)
    spec = DEFAULT_LAYERS.get(lp.type)
    if layer is None:
        if spec is None:
            raise RsclvizError(
                f"{lp.path}: no default conditioning layer for LeRobot {lp.type!r} policies "
                f"(defaults: {', '.join(sorted(DEFAULT_LAYERS))}); pass `layer='MODULE'` (and `layout`)")
        layer = spec.layer
    if layout is None:
        layout = spec.layout if spec is not None and layer == spec.layer else "batch-first"
    if layout not in ("batch-first", "sequence-first"):
        raise RsclvizError(f"layout must be batch-first or sequence-first, got {layout!r}")
    module_name, _, argument = layer.partition(":")
    argument = int(argument) if argument.isdigit() else (argument or None)
    require_module(lp.policy, module_name)
    cams, state_key, env_key = _check_inputs(lp, dataset)
    n_obs = int(getattr(lp.config, "n_obs_steps", 1) or 1)
    eps = list(dataset.episode_indices if episodes is None else episodes)
    run = _runner(lp)

    def load(i: int):
        """Episode i's sample rows, their observation-history rows [R, n_obs] and the frames."""
        rows = np.arange(0, dataset.episode_length(i), stride)
        hist = np.clip(rows[:, None] + np.arange(1 - n_obs, 1)[None, :], 0, None)
        need = np.unique(hist)
        ep = dataset.load_episode(i, images=bool(cams), cameras=list(cams.values()) or None,
                                  frames=need)  # decodes only these frames
        return rows, hist, np.searchsorted(need, hist), ep

    # a time axis [B, n_obs, ...] when the policy takes one (Diffusion always: generate_actions
    # reads n_obs_steps off dim 1), else single observations [B, ...]
    timed = n_obs > 1 or lp.type == "diffusion"

    def batch(ep, hist: np.ndarray, pos: np.ndarray) -> dict:
        """A pre-processed observation batch for the samples whose history rows are `hist`."""
        b = {}
        for k in (state_key, env_key):
            if k:
                x = np.asarray(ep.features[k], dtype=np.float32)[hist]   # [B, n_obs, d]
                b[k] = torch.from_numpy(x if timed else x[:, 0])
        for key, cam in cams.items():
            img = np.ascontiguousarray(ep.images[cam][pos])             # [B, n_obs, H, W, 3] uint8
            x = torch.from_numpy(img).permute(0, 1, 4, 2, 3).float() / 255.0
            b[key] = x if timed else x[:, 0]
        b["task"] = [ep.task] * len(hist)
        return lp.preprocessor(b)

    acc = SampleRows(dataset)
    for i in track(eps, f"extract {lp.type}", enabled=progress):
        rows, hist, pos, ep = load(i)
        batches = (batch(ep, hist[s:s + batch_size], pos[s:s + batch_size])
                   for s in range(0, len(rows), batch_size))
        try:
            x = capture(lp.policy, module_name, batches, run=run, layout=layout,
                        argument=argument, stop=True)
        except RsclvizError:
            raise
        except Exception as e:  # lerobot / torch on inputs it did not expect: one line
            msg = str(e).splitlines()[0] if str(e) else ""
            raise RsclvizError(f"{lp.path}: running the {lp.type} policy on episode {i} failed: "
                               f"{type(e).__name__}: {msg}") from None
        acc.add(i, rows, ep, _pool(x, pool).float().numpy())  # states: raw, not normalized
    digest = file_sha256(lp.path / "model.safetensors")[:16]
    return acc.bundle({"name": display_name(path, lp.path), "source": "lerobot",
                       "checkpoint": os.path.abspath(lp.path), "checkpoint_sha256": digest,
                       "policy_type": lp.type, "lerobot_version": lp.version, "layer": layer,
                       "layout": layout, "pooling": pool, "n_obs_steps": n_obs,
                       "dataset": os.path.abspath(dataset.root), "stride": stride})
