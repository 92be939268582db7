"""The compact VLA: shapes, frozen backbone, flow matching, normalisation, config, HF backbone."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rsclviz.errors import RsclvizError
from rsclviz.model.backbone import Backbone, BackboneConfig, load_backbone, save_backbone
from rsclviz.model.config import TrainConfig
from rsclviz.model.flow import euler_sample, interpolate, sample_time, time_bucket
from rsclviz.model.normalize import MinMax
from rsclviz.model.vla import VLA


def tiny_vla(d_cond=16, **kw):
    cfg = TrainConfig.for_size("tiny", **kw)
    return VLA(cfg, d_cond, torch.full((10,), -1.0), torch.ones(10), torch.full((7,), -2.0), torch.full((7,), 2.0))


def test_small_size_parameter_count_and_tiny_shapes():
    cfg = TrainConfig.for_size("small")
    counts = VLA(cfg, 128, torch.zeros(10), torch.ones(10), torch.zeros(7), torch.ones(7)).param_counts()
    assert 5e6 <= counts["total"] <= 10e6 and cfg.d_model == 256
    vla = tiny_vla()
    tokens = torch.randn(3, 12, 16)
    out = vla.embed(tokens)
    assert out["h"].shape == (3, 12, 16) and out["w"].shape == (3, 16)
    assert out["z"].shape == (3, vla.cfg.projection_dim)
    assert torch.allclose(vla.adapter.summarize(tokens), out["w"], atol=1e-5)
    v = vla.velocity(out["h"], torch.zeros(3, 10), torch.zeros(3, 16, 7), torch.tensor([0, 500, 999]))
    assert v.shape == (3, 16, 7)
    act = vla.predict(tokens, torch.zeros(3, 10), torch.Generator().manual_seed(0))
    assert act.shape == (3, 16, 7) and torch.isfinite(act).all()


def test_backbone_layout_and_no_gradient_reaches_it():
    cfg = BackboneConfig.for_size("tiny", cameras=["a", "b", "c"])
    bb = Backbone(cfg)
    from rsclviz.model.backbone import freeze
    freeze(bb)
    images = torch.randint(0, 255, (2, 3, 40, 40, 3), dtype=torch.uint8)
    out = bb.encode(images, ["pick up the cube", "open"])
    k = cfg.grid ** 2
    assert out.tokens.shape == (2, cfg.text_tokens + 3 * k, cfg.d)
    assert out.text_slice == (0, cfg.text_tokens)
    assert out.view_slices == [(cfg.text_tokens + v * k, cfg.text_tokens + (v + 1) * k) for v in range(3)]
    assert not out.tokens.requires_grad
    vla = tiny_vla(d_cond=cfg.d)
    e = vla.embed(out.tokens)
    loss = vla.flow_loss(e["h"], torch.zeros(2, 10), torch.zeros(2, 16, 7), torch.randn(2, 16, 7),
                         torch.tensor([0.3, 0.7])) + e["z"].sum()
    loss.backward()
    assert all(not p.requires_grad and p.grad is None for p in bb.parameters())
    assert all(p.grad is not None for p in vla.adapter.parameters())


def test_backbone_save_load_roundtrip_and_corruption(tmp_path):
    bb = Backbone(BackboneConfig.for_size("tiny", cameras=["x"]))
    save_backbone(bb, tmp_path / "bb")
    again = load_backbone(tmp_path / "bb")
    img = torch.randint(0, 255, (1, 1, 32, 32, 3), dtype=torch.uint8)
    assert torch.equal(bb.encode(img, ["go"]).tokens, again.encode(img, ["go"]).tokens)
    assert again.fingerprint == bb.fingerprint and again.cameras == ["x"]
    w = tmp_path / "bb" / "backbone.safetensors"
    data = bytearray(w.read_bytes())
    data[-5] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(RsclvizError, match="sha256"):
        load_backbone(tmp_path / "bb")
    (tmp_path / "old.pt").write_bytes(b"\x80\x04")
    with pytest.raises(RsclvizError, match="pickle"):
        load_backbone(tmp_path / "old.pt")


def test_coordconv_backbone_sees_where_a_uniform_image_is_not_uniform(tmp_path):
    """coords=True appends x, y planes: tokens of a uniform image then differ between grid cells
    (without them only the zero padding at the border tells the cells apart); a saved config
    keeps the flag, and one written before the flag existed loads as coords=False."""
    import json

    plain = Backbone(BackboneConfig.for_size("tiny", cameras=["x"], channels=(8,), grid=4))
    coord = Backbone(BackboneConfig.for_size("tiny", cameras=["x"], channels=(8,), grid=4, coords=True))
    assert coord.encoder.net[0].in_channels == 5 and plain.encoder.net[0].in_channels == 3
    img = torch.full((1, 1, 32, 32, 3), 128, dtype=torch.uint8)
    spread = {}
    for name, bb in (("plain", plain), ("coord", coord)):
        with torch.no_grad():
            f = bb.encode_views(img[:, 0])[0]      # [16, d]: cells of a 4 x 4 grid
        inner = f.reshape(4, 4, -1)[1:3, 1:3].reshape(4, -1)  # cells that touch no border
        spread[name] = float((inner - inner[0]).abs().max())
    assert spread["plain"] < 1e-6 < 1e-3 < spread["coord"]
    save_backbone(coord, tmp_path / "c")
    assert load_backbone(tmp_path / "c").cfg.coords is True
    save_backbone(plain, tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "backbone.json").read_text())
    del meta["config"]["coords"]
    (tmp_path / "p" / "backbone.json").write_text(json.dumps(meta))
    assert load_backbone(tmp_path / "p").cfg.coords is False
    with pytest.raises(RsclvizError, match="coords must be true or false"):
        BackboneConfig.for_size("tiny", coords="yes")


def test_spatial_soft_argmax_closed_forms():
    from rsclviz.model.backbone import spatial_soft_argmax

    one = torch.full((1, 1, 4, 8), -1e4)
    one[0, 0, 1, 6] = 0.0                                   # row 1, column 6 of a 4 x 8 map
    np.testing.assert_allclose(spatial_soft_argmax(one, torch.tensor(1.0))[0, 0], [(6.5 / 8) * 2 - 1, (1.5 / 4) * 2 - 1])
    flat = spatial_soft_argmax(torch.zeros(2, 3, 5, 5), torch.tensor(1.0))
    assert torch.allclose(flat, torch.zeros(2, 3, 2), atol=1e-7)  # uniform: the image centre
    two = torch.full((1, 1, 4, 4), -1e4)
    two[0, 0, 0, 0] = two[0, 0, 3, 3] = 0.0                 # two equal peaks: their midpoint
    assert torch.allclose(spatial_soft_argmax(two, torch.tensor(1.0)), torch.zeros(1, 1, 2), atol=1e-6)
    # sub-cell: moving the logits' bump by one pixel moves the keypoint by one pixel (2 / w)
    x = torch.arange(16.0)
    bump = lambda c: -((x[None, :] - c) ** 2 + (x[:, None] - 7) ** 2)[None, None] / 4  # noqa: E731
    a, b = (spatial_soft_argmax(bump(c), torch.tensor(1.0))[0, 0] for c in (5.3, 6.3))
    assert torch.allclose(b - a, torch.tensor([2 / 16, 0.0]), atol=1e-5)


def test_keypoint_token_layout_save_load_and_old_configs(tmp_path):
    """keypoints=K adds one token per view (last in the view) and K score maps; without it the
    weights are exactly the old backbone's, and a config written before the field loads as 0."""
    import json

    kp = Backbone(BackboneConfig.for_size("tiny", cameras=["a", "b"], keypoints=3))
    plain = Backbone(BackboneConfig.for_size("tiny", cameras=["a", "b"]))
    assert kp.cfg.tokens_per_view() == plain.cfg.tokens_per_view() + 1
    extra = set(kp.state_dict()) - set(plain.state_dict())
    assert {k.split(".")[1] for k in extra} == {"kp_net", "kp_context", "kp_log_temperature", "kp_token"}
    assert kp.encoder.kp_net[-1].out_channels == 3
    assert not any("kp_" in k for k in plain.state_dict())
    img = torch.randint(0, 256, (2, 2, 32, 32, 3), dtype=torch.uint8)
    out = kp.encode(img, ["open the door", "reach"])
    assert out.tokens.shape[1] == kp.num_tokens(2) and out.view_slices[1][1] == out.tokens.shape[1]
    assert [b - a for a, b in out.view_slices] == [kp.cfg.tokens_per_view()] * 2
    save_backbone(kp, tmp_path / "k")
    again = load_backbone(tmp_path / "k")
    assert again.cfg.keypoints == 3
    assert torch.equal(again.encode(img, ["open the door", "reach"]).tokens, out.tokens)
    save_backbone(plain, tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "backbone.json").read_text())
    del meta["config"]["keypoints"]
    (tmp_path / "p" / "backbone.json").write_text(json.dumps(meta))
    assert load_backbone(tmp_path / "p").cfg.keypoints == 0
    with pytest.raises(RsclvizError, match="keypoints must be"):
        BackboneConfig.for_size("tiny", keypoints=-1)


def test_fused_token_is_last_reads_every_view_and_keeps_its_camera_order(tmp_path):
    """fuse adds one token after the views: it changes when any view changes, while each view's
    own tokens depend on that view only; saved and loaded it is the same; it refuses another
    camera order, and needs keypoints."""
    bb = Backbone(BackboneConfig.for_size("tiny", cameras=["a", "b"], keypoints=4, fuse=True))
    g = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (2, 2, 32, 32, 3), dtype=torch.uint8, generator=g)
    out = bb.encode(img, ["reach", "reach"])
    assert out.tokens.shape[1] == bb.num_tokens(2) == bb.cfg.text_tokens + 2 * bb.cfg.tokens_per_view() + 1
    assert out.view_slices[-1][1] == out.tokens.shape[1] - 1           # the fused token is last
    other = img.clone()
    other[:, 1] = torch.randint(0, 256, other[:, 1].shape, dtype=torch.uint8, generator=g)
    out2 = bb.encode(other, ["reach", "reach"])
    (s0, e0), (s1, e1) = out.view_slices
    assert torch.equal(out.tokens[:, s0:e0], out2.tokens[:, s0:e0])     # view 0 untouched
    assert not torch.allclose(out.tokens[:, s1:e1], out2.tokens[:, s1:e1])
    assert not torch.allclose(out.tokens[:, -1], out2.tokens[:, -1])    # the fused token reads view 1
    save_backbone(bb, tmp_path / "f")
    again = load_backbone(tmp_path / "f")
    assert again.cfg.fuse and torch.equal(again.encode(img, ["reach", "reach"]).tokens, out.tokens)
    again.set_cameras(["a", "b"])
    with pytest.raises(RsclvizError, match="fuses the views"):
        again.set_cameras(["b", "a"])
    with pytest.raises(RsclvizError, match="fuse reads the views' keypoints"):
        BackboneConfig.for_size("tiny", cameras=["a"], fuse=True)


def test_backbone_weights_error_without_a_message_is_one_line(tmp_path, monkeypatch):
    """Regression: the message was str(e).splitlines()[0], an IndexError for an exception with
    an empty message; multi-line messages are joined on one line."""
    import torch.nn as nn

    bb = Backbone(BackboneConfig.for_size("tiny", cameras=["x"]))
    save_backbone(bb, tmp_path / "bb")
    w = tmp_path / "bb" / "backbone.safetensors"
    for text, want in (("", "()"), ("size mismatch\n\tfor a.weight", "(size mismatch for a.weight)")):
        def boom(self, *a, text=text, **k):
            raise RuntimeError(text)

        monkeypatch.setattr(nn.Module, "load_state_dict", boom)
        with pytest.raises(RsclvizError) as e:
            load_backbone(tmp_path / "bb")
        assert str(e.value) == f"{w}: cannot load backbone weights {want}"


def test_pretraining_frames_are_strided_to_fit_the_memory_budget(tmp_path, make_dataset):
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.train.pretrain import _load_frames, pretrain_backbone

    data = make_dataset(tmp_path / "data", episodes=2, length=40, size=32)  # 2 cameras, 32x32
    ds = open_dataset(data)
    frames = _load_frames(ds, ds.cameras, 3)
    ep = ds.load_episode(1, images=True)
    assert frames.shape == (2 * 2 * 14, 32, 32, 3)          # ceil(40 / 3) frames per camera
    assert torch.equal(frames[-14:], torch.from_numpy(ep.images[ds.cameras[1]][::3]))
    per_step = 2 * 32 * 32 * 3
    s = pretrain_backbone(data, tmp_path / "bb", size="tiny", steps=1, batch_size=4, progress=False,
                          max_frame_bytes=20 * per_step)  # 80 time steps -> 20 fit at stride 4
    assert s["frame_stride"] == 4 and s["frames"] == 2 * 2 * 10
    s = pretrain_backbone(data, tmp_path / "bb2", size="tiny", steps=1, batch_size=4, progress=False)
    assert s["frame_stride"] == 1 and s["frames"] == 2 * 2 * 40
    with pytest.raises(RsclvizError, match="even one frame per episode"):
        pretrain_backbone(data, tmp_path / "bb3", size="tiny", steps=1, progress=False, max_frame_bytes=per_step)


def test_episode_positives_pair_frames_of_one_episode_and_camera(tmp_path, make_dataset):
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.model.backbone import META, load_backbone
    from rsclviz.train.pretrain import _frame_groups, _load_frames, episode_partners, pretrain_backbone

    data = make_dataset(tmp_path / "data", episodes=3, length=20, size=32)   # 2 cameras
    ds = open_dataset(data)
    frames, runs = _load_frames(ds, ds.cameras, 3), _frame_groups(ds, ds.cameras, 3)
    assert runs.tolist() == [[7 * k, 7] for k in range(6)]                # ceil(20 / 3) per run
    ep = ds.load_episode(2, images=True)
    for c, (start, n) in zip(ds.cameras, runs[4:].tolist()):             # episode 2, both cameras
        assert torch.equal(frames[start:start + n], torch.from_numpy(ep.images[c][::3]))
    run_of = torch.repeat_interleave(torch.arange(len(runs)), runs[:, 1])
    idx = torch.arange(len(frames)).repeat(200)
    other = episode_partners(idx, runs, run_of, torch.Generator().manual_seed(0))
    assert torch.equal(run_of[other], run_of[idx])                         # never another run
    hits = torch.zeros(len(frames), len(frames)).index_put_((idx, other), torch.ones(len(idx)), accumulate=True)
    same = run_of[:, None] == run_of[None, :]
    assert (hits[same] > 0).all() and (hits[~same] == 0).all()             # every row of the run drawn
    assert 200 / 7 * 0.5 < hits[same].min() and hits[same].max() < 200 / 7 * 1.7

    s = pretrain_backbone(data, tmp_path / "bb", size="tiny", steps=2, batch_size=4, progress=False,
                          positives="episode")
    assert s["positives"] == "episode" and load_backbone(tmp_path / "bb").cfg.positives == "episode"
    with pytest.raises(RsclvizError, match="positives must be one of frame, episode"):
        pretrain_backbone(data, tmp_path / "bb2", size="tiny", steps=1, progress=False, positives="time")
    # a backbone saved before the field existed was pre-trained with frame positives
    meta = json.loads((tmp_path / "bb" / META).read_text())
    del meta["config"]["positives"]
    (tmp_path / "bb" / META).write_text(json.dumps(meta))
    assert load_backbone(tmp_path / "bb").cfg.positives == "frame"


def test_flow_matching_formulas():
    rng = np.random.default_rng(0)
    s = sample_time(200000, rng)
    assert float(s.max()) <= 1.0 and float(s.min()) > -0.002
    assert float(s.mean()) == pytest.approx((0.999 - 0.6) / 0.999, abs=3e-3)   # E[Beta(1.5, 1)] = 0.6
    assert time_bucket(torch.tensor([0.0, 0.5, 0.9999, 1.0, -0.001])).tolist() == [0, 500, 999, 999, 0]
    a, n = torch.randn(4, 16, 7), torch.randn(4, 16, 7)
    x, target = interpolate(a, n, torch.tensor([0.0, 1.0, 0.25, 0.5]))
    assert torch.allclose(x[0], n[0]) and torch.allclose(x[1], a[1])
    assert torch.allclose(x[2], 0.75 * n[2] + 0.25 * a[2]) and torch.allclose(target, a - n)
    calls = []
    out = euler_sample(lambda xx, b: calls.append(b.tolist()) or (a - n), n, steps=4)
    assert torch.allclose(out, a, atol=1e-5)                       # exact velocity -> exact actions
    assert [c[0] for c in calls] == [0, 250, 500, 750]


def test_minmax_normalisation():
    norm = MinMax(torch.tensor([0.0, -2.0, 5.0]), torch.tensor([1.0, 2.0, 5.0]))
    x = torch.tensor([[0.0, -2.0, 5.0], [1.0, 2.0, 5.0], [0.5, 0.0, 5.0]])
    y = norm(x)
    assert torch.allclose(y, torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]))
    assert torch.allclose(norm.inverse(y), x)
    with pytest.raises(RsclvizError):
        MinMax.from_stats({"mean": [0]}, "action")


def test_mean_std_normalisation_is_the_z_score():
    rng = np.random.default_rng(0)
    x = torch.tensor(rng.normal([0.01, -2.0, 0.3], [0.005, 3.0, 0.0], (500, 3)), dtype=torch.float32)
    stats = {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "min": x.min(0).values.tolist(),
             "max": x.max(0).values.tolist()}
    z = MinMax.from_mean_std(stats, "action")
    y = z(x)
    assert torch.allclose(y[:, :2], (x[:, :2] - x[:, :2].mean(0)) / x[:, :2].std(0), atol=1e-4)
    assert torch.equal(y[:, 2], torch.zeros(500))          # a constant dimension maps to 0
    assert torch.allclose(z.inverse(y)[:, :2], x[:, :2], atol=1e-6)
    with pytest.raises(RsclvizError, match="no mean/std"):
        MinMax.from_mean_std({"min": [0], "max": [1]}, "action")


def test_config_toml_and_errors(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('size = "tiny"\nsoft_target = "next_action_seq"\ntau = 0.1\n')
    cfg = TrainConfig.from_toml(p, steps=7)
    assert (cfg.size, cfg.soft_target, cfg.tau, cfg.steps, cfg.d_model) == ("tiny", "next_action_seq", 0.1, 7, 32)
    p.write_text("bogus = 1\n")
    with pytest.raises(RsclvizError, match="bogus"):
        TrainConfig.from_toml(p)
    with pytest.raises(RsclvizError, match="augmentation"):
        TrainConfig.for_size("tiny", augmentation="mixup")
    saved = TrainConfig.for_size("tiny").to_json()
    assert "extra" not in saved and TrainConfig.from_dict(saved) == TrainConfig.for_size("tiny")
    assert TrainConfig.from_dict(saved | {"extra": {}}) == TrainConfig.for_size("tiny")  # older runs' config.json


def test_hf_siglip_backbone_from_local_dir(tmp_path):
    transformers = pytest.importorskip("transformers")
    cfg = transformers.SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                                          num_attention_heads=2, image_size=32, patch_size=8)
    torch.manual_seed(0)
    transformers.SiglipVisionModel(cfg).save_pretrained(tmp_path / "siglip")
    bb = load_backbone(tmp_path / "siglip", cameras=["front", "wrist"])
    assert bb.kind == "hf" and bb.d == 32 and bb.cameras == ["front", "wrist"]
    images = torch.randint(0, 255, (2, 2, 48, 48, 3), dtype=torch.uint8)
    out = bb.encode(images, ["reach", "open the door"])
    assert out.tokens.shape == (2, 8 + 2 * 16, 32)
    assert out.view_slices == [(8, 24), (24, 40)]
    assert all(not p.requires_grad for p in bb.parameters())
    again = load_backbone(tmp_path / "siglip", cameras=["front", "wrist"])
    assert again.fingerprint == bb.fingerprint
    assert torch.allclose(again.encode(images, ["reach", "open the door"]).tokens, out.tokens)
