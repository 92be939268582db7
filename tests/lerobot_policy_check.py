"""Integration check with a real LeRobot (not a pytest module): train small LeRobot policies with
lerobot's own trainer on an rsclviz-generated dataset, then analyze them with rsclviz.

Run it with the Python of a venv that has lerobot 0.4.x and rsclviz installed side by side
(`tests/lerobot_venv.sh` makes one and runs this):

    HF_HUB_OFFLINE=1 MUJOCO_GL=egl VENV/bin/python tests/lerobot_policy_check.py WORKDIR

Steps (each failure exits 1 with a FAIL line):
1. `rsclviz generate` a small dataset (2 tasks x 2 families, 8 episodes, 96x96, 3 cameras);
2. `lerobot-train` an ACT (and, unless --act-only, a Diffusion Policy with 2 and with 1
   observation steps) for a few steps on it;
3. `rsclviz analyze OUT --data DATA` on the training output directory: a complete report
   (the policy's row and the ground-truth state row, finite measures, figures);
4. `rsclviz extract` on checkpoints/last/pretrained_model equals an independent computation
   with lerobot's API: the pre-processor applied by hand, `policy.model`'s encoder called
   directly (ACT) or `_prepare_global_conditioning` (Diffusion), mean-pooled per sample, on
   the first and the last episode; the same with --batch-size 3; and differs from the same
   computation without the pre-processor (normalization matters);
5. the one-line errors: a bad --layer (with the closest names), an unloadable LeRobot config
   (no output directory left behind).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

BIN = Path(sys.executable).parent


def fail(msg: str) -> None:
    print(f"FAIL: {msg}", flush=True)
    sys.exit(1)


def sh(cmd: list[str], timeout: int = 900, ok: bool = True) -> subprocess.CompletedProcess:
    t0 = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    print(f"  $ {' '.join(map(str, cmd))[:160]}  [{time.time() - t0:.0f} s, exit {r.returncode}]",
          flush=True)
    if ok and r.returncode != 0:
        fail(f"{cmd[0]} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return r


def train(kind: str, data: Path, out: Path, steps: int, extra: list[str]) -> None:
    args = [str(BIN / "lerobot-train"), f"--policy.type={kind}", "--policy.device=cpu",
            "--policy.push_to_hub=false", f"--dataset.root={data}", "--dataset.repo_id=local/rsclviz",
            "--wandb.enable=false", "--num_workers=0", f"--steps={steps}", "--batch_size=4",
            "--save_freq=1000000", "--log_freq=5", "--eval_freq=0", f"--output_dir={out}"]
    if kind == "act":
        args += ["--policy.pretrained_backbone_weights=null", "--policy.dim_model=64",
                 "--policy.dim_feedforward=128", "--policy.n_encoder_layers=2",
                 "--policy.chunk_size=16", "--policy.n_action_steps=16"]
    else:  # diffusion: small U-Net, 84x84 crops of the 96x96 views
        args += ["--policy.down_dims=[32,64]", "--policy.horizon=16", "--policy.n_action_steps=8",
                 "--policy.num_train_timesteps=20"]
    sh(args + extra, timeout=1500)
    if not (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file():
        fail(f"lerobot-train wrote no checkpoints/last/pretrained_model in {out}")


def check_report(report_dir: Path, kind: str) -> None:
    rep = json.loads((report_dir / "report.json").read_text())
    rows = rep["representations"]
    names = [r["name"] for r in rows]
    if len(rows) != 2 or "ground-truth" not in names[-1]:
        fail(f"{kind}: report rows {names}, expected the policy and the ground-truth state")
    row = rows[0]
    try:
        values = {"cknna": row["cknna"]["value"],
                  "cknna_cross_episode": row["cknna"]["cross_episode"]["value"],
                  "task_progress": row["phase_accuracy"]["value"],
                  "scene": row["scene_accuracy"]["value"]}
    except (KeyError, TypeError) as e:
        fail(f"{kind}: report row lacks {e} (has {sorted(row)})")
    bad = {k: v for k, v in values.items() if not isinstance(v, float) or not np.isfinite(v)}
    if bad or row["n_episodes"] != 8:
        fail(f"{kind}: report row values {values}, episodes {row['n_episodes']}")
    meta = row["meta"]
    if meta.get("source") != "lerobot" or meta.get("policy_type") != kind:
        fail(f"{kind}: report meta {meta}")
    for f in ("report.md", "measures.png", "pca_progress.png", "pca_scene.png"):
        if not (report_dir / f).is_file():
            fail(f"{kind}: {f} missing from {report_dir}")
    print(f"  {kind} report row: " + ", ".join(f"{k} {v:.3f}" for k, v in values.items()))


def independent_embeddings(ckpt: Path, data: Path, episode: int, rows: np.ndarray,
                           normalize: bool = True) -> np.ndarray:
    """The conditioning embedding computed with lerobot's API directly (not rsclviz's path)."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(ckpt, config=cfg).eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(ckpt),
                                      preprocessor_overrides={"device_processor": {"device": "cpu"}})
    ds = LeRobotDataset("local/rsclviz", root=data)
    start = int(ds.meta.episodes["dataset_from_index"][episode])
    out = []
    with torch.no_grad():
        for r in rows:
            if cfg.type == "act":
                item = ds[start + int(r)]
                obs = {k: v.unsqueeze(0) for k, v in item.items()
                       if k.startswith("observation.") and isinstance(v, torch.Tensor)}
                obs["task"] = [item["task"]]
                b = pre(obs) if normalize else obs
                feats = {}
                h = policy.model.encoder.register_forward_hook(lambda m, i, o: feats.update(x=o))
                b = dict(b)
                b["observation.images"] = [b[k] for k in cfg.image_features]
                policy.model(b)
                h.remove()
                out.append(feats["x"].mean(dim=0)[0].numpy())     # [S, 1, D] -> [D]
            else:
                n = cfg.n_obs_steps
                items = [ds[start + max(int(r) - j, 0)] for j in reversed(range(n))]
                obs = {k: torch.stack([it[k] for it in items]).unsqueeze(0)
                       for k in items[0] if k.startswith("observation.")
                       and isinstance(items[0][k], torch.Tensor)}
                obs["task"] = [items[-1]["task"]]
                b = dict(pre(obs) if normalize else obs)
                b["observation.images"] = torch.stack([b[k] for k in cfg.image_features], dim=-4)
                out.append(policy.diffusion._prepare_global_conditioning(b)[0].numpy())
    return np.stack(out)


def check_extract(kind: str, out: Path, data: Path, work: Path) -> None:
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    work.mkdir(parents=True, exist_ok=True)
    bundle, small = work / f"{kind}.npz", work / f"{kind}-b3.npz"
    sh([str(BIN / "rsclviz"), "extract", str(ckpt), "--data", str(data), "--out", str(bundle),
        "--stride", "5"])
    sh([str(BIN / "rsclviz"), "extract", str(ckpt), "--data", str(data), "--out", str(small),
        "--stride", "5", "--batch-size", "3"])
    z, z3 = np.load(bundle, allow_pickle=False), np.load(small, allow_pickle=False)
    if not np.allclose(z["embeddings"], z3["embeddings"], atol=1e-5):
        fail(f"{kind}: --batch-size 3 gives other embeddings than the default batches")
    errs, diffs = [], []
    for ep in (int(z["episode"][0]), int(z["episode"][-1])):  # first episode's first rows, last's last
        rows_of = np.flatnonzero(z["episode"] == ep)
        sel = rows_of[:2] if ep == int(z["episode"][0]) else rows_of[-2:]
        ref = independent_embeddings(ckpt, data, ep, z["frame"][sel])
        raw = independent_embeddings(ckpt, data, ep, z["frame"][sel], normalize=False)
        scale = np.abs(ref).max() + 1e-12
        errs.append(float(np.abs(z["embeddings"][sel] - ref).max() / scale))
        diffs.append(float(np.abs(raw - ref).max() / scale))
    err, diff = max(errs), min(diffs)
    print(f"  {kind} extract vs lerobot API (first and last episode): rel. max error {err:.2e}; "
          f"without the pre-processor the embeddings change by {diff:.2f} (relative)")
    if err > 1e-4:
        fail(f"{kind}: rsclviz extract differs from lerobot's own computation (rel. {err:.3g})")
    if diff < 1e-3:
        fail(f"{kind}: normalization does not change the embeddings ({diff:.3g}): is the "
             "pre-processor applied?")
    n_eps = len(np.unique(z["episode"]))
    if n_eps != 8 or z["states"].shape[1] < 7:
        fail(f"{kind}: bundle has {n_eps} episodes, states {z['states'].shape}")


def check_errors(out: Path, data: Path, work: Path) -> None:
    r = sh([str(BIN / "rsclviz"), "extract", str(out), "--data", str(data), "--out",
            str(work / "x.npz"), "--layer", "model.encodr"], ok=False)
    if r.returncode != 2 or "model.encoder" not in r.stderr or r.stderr.count("\n") != 1:
        fail(f"a bad --layer: exit {r.returncode}, stderr {r.stderr!r}")
    ck = out / "checkpoints" / "last" / "pretrained_model"
    fake = work / "fake_vqbet"
    fake.mkdir(exist_ok=True)
    cfg = json.loads((ck / "config.json").read_text())
    cfg["type"] = "vqbet"
    (fake / "config.json").write_text(json.dumps(cfg))
    for f in ("model.safetensors", "policy_preprocessor.json"):
        (fake / f).write_bytes((ck / f).read_bytes())
    r = sh([str(BIN / "rsclviz"), "analyze", str(fake), "--data", str(data), "--out",
            str(work / "r-vqbet"), "--no-figures"], ok=False)
    if r.returncode != 2 or r.stderr.count("\n") != 1 or "rsclviz: error:" not in r.stderr:
        fail(f"an unsupported LeRobot checkpoint: exit {r.returncode}, stderr {r.stderr!r}")
    if (work / "r-vqbet").exists():
        fail("a failed analyze left an output directory behind")
    print(f"  errors: {r.stderr.strip()[:160]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--act-only", action="store_true")
    ap.add_argument("--steps", type=int, default=20)
    a = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    a.work.mkdir(parents=True, exist_ok=True)
    data = a.work / "data"
    if not (data / "meta" / "info.json").is_file():
        sh([str(BIN / "rsclviz"), "generate", "--out", str(data), "--tasks", "open_door,reach",
            "--families", "0,1", "--episodes", "8", "--no-progress"])
    runs = [("act", "act", [])] + ([] if a.act_only else [
        ("diffusion", "diffusion", []), ("diffusion-1obs", "diffusion", ["--policy.n_obs_steps=1"])])
    for name, kind, extra in runs:
        print(f"[{name}]", flush=True)
        out = a.work / f"train-{name}"
        if not (out / "checkpoints" / "last" / "pretrained_model").is_dir():
            train(kind, data, out, a.steps, extra)
        rep = a.work / f"report-{name}"
        sh([str(BIN / "rsclviz"), "analyze", str(out), "--data", str(data), "--out", str(rep),
            "--stride", "4", "--n-boot", "50", "--n-perm", "20", "--projections", "pca"])
        check_report(rep, kind)
        check_extract(kind, out, data, a.work / name)
    check_errors(a.work / "train-act", data, a.work)
    print("OK: lerobot policies analyzed by rsclviz")


if __name__ == "__main__":
    main()
