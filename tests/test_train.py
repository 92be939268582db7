"""The trainer on a 2-episode synthetic dataset: overfitting, outputs, checkpoints, feature cache,
ablation flags, CLI, Hugging Face backbone."""

from __future__ import annotations

import json
import shutil
import stat

import numpy as np
import pytest
import torch

from rsclviz.cli import main
from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.extract import checkpoint_bundle
from rsclviz.io import umask_mode
from rsclviz.model.config import TrainConfig
from rsclviz.train.cache import FeatureCache
from rsclviz.policy import load_policy
from rsclviz.train.data import TrainData
from rsclviz.train.trainer import train


@pytest.fixture(scope="module")
def setup(tmp_path_factory, data_and_backbone):
    return tmp_path_factory.mktemp("train"), *data_and_backbone


def tiny(**kw):
    return TrainConfig.for_size("tiny", **kw)


def eval_mse(run, data, cache_root):
    pol = load_policy(run)
    ds = open_dataset(data)
    td = TrainData.from_cache(ds, FeatureCache.open_or_build(ds, pol.backbone, cache_root), 16)
    b = td.batch(np.arange(len(td)))
    pred = pol.vla.predict(b["tokens"], b["state"], torch.Generator().manual_seed(0), normalized=True)
    truth = pol.vla.action_norm(b["actions"])
    m = b["valid"][..., None].float().expand_as(truth)
    mean = (truth * m).sum((0, 1)) / m.sum((0, 1))
    return float(((pred - truth) ** 2 * m).sum() / m.sum()), float(((truth - mean) ** 2 * m).sum() / m.sum())


def test_fm_loss_falls_and_tiny_model_overfits(setup):
    root, data, bb = setup
    s = train(data, bb, root / "overfit", tiny(rscl=False, steps=400, lr=3e-3, batch_size=16, log_every=20,
                                                 ckpt_every=400), progress=False)
    log = [json.loads(x) for x in (root / "overfit" / "metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["fm"] for r in log[:3]]), np.mean([r["fm"] for r in log[-3:]])
    assert last < 0.35 * first, (first, last)
    mse, var = eval_mse(root / "overfit", data, bb / "cache")
    assert mse < 0.3 * var, (mse, var)      # 4 Euler steps reproduce the demonstrations' chunks
    assert s["rscl"] is False and all(r["rscl"] is None for r in log)


def test_mean_std_action_norm_is_stored_with_the_weights(setup, tmp_path):
    root, data, bb = setup
    train(data, bb, tmp_path / "z", tiny(rscl=False, steps=2, action_norm="mean_std"), progress=False)
    pol = load_policy(tmp_path / "z")
    a = open_dataset(data).stats["action"]
    lo, hi = np.subtract(a["mean"], a["std"]), np.add(a["mean"], a["std"])
    assert np.allclose(pol.vla.action_norm.lo.numpy(), lo, atol=1e-6)
    assert np.allclose(pol.vla.action_norm.hi.numpy(), hi, atol=1e-6)
    assert json.loads((tmp_path / "z" / "config.json").read_text())["config"]["action_norm"] == "mean_std"
    with pytest.raises(RsclvizError, match="action_norm"):
        tiny(action_norm="quantile")


def test_run_outputs_checkpoints_and_resume(setup):
    root, data, bb = setup
    run = root / "run"
    s = train(data, bb, run, tiny(steps=4, ckpt_every=2), progress=False)
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2, 3, 4]
    rec = json.loads(lines[0])
    assert rec["lambda"] == 1.0 and rec["rscl"] > 0 and rec["loss"] == pytest.approx(rec["fm"] + rec["rscl"])
    assert 0 < rec["rscl_floor"] < rec["rscl"] and rec["rscl_floor"] <= np.log(16) + 1e-6
    assert (run / "loss_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest.json", "step-00000002",
                                                                       "step-00000004"]
    assert not [p for p in run.rglob("*") if ".tmp" in p.name]
    # regression: mkdtemp made the step directories 0700 and the rename kept that mode
    private = [p for p in run.rglob("*") if p.is_dir() and stat.S_IMODE(p.stat().st_mode) != umask_mode(True)]
    assert private == [], private
    assert (run / "backbone" / "backbone.safetensors").is_file()
    pol = load_policy(run)
    tokens = torch.randn(3, 12, 16)
    assert torch.allclose(pol.embed(tokens)["z"], s["vla"].embed(tokens)["z"])
    ds = open_dataset(data)
    e = {layer: checkpoint_bundle(run, ds, layer=layer, stride=4) for layer in ("adapter", "summary", "projector")}
    assert all(b.embeddings.shape == (20, 16) for b in e.values())
    w = e["summary"]
    assert list(w.frame[:10]) == [0, 4, 8, 12, 16, 20, 24, 28, 32, 36] and list(w.episode[9:11]) == [0, 1]
    c = FeatureCache.open_or_build(ds, pol.backbone, bb / "cache")
    direct = pol.embed(torch.from_numpy(np.asarray(c.tokens[[0, 4]])))   # the cached tokens give the same
    assert np.allclose(w.embeddings[:2], direct["w"].numpy(), atol=1e-5)
    assert np.allclose(e["adapter"].embeddings[:2], direct["h"].mean(dim=1).numpy(), atol=1e-5)
    assert np.allclose(e["projector"].embeddings[:2], direct["z"].numpy(), atol=1e-5)
    with pytest.raises(RsclvizError, match="pass `resume=True` to continue it"):
        train(data, bb, run, tiny(steps=4), progress=False)
    s2 = train(data, bb, run, tiny(), resume=True, resume_steps=6, progress=False)
    assert s2["resumed_from"] == 4 and s2["last"]["step"] == 6
    assert [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()] == list(range(1, 7))
    old = load_policy(run / "checkpoints" / "step-00000006")
    assert torch.allclose(old.embed(tokens)["h"], load_policy(run).embed(tokens)["h"])


def test_pickle_files_are_refused(setup, tmp_path):
    (tmp_path / "model.pt").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(RsclvizError, match="pickle"):
        load_policy(tmp_path / "model.pt")
    with pytest.raises(RsclvizError, match="pickle"):
        load_policy(tmp_path)
    (tmp_path / "weights.pkl").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(RsclvizError, match="pickle"):
        load_policy(tmp_path / "weights.pkl")


def test_feature_cache_hit_stale_corrupt(setup, tmp_path, make_dataset):
    root, data, bb_dir = setup
    from rsclviz.model.backbone import load_backbone
    ds, bb = open_dataset(data), load_backbone(bb_dir)
    c = FeatureCache.open_or_build(ds, bb, tmp_path)
    assert c.status == "built" and c.tokens.shape == (80, bb.num_tokens(2), bb.d)
    ep = ds.load_episode(1)
    imgs = np.stack([ep.images[k] for k in bb.cameras], axis=1)[:5]
    assert np.allclose(c.tokens[40:45], bb.encode(torch.from_numpy(imgs), [ep.task] * 5).tokens.numpy(), atol=1e-6)
    assert FeatureCache.open_or_build(ds, bb, tmp_path).status == "hit"
    tok = c.path / "tokens.npy"
    raw = bytearray(tok.read_bytes())
    raw[-7] ^= 0x55
    tok.write_bytes(bytes(raw))
    assert FeatureCache.open_or_build(ds, bb, tmp_path).status.startswith("rebuilt: tokens.npy checksum")
    with open(tok, "r+b") as f:
        f.truncate(tok.stat().st_size // 2)
    assert FeatureCache.open_or_build(ds, bb, tmp_path).status.startswith("rebuilt: tokens.npy")
    meta = json.loads((c.path / "meta.json").read_text())
    (c.path / "meta.json").write_text(json.dumps(meta | {"key": "0" * 64}))
    assert FeatureCache.open_or_build(ds, bb, tmp_path).status.startswith("rebuilt: stale")
    other = open_dataset(make_dataset(tmp_path / "other", seed=1))
    c2 = FeatureCache.open_or_build(other, bb, tmp_path)
    assert c2.status == "built" and c2.key != c.key
    td = TrainData.from_backbone(ds, bb, 16)                 # the re-encoding path gives the same tokens
    assert torch.allclose(td.batch(np.array([3, 50]))["tokens"],
                          torch.from_numpy(np.asarray(c.tokens[[3, 50]])), atol=1e-6)


def test_feature_cache_key_covers_the_backbone_config(setup, tmp_path):
    """Regression: the key held only the weights' sha256, so a backbone.json edited to another
    text_tokens (same weights, different tokens) hit the old cache and trained on stale tokens."""
    root, data, bb_dir = setup
    from rsclviz.model.backbone import load_backbone
    ds = open_dataset(data)
    c = FeatureCache.open_or_build(ds, load_backbone(bb_dir), tmp_path / "cache")
    edited = tmp_path / "bb"
    shutil.copytree(bb_dir, edited)
    meta = json.loads((edited / "backbone.json").read_text())
    meta["config"]["text_tokens"] += 2
    (edited / "backbone.json").write_text(json.dumps(meta))
    bb2 = load_backbone(edited)
    c2 = FeatureCache.open_or_build(ds, bb2, tmp_path / "cache")
    assert c2.status == "built" and c2.key != c.key
    assert c2.tokens.shape[1] == c.tokens.shape[1] + 2 == bb2.num_tokens(2)


@pytest.mark.parametrize("flags", [
    {"soft_target": "none"}, {"soft_target": "next_action"}, {"soft_target": "next_action_seq"},
    {"augmentation": "token"}, {"augmentation": "feature"}, {"augmentation": "span"},
    {"augmentation": "none"}, {"lambda_schedule": "constant", "lambda_init": 0.5},
    {"tau": 0.1, "beta": 0.5, "projection_dim": 8}, {"rscl_reduction": "sum"},
])
def test_ablation_flags_train(setup, flags, tmp_path):
    root, data, bb = setup
    s = train(data, bb, tmp_path / "run", tiny(steps=3, **flags), progress=False)
    log = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["fm"]) and np.isfinite(r["rscl"]) for r in log)
    if "lambda_schedule" in flags:
        assert [r["lambda"] for r in log] == [0.5, 0.5, 0.5]
    else:
        assert [r["lambda"] for r in log] == [1.0, 0.5, 0.0]
    if flags.get("soft_target") == "none" or flags.get("augmentation") == "none":
        assert log[0]["rscl"] > 0
    b = 16 if flags.get("rscl_reduction") == "sum" else 1  # tiny's batch: the summed objective
    assert all(abs(r["loss"] - (r["fm"] + r["lambda"] * b * r["rscl"])) < 1e-5 for r in log)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["config"] | flags == \
        json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert s["first"]["fm"] > 0


def test_cli_pretrain_and_train(setup, tmp_path, capsys):
    root, data, _ = setup
    assert main(["pretrain-backbone", "--data", str(data), "--out", str(tmp_path / "bb"), "--size", "tiny",
                 "--steps", "2", "--batch-size", "8"]) == 0
    assert json.loads((tmp_path / "bb" / "pretrain_summary.json").read_text())["steps"] == 2
    (tmp_path / "c.toml").write_text('size = "tiny"\naugmentation = "span"\n')
    args = ["train", "--data", str(data), "--backbone", str(tmp_path / "bb"), "--out", str(tmp_path / "run"),
            "--steps", "2", "--config", str(tmp_path / "c.toml"), "--no-progress", "--batch-size", "8"]
    assert main(args) == 0
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert (cfg["augmentation"], cfg["batch_size"], cfg["steps"], cfg["rscl"]) == ("span", 8, 2, True)
    capsys.readouterr()
    assert main(args) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(args[:7] + ["--resume", "--steps", "3", "--no-progress"]) == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["resumed_from"] == 2
    assert main(["train", "--data", str(data), "--backbone", str(tmp_path / "bb"), "--out", str(tmp_path / "r2"),
                 "--no-rscl", "--size", "tiny", "--steps", "1", "--no-progress"]) == 0
    assert json.loads((tmp_path / "r2" / "config.json").read_text())["config"]["rscl"] is False
    assert main(["train", "--data", str(data), "--backbone", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "r3"), "--size", "tiny"]) == 2


def test_train_with_hf_backbone(setup, tmp_path):
    transformers = pytest.importorskip("transformers")
    root, data, _ = setup
    cfg = transformers.SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                          num_attention_heads=2, image_size=32, patch_size=8)
    torch.manual_seed(0)
    transformers.SiglipVisionModel(cfg).save_pretrained(tmp_path / "siglip")
    s = train(data, tmp_path / "siglip", tmp_path / "run", tiny(steps=2), cache_dir=tmp_path / "cache",
              progress=False)
    assert s["cache"]["status"] == "built" and np.isfinite(s["last"]["fm"])
    pol = load_policy(tmp_path / "run")
    assert pol.backbone.kind == "hf" and pol.backbone.cameras == ["front", "wrist"]
    tokens = pol.encode(np.zeros((1, 2, 32, 32, 3), np.uint8), ["reach"])
    assert tokens.shape == (1, 8 + 2 * 16, 16) and pol.embed(tokens)["z"].shape == (1, 16)


def test_synthetic_dataset_reads_back(data_and_backbone):
    ds = open_dataset(data_and_backbone[0])
    assert ds.cameras == ["front", "wrist"] and ds.num_episodes == 2
    ep = ds.load_episode(1)
    assert ep.features["action"].shape == (40, 7) and ep.images["wrist"].shape == (40, 32, 32, 3)
    assert ds.stats["observation.state"]["min"] is not None
