"""The wrist view's object estimates (`rsclviz.model.wrist`, `TrainConfig.perceived_wrist`): the
camera geometry against MuJoCo's own projection, the keypoints recovered from the keypoint token,
the fitted read-outs, the blend with the grounding head, and the option's refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rsclviz.errors import RsclvizError
from rsclviz.model.config import TrainConfig
from rsclviz.model.wrist import TRUST_RADIUS, WristReadout, rotation_from_6d, trust, unproject
from rsclviz.sim.annotated import LABEL_DIM, label_slices


def test_the_wrist_camera_chain_inverts_mujocos_projection():
    """A world point seen by the wrist camera at (u, v, depth) (SceneView.project, MuJoCo's camera
    pose) comes back from unproject -> the camera's mount on the hand -> the state's TCP pose."""
    from rsclviz.sim.arm import wrist_camera_mount
    from rsclviz.sim.env import TaskEnv

    rot_ch, offset, tan_half = wrist_camera_mount()
    env = TaskEnv("reach", 1, 3, 7, image_size=16)
    obs = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):   # away from the home pose (a rotated hand)
        a = np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.3, 0.3, 3), [0.5]])
        obs = env.step(a)
    env.view.set_qpos(env.data.qpos)
    state = torch.as_tensor(obs["state"], dtype=torch.float64)[None]
    R = rotation_from_6d(state[:, 3:9])[0]
    in_tcp = np.array([[0.01, -0.02, 0.12], [0.0, 0.0, 0.2], [-0.03, 0.04, 0.08]])   # ahead of the fingers
    points = obs["state"][:3][None] + in_tcp @ R.numpy().T
    uvd = env.view.project(points)[env.view.cameras.index("wrist")]
    env.close()
    assert (uvd[:, 2] > 0).all() and ((uvd[:, :2] > 0) & (uvd[:, :2] < 1)).all()
    p_cam = unproject(torch.from_numpy(uvd[:, :2]), torch.from_numpy(uvd[:, 2]), tan_half)
    hand = p_cam @ torch.from_numpy(rot_ch).T + torch.from_numpy(offset)
    world = state[0, :3] + hand @ R.T
    np.testing.assert_allclose(world.numpy(), points, atol=1e-6)


def test_rotation_from_6d_is_gram_schmidt_of_the_two_columns():
    from rsclviz.sim.geometry import rot_from_6d

    v = torch.randn(5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    R = rotation_from_6d(v)
    for i in range(5):
        np.testing.assert_allclose(R[i].numpy(), rot_from_6d(v[i].numpy()), atol=1e-12)
    torch.testing.assert_close(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(5, 3, 3))


@pytest.fixture(scope="module")
def keypoint_backbone():
    """An untrained native backbone with 4 keypoints and three views (the layout of the paper's)."""
    from rsclviz.model.backbone import Backbone, BackboneConfig

    torch.manual_seed(0)
    cfg = BackboneConfig.for_size("tiny", keypoints=4, cameras=["left_shoulder", "right_shoulder", "wrist"])
    return Backbone(cfg).eval()


def _head(k: int, n_in: int, seed: int = 0) -> dict[str, torch.Tensor]:
    from rsclviz.sim.arm import wrist_camera_mount

    g = torch.Generator().manual_seed(seed)
    rot, offset, tan_half = wrist_camera_mount()
    return {"depth_weight": torch.randn(k, n_in, generator=g) * 1e-3, "depth_bias": torch.full((k,), np.log(0.05)),
            "seen_weight": torch.randn(k, n_in, generator=g) * 1e-3, "seen_bias": torch.zeros(k),
            "cam_rot": torch.as_tensor(rot, dtype=torch.float32), "cam_offset": torch.as_tensor(offset, dtype=torch.float32),
            "tan_half": torch.tensor([tan_half], dtype=torch.float32)}


def test_the_keypoints_come_back_exactly_from_the_keypoint_token(keypoint_backbone):
    """The wrist view's keypoint token is a linear layer of its keypoints' coordinates; the readout
    undoes it (pseudo-inverse) and gets the soft-argmax of the view's score maps back."""
    from rsclviz.model.backbone import preprocess, spatial_soft_argmax

    bb = keypoint_backbone
    imgs = torch.randint(0, 256, (3, 3, 32, 32, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    tokens = bb.encode(imgs, ["reach the target"] * 3).tokens
    _, slices = bb.layout(3)
    kp = bb.encoder.kp_token
    wr = WristReadout.from_head(_head(4, (slices[2][1] - slices[2][0]) * bb.d), kp.weight, kp.bias, slices[2],
                                bb.num_tokens(3), bb.d)
    x = preprocess(imgs[:, 2], bb.cfg.image_size)
    with torch.no_grad():
        _, logits = bb.encoder.features(x)
        want = (spatial_soft_argmax(logits) + 1) / 2
    torch.testing.assert_close(wr.keypoints(tokens), want, atol=1e-4, rtol=1e-4)


def test_fit_wrist_head_recovers_a_linear_log_depth_and_folds_its_scaling():
    from rsclviz.train.wrist_head import fit_wrist_head

    rng = np.random.default_rng(0)
    n, d, k = 600, 12, 2
    x = rng.normal(size=(n, d)) * rng.uniform(0.5, 5, d) + rng.normal(size=d)
    logd = x[:, :k] * 0.05 + np.log(0.2)
    uv = np.full((n, k, 2), 0.5)
    uv[:, :, 0] = np.where(x[:, [2, 3]] > np.median(x[:, [2, 3]], 0), 0.5, 1.7)   # in view <-> feature 2 / 3 high
    pixels = np.concatenate([uv, np.exp(logd)[..., None]], -1)
    head = fit_wrist_head(x, pixels, np.ones((n, k), bool), np.eye(3), np.zeros(3), 1.0)
    pred = (torch.from_numpy(x).float() @ head["depth_weight"].T + head["depth_bias"]).numpy()
    # folding the standardisation into the weights changes nothing: sklearn's own pipeline, fitted
    # on the in-view rows of object 0, predicts the same
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from rsclviz.train.wrist_head import RIDGE_ALPHA, in_view

    vis0 = in_view(pixels[:, 0])
    scaler = StandardScaler().fit(x)   # the fit standardises over every frame
    ridge = Ridge(alpha=RIDGE_ALPHA).fit(scaler.transform(x[vis0]), logd[vis0, 0])
    np.testing.assert_allclose(pred[:, 0], ridge.predict(scaler.transform(x)), atol=1e-4)
    for j in range(k):   # and it follows the true log depth (shrunk a little by the ridge)
        assert np.corrcoef(pred[:, j], logd[:, j])[0, 1] > 0.99
    seen = torch.sigmoid(torch.from_numpy(x).float() @ head["seen_weight"].T + head["seen_bias"]).numpy()
    assert ((seen > 0.5) == (uv[:, :, 0] < 1)).mean() > 0.95
    with pytest.raises(RsclvizError, match="need >= 10 of each"):
        fit_wrist_head(x[:5], pixels[:5], np.ones((5, k), bool), np.eye(3), np.zeros(3), 1.0)


class _Fixed(torch.nn.Module):
    """A stand-in wrist part returning fixed estimates [K, 3] and P(in view) [K]."""

    def __init__(self, near, seen):
        super().__init__()
        self.near, self.seen, self.n_objects = torch.as_tensor(near), torch.as_tensor(seen), len(near)

    def forward(self, tokens, state):
        b = len(tokens)
        return self.near.expand(b, -1, -1), self.seen.expand(b, -1)


def test_the_blend_takes_the_wrist_estimate_where_it_sees_the_object_near():
    from rsclviz.model.readout import ObjectReadout
    from rsclviz.sim.annotated import LABELS

    n, sl, d = 20, (4, 20), 8
    tcp_dim = torch.cat([torch.arange(k) for _, _, k in LABELS])
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(LABEL_DIM, 16 * d, generator=g) * 0.01, torch.randn(LABEL_DIM, generator=g) * 0.01,
            torch.zeros(LABEL_DIM), 1.0, n, sl, d, tcp_dim)
    plain = ObjectReadout.from_head(*args)
    near = torch.tensor([[0.01, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.01]])
    seen = torch.tensor([1.0, 1.0, 0.0, 1.0])   # cube far (0.3 m), place target out of view
    fused = ObjectReadout.from_head(*args)
    fused.wrist = _Fixed(near, seen)
    tokens, state = torch.randn(3, n, d, generator=g), torch.randn(3, 10, generator=g)
    head, out = plain(tokens, state), fused(tokens, state)
    w = trust(near[None], seen[None])[0]
    assert w[0] > 0.99 and w[1] < 1e-9 and w[2] == 0 and w[3] > 0.99
    for j, (name, s) in enumerate(label_slices().items()):
        want = head[:, s] + w[j] * (near[j, : s.stop - s.start] - head[:, s])
        torch.testing.assert_close(out[:, s], want)
    torch.testing.assert_close(out[:, label_slices()["cube"]], head[:, label_slices()["cube"]])
    assert float(trust(torch.tensor([[[TRUST_RADIUS, 0, 0]]]), torch.ones(1, 1))) == pytest.approx(0.5)


def test_perceived_wrist_needs_perceived_objects():
    with pytest.raises(RsclvizError, match="perceived_wrist refines the perceived objects' input"):
        TrainConfig.for_size("tiny", perceived_wrist=True)


@pytest.fixture(scope="module")
def located(tmp_path_factory):
    """Three generated episodes and a tiny grounding backbone with located keypoints (too few
    annotated frames to fit a wrist head: the test writes one)."""
    from rsclviz.sim.generate import generate
    from rsclviz.sim.plan import make_args
    from rsclviz.train.pretrain import pretrain_backbone

    root = tmp_path_factory.mktemp("wrist")
    data = root / "data"
    generate(data, make_args(preset=None, episodes=3, tasks="reach,open_door,pick_place", families="0",
                             image_size=16, seed=0, replay_from=None, expert="feedback"),
             workers=1, progress=False)
    s = pretrain_backbone(data, root / "bb", size="tiny", steps=2, batch_size=16, scenes=6, objective="grounding",
                          keypoints=4, locate=1.0, workers=1, progress=False)
    return data, root / "bb", s


def test_a_perceived_wrist_model_trains_reloads_and_refuses_a_backbone_without_the_head(located, tmp_path):
    from rsclviz.model.backbone import load_backbone
    from rsclviz.policy import load_policy
    from rsclviz.train.trainer import train
    from rsclviz.train.wrist_head import WRIST_HEAD, save_wrist_head

    data, bb_dir, summary = located
    assert "not fitted" in summary["wrist_head"] and not (bb_dir / WRIST_HEAD).exists()
    cfg = TrainConfig.for_size("tiny", steps=2, batch_size=8, perceived_objects=True, perceived_wrist=True,
                               perceived_own_task=True, rscl=False, ckpt_every=2)
    with pytest.raises(RsclvizError, match="perceived_wrist needs .*wrist_head.safetensors"):
        train(data, bb_dir, tmp_path / "none", cfg, progress=False)
    assert not (tmp_path / "none" / "model.safetensors").exists()
    bb = load_backbone(bb_dir)
    _, slices = bb.layout(3)
    head = _head(4, (slices[2][1] - slices[2][0]) * bb.d)
    head["seen_bias"] += 10.0   # always "in view", 5 cm away: the blend takes it
    save_wrist_head(head, bb_dir / WRIST_HEAD, backbone_sha256="0" * 64)
    with pytest.raises(RsclvizError, match="fitted on other backbone weights"):
        train(data, bb_dir, tmp_path / "other", cfg, progress=False)
    save_wrist_head(head, bb_dir / WRIST_HEAD, backbone_sha256=bb.fingerprint)
    try:
        s = train(data, bb_dir, tmp_path / "run", cfg, progress=False)
        info = json.loads((tmp_path / "run" / "config.json").read_text())
        assert info["model"]["readout"]["wrist"] == {"slice": list(slices[2]), "objects": 4}
        pol = load_policy(tmp_path / "run")
        assert pol.vla.readout.wrist is not None
        for name in ("depth_weight", "seen_bias", "kp_inverse", "cam_rot"):
            torch.testing.assert_close(getattr(pol.vla.readout.wrist, name), getattr(s["vla"].readout.wrist, name))
        from rsclviz.datasets.reader import open_dataset
        ds = open_dataset(data)
        e = ds.load_episode(ds.episode_indices[0], images=True)
        imgs = np.stack([e.images[c][:2] for c in pol.backbone.cameras], 1)
        st = torch.from_numpy(np.array(e.features["observation.state"][:2], np.float32))
        tokens = pol.encode(imgs, [e.task] * 2)
        with torch.no_grad():
            rel = pol.vla.readout(tokens, st)
            near, seen = pol.vla.readout.wrist(tokens, st)
        assert (seen > 0.99).all() and (near.norm(dim=-1) < 0.3).all()
        w = trust(near, seen)
        obj = pol.vla.readout.objects()
        head_rel = pol.vla.readout.positions(tokens) - st[:, pol.vla.readout.tcp_dim]
        torch.testing.assert_close(rel, head_rel + w[:, obj] * (near[:, obj, pol.vla.readout.tcp_dim] - head_rel))
        # a config that disowns the weights' wrist part is refused
        cpath = tmp_path / "run" / "config.json"
        info = json.loads(cpath.read_text())
        info["config"]["perceived_wrist"] = False
        cpath.write_text(json.dumps(info))
        with pytest.raises(RsclvizError, match="perceived_wrist is False but the model has a wrist readout"):
            load_policy(tmp_path / "run")
    finally:
        (bb_dir / WRIST_HEAD).unlink()


def test_grounding_pretraining_fits_and_reports_the_wrist_head(tmp_path):
    """Enough annotated scenes that every object is in and out of the wrist view: the head is
    written next to the backbone with its held-out camera-frame errors."""
    from rsclviz.sim.generate import generate
    from rsclviz.sim.plan import make_args
    from rsclviz.train.pretrain import pretrain_backbone
    from rsclviz.train.wrist_head import WRIST_HEAD, load_wrist_head

    data = tmp_path / "data"
    generate(data, make_args(preset=None, episodes=3, tasks="reach,open_door,pick_place", families="0",
                             image_size=16, seed=0, replay_from=None, expert="feedback"),
             workers=1, progress=False)
    s = pretrain_backbone(data, tmp_path / "bb", size="tiny", steps=2, batch_size=16, scenes=240,
                          objective="grounding", keypoints=4, locate=1.0, own_arm=0.5, workers=1, progress=False)
    head, meta = load_wrist_head(tmp_path / "bb" / WRIST_HEAD)
    assert meta["view"] == "wrist" and len(meta["backbone_sha256"]) == 64
    assert head["depth_weight"].shape[0] == 4
    assert set(s["heldout_wrist"]) <= set(label_slices()) and s["heldout_wrist"]
    for row in s["heldout_wrist"].values():
        assert row["wrist_cm"] > 0 and 0 <= row["seen_accuracy"] <= 1
