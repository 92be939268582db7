"""Embedding extraction from a trained (tiny) checkpoint and through a forward hook."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rsclviz.bundle import Bundle
from rsclviz.cli import main
from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.extract import capture, checkpoint_bundle, reference_bundle
from rsclviz.model.config import TrainConfig
from rsclviz.policy import load_policy
from rsclviz.train.trainer import train


@pytest.fixture(scope="module")
def run(tmp_path_factory, make_dataset, make_backbone):
    root = tmp_path_factory.mktemp("extract")
    data = make_dataset(root / "data", episodes=4, length=20)
    bb = make_backbone(root / "bb", data)
    train(data, bb, root / "run", TrainConfig.for_size("tiny", steps=2), cache_dir=root / "cache",
          progress=False)
    return root, data


def test_layers_pools_and_provenance(run):
    root, data = run
    ds = open_dataset(data)
    pol = load_policy(root / "run")
    h = checkpoint_bundle(root / "run", ds, stride=5)
    assert h.n == 4 * 4 and np.array_equal(h.frame[:4], [0, 5, 10, 15])
    assert h.meta["layer"] == "adapter" and h.meta["pooling"] == "mean"
    assert h.meta["checkpoint_sha256"] and h.meta["dataset"] == str(data)
    assert (h.meta["rscl"], h.meta["rscl_reduction"], h.meta["perceived_objects"], h.meta["perceived_own_task"],
            h.meta["perceived_training"]) == (pol.config.rscl, "mean", False, False, "head")
    assert list(np.unique(h.scene)) == ["fam0", "fam1"] and h.task[4] == "open the door"
    # recompute sample 6 (episode 1, frame 10) by hand: encode -> adapter -> mean over tokens
    ep = ds.load_episode(1)
    img = np.stack([ep.images[c][[10]] for c in pol.backbone.cameras], axis=1)
    with torch.inference_mode():
        tokens = pol.encode(img, [ep.task])
        e = pol.embed(tokens)
    assert np.allclose(h.embeddings[6], e["h"].mean(dim=1)[0].numpy(), atol=1e-5)
    w = checkpoint_bundle(root / "run", ds, layer="adapter", pool="summary", stride=5)
    assert np.allclose(w.embeddings[6], e["w"][0].numpy(), atol=1e-5)
    z = checkpoint_bundle(root / "run", ds, layer="projector", stride=5)
    assert z.embeddings.shape[1] == e["z"].shape[1]
    bb = checkpoint_bundle(root / "run", ds, layer="backbone", pool="flatten", stride=5)
    assert np.allclose(bb.embeddings[6], tokens.reshape(1, -1)[0].numpy(), atol=1e-5)
    assert Bundle.load(h.save(root / "h.npz")).meta == h.meta


def test_provenance_paths_are_absolute_when_given_relative(run, monkeypatch):
    """A bundle (and an analyze report) read from another directory still names its checkpoint
    and dataset: relative paths are recorded as absolute ones (symlinks kept, not resolved)."""
    root, data = run
    (root / "named run").symlink_to(root / "run")
    monkeypatch.chdir(root)
    b = checkpoint_bundle("named run", open_dataset(data.name), stride=10)
    ref = reference_bundle(open_dataset(data.name), "proprio", stride=10)
    assert b.meta["checkpoint"] == str(root / "named run") and b.meta["name"] == "named run"
    assert b.meta["dataset"] == ref.meta["dataset"] == str(data)


def test_capture_by_forward_hook_on_any_module(run):
    root, data = run
    pol = load_policy(root / "run")
    ds = open_dataset(data)
    ep = ds.load_episode(0)
    img = np.stack([ep.images[c][:6] for c in pol.backbone.cameras], axis=1)
    tokens = pol.encode(img, [ep.task] * 6)
    pol.vla.train()
    out = capture(pol.vla, "adapter", [tokens[:3], tokens[3:]], run=lambda t: pol.vla.embed(t))
    assert pol.vla.training  # the module's mode is restored
    with torch.inference_mode():
        pol.vla.eval()
        assert torch.allclose(out, pol.vla.embed(tokens)["h"], atol=1e-6)
    with pytest.raises(RsclvizError, match="close matches: adapter"):
        capture(pol.vla, "adaptr", [tokens])


def test_extract_cli(run, capsys):
    root, data = run
    out = root / "cli.npz"
    assert main(["extract", str(root / "run"), "--data", str(data), "--out", str(out),
                 "--stride", "4", "--episodes", "0,2-3"]) == 0
    b = Bundle.load(out)
    assert sorted(np.unique(b.episode)) == [0, 2, 3]
    assert main(["extract", str(root / "run"), "--data", str(data), "--out", str(root / "x.npz"),
                 "--layer", "decoder"]) == 2
    assert "--layer must be one of" in capsys.readouterr().err
    (root / "weights.pt").write_bytes(b"\x80\x04")
    assert main(["extract", str(root / "weights.pt"), "--data", str(data), "--out", str(root / "x.npz")]) == 2
    assert not (root / "x.npz").exists()


def test_analyze_checkpoint_inputs_with_references(run, tmp_path, monkeypatch):
    import json

    monkeypatch.setenv("RSCLVIZ_CACHE", str(tmp_path / "cache"))
    root, data = run
    out = tmp_path / "rep"
    assert main(["analyze", str(root / "run"), "--data", str(data), "--out", str(out), "--stride", "2",
                 "--k-cknna", "5", "--k-knn", "3", "--n-perm", "10", "--n-boot", "50", "--no-figures"]) == 0
    rows = json.loads((out / "report.json").read_text())["representations"]
    assert [r["name"] for r in rows] == ["pre-trained backbone", "run", "ground-truth proprioceptive state"]
    assert rows[1]["meta"]["layer"] == "adapter" and rows[0]["meta"]["layer"] == "backbone"
    # --name renames the input's row only; the reference rows keep theirs
    out2 = tmp_path / "rep2"
    assert main(["analyze", str(root / "run"), "--data", str(data), "--out", str(out2), "--stride", "2",
                 "--k-cknna", "5", "--k-knn", "3", "--n-perm", "10", "--n-boot", "50", "--no-figures",
                 "--name", "action-only"]) == 0
    rows2 = json.loads((out2 / "report.json").read_text())["representations"]
    assert [r["name"] for r in rows2] == ["pre-trained backbone", "action-only", "ground-truth proprioceptive state"]
    assert rows2[1]["cknna"]["value"] == rows[1]["cknna"]["value"]


def test_analyze_input_errors(run, tmp_path, capsys):
    root, data = run
    assert main(["analyze", str(root / "run"), "--out", str(tmp_path / "r")]) == 2
    assert "needs --data" in capsys.readouterr().err
    assert main(["analyze", str(root / "h.npz") if (root / "h.npz").exists() else str(root / "run"),
                 "--data", str(data), "--references", "vlm", "--out", str(tmp_path / "r")]) == 2
    assert "--references" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
