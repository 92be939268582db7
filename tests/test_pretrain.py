"""Backbone pre-training objectives (rsclviz.train.pretrain) and the annotated frames of the
grounding objective (rsclviz.sim.annotated)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rsclviz.errors import RsclvizError
from rsclviz.sim.annotated import LABEL_DIM, SEED_BASE, annotated_frames, label_slices, object_labels
from rsclviz.sim.plan import episode_seed
from rsclviz.sim.rollout import simulate


def _phase_rows(traj, names):
    T = len(traj.features["action"])
    starts = [p["start"] for p in traj.phases] + [T]
    return np.concatenate([np.arange(starts[k], starts[k + 1]) for k, p in enumerate(traj.phases)
                           if p["name"] in names])


@pytest.mark.parametrize("task,obj,phases,tol", [
    ("reach", "target", ("hold",), 0.02),                 # the TCP holds at the target
    ("pick_place", "cube", ("lift", "carry", "lower"), 0.03),   # the grasped cube moves with the TCP
    ("open_door", "handle", ("grasp",), 0.03),            # the TCP holds the handle (door angle from physics)
])
def test_object_labels_agree_with_where_the_expert_holds_the_gripper(task, obj, phases, tol):
    # two independent paths: the label (layout, cube pose, or handle kinematics at the simulated
    # door angle) and the TCP position the physics reports while the expert holds that object
    traj = simulate(task, seed=SEED_BASE + 11)
    y, m = object_labels(task, traj.layout, traj.features["observation.environment_state"])
    sl = label_slices()[obj]
    assert m[sl].all() and m.sum() == sum(m[s].sum() for n, s in label_slices().items()
                                             if n in {"reach": ("target",), "pick_place": ("cube", "place"),
                                                      "open_door": ("handle",)}[task])
    rows = _phase_rows(traj, phases)
    tcp = traj.features["observation.state"][rows, :3]
    err = np.linalg.norm(y[rows][:, sl] - tcp[:, :sl.stop - sl.start], axis=1)
    assert err.max() < tol, (task, err.max())


def test_the_pose_bank_is_kept_per_process_and_cannot_be_changed_through_a_caller():
    from rsclviz.sim.annotated import TASKS, pose_bank

    pose_bank.cache_clear()
    a = pose_bank("reach", 1, 0)
    assert pose_bank("reach", 1, 0) is a and pose_bank.cache_info().hits == 1
    assert pose_bank("reach", 1, 1) is not a
    with pytest.raises(ValueError, match="read-only"):
        a[0].joints[0] = 1.0
    # the same frames as the rollout it simulates, recomputed
    seed = int(np.random.SeedSequence([0, 0xBA4C, TASKS.index("reach")]).generate_state(1, np.uint32)[0])
    f = simulate("reach", SEED_BASE + seed).features
    assert np.array_equal(np.stack([p.joints for p in a]), f["observation.joints"])
    assert not a[0].moved


def test_annotated_frames_are_deterministic_and_outside_every_dataset_seed():
    a = annotated_frames(3, image_size=16, per_scene=3, per_view=1, bank_rollouts=1, workers=1)
    b = annotated_frames(3, image_size=16, per_scene=3, per_view=1, bank_rollouts=1, workers=2)  # 3 jobs
    assert np.array_equal(a.images, b.images) and np.array_equal(a.labels, b.labels)
    assert a.images.shape[1:] == (3, 16, 16, 3) and a.labels.shape[1] == LABEL_DIM == a.mask.shape[1]
    assert a.pixels.shape == (9, 3, 4, 3) and np.array_equal(a.pixels, b.pixels)
    # the shoulder cameras are fixed: a scene's static reach target projects to one place in them
    reach = a.pixels[a.episode == 0]
    assert np.allclose(reach[:, :2, 0], reach[0, :2, 0], atol=1e-6) and (reach[:, :2, 0, 2] > 0).all()
    assert sorted(set(a.episode)) == [0, 1, 2] and set(a.family) <= {0, 1, 2, 3}
    # one task per scene, round-robin: reach, pick_place, open_door
    assert [tuple(a.mask[a.episode == k][0].nonzero()[0]) for k in range(3)] == [(0, 1, 2), (3, 4, 5, 6, 7), (8, 9, 10)]
    assert list(a.task[::3]) == ["reach", "pick_place", "open_door"]
    # blocks of per_view scenes share one render model: same task, family and variant, new layouts
    c = annotated_frames(4, image_size=16, per_scene=1, per_view=2, bank_rollouts=1, workers=1)
    assert list(c.task) == ["reach", "reach", "pick_place", "pick_place"]
    assert not np.array_equal(c.labels[0], c.labels[1])
    # generated datasets draw 32-bit physics seeds
    assert max(episode_seed(s, i) for s in range(3) for i in range(200)) < SEED_BASE
    with pytest.raises(RsclvizError, match="need n_scenes"):
        annotated_frames(0)


def test_a_dead_render_worker_is_one_line(monkeypatch):
    """A worker that dies (out of memory, or spawn re-importing a script without a main guard)
    is a one-line error, not BrokenProcessPool's traceback."""
    from concurrent.futures.process import BrokenProcessPool

    import rsclviz.sim.annotated as annotated

    class DeadPool:
        def __init__(self, *a, **k):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def map(self, *a, **k):
            raise BrokenProcessPool("A process in the process pool was terminated abruptly")

    monkeypatch.setattr(annotated, "spawn_pool", DeadPool)
    with pytest.raises(RsclvizError, match="render worker process died") as e:
        annotated_frames(3, image_size=16, per_scene=1, per_view=1, bank_rollouts=1, workers=2)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("task", ["reach", "pick_place", "open_door"])
def test_relayout_draws_what_a_view_built_for_that_layout_draws(task):
    from rsclviz.sim.env import layout_rng
    from rsclviz.sim.scene_view import SceneView
    from rsclviz.sim.tasks import get_task

    t = get_task(task)
    a, b = (t.sample_layout(layout_rng(task, s)) for s in (1, 2))
    joints = np.zeros((1, 9))
    joints[0, :7] = b["q0"]
    env = t.initial_env_state(b)[None]
    moved = SceneView(task, a, 1, 5, image_size=32)
    moved.relayout(b)
    x = moved.render_trajectory(joints, env)
    y = SceneView(task, b, 1, 5, image_size=32).render_trajectory(joints, env)
    z = SceneView(task, a, 1, 5, image_size=32).render_trajectory(joints, env)
    assert all(np.array_equal(x[c], y[c]) for c in x)        # bit-identical
    assert any(not np.array_equal(z[c], y[c]) for c in z)    # and the layouts do look different


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """3 generated episodes (one per task, 32 px), shared: pre-training only reads them."""
    from rsclviz.sim.generate import generate
    from rsclviz.sim.plan import make_args

    data = tmp_path_factory.mktemp("generated") / "data"
    generate(data, make_args(preset=None, episodes=3, tasks=None, families=None, image_size=32, seed=0,
                             replay_from=None), workers=1, progress=False)
    return data


def test_grounding_backbone_learns_object_positions_and_keeps_its_head(tmp_path, generated):
    from rsclviz.model.backbone import load_backbone
    from rsclviz.train.pretrain import HEAD, image_features, load_head, pretrain_backbone

    data = generated
    s = pretrain_backbone(data, tmp_path / "bb", size="tiny", steps=150, batch_size=32, scenes=6,
                          objective="grounding", workers=1, progress=False)
    assert s["objective"] == "grounding" and s["tasks"] == ["open_door", "pick_place", "reach"]
    assert s["final_loss"] < 0.6 * s["first_loss"]   # normalized MSE of the positions
    meta = json.loads((tmp_path / "bb" / "backbone.json").read_text())
    assert meta["config"]["objective"] == "grounding" and meta["config"]["scenes"] == 6
    bb = load_backbone(tmp_path / "bb")
    head, mean, scale = load_head(tmp_path / "bb" / HEAD)
    # the saved head reads the saved (frozen) trunk's image tokens
    x = torch.zeros(2, len(bb.cameras), 3, bb.cfg.image_size, bb.cfg.image_size)
    p = head(image_features(bb, x)) * scale + mean
    assert p.shape == (2, LABEL_DIM) and torch.isfinite(p).all()


def test_grounding_with_keypoints_and_detection_scores_only_the_cell_tokens(tmp_path, generated):
    from rsclviz.model.backbone import load_backbone
    from rsclviz.train.pretrain import HEAD, image_features, load_head, pretrain_backbone

    data = generated
    s = pretrain_backbone(data, tmp_path / "bb", size="tiny", steps=10, batch_size=8, scenes=6,
                          objective="grounding", workers=1, progress=False, keypoints=4, detect=1.0)
    assert s["heldout_scenes"] == 1 and s["heldout_detection_px"] and s["heldout_error"]
    bb = load_backbone(tmp_path / "bb")
    assert bb.cfg.keypoints == 4 and bb.cfg.tokens_per_view() == bb.cfg.grid ** 2 + 1
    head, mean, scale = load_head(tmp_path / "bb" / HEAD)
    x = torch.zeros(2, len(bb.cameras), 3, bb.cfg.image_size, bb.cfg.image_size)
    assert head(image_features(bb, x)).shape == (2, LABEL_DIM)   # the head reads the keypoint tokens too


def test_objective_and_dataset_errors(tmp_path, make_dataset):
    from rsclviz.train.pretrain import pretrain_backbone

    data = make_dataset(tmp_path / "synthetic")
    with pytest.raises(RsclvizError, match="objective must be one of simclr, grounding"):
        pretrain_backbone(data, tmp_path / "bb", size="tiny", objective="mae", progress=False)
    with pytest.raises(RsclvizError, match="needs an rsclviz-generated dataset"):
        pretrain_backbone(data, tmp_path / "bb", size="tiny", objective="grounding", progress=False)
    assert not (tmp_path / "bb").exists()


def test_photometric_jitter_changes_colours_not_positions():
    from rsclviz.train.pretrain import photometric_jitter

    x = torch.full((6, 2, 3, 16, 16), -0.6)
    x[:, :, 0, 5, 9] = 0.9                     # one red dot per view
    assert photometric_jitter(x, 0.0, torch.Generator().manual_seed(0)) is x
    y = photometric_jitter(x, 1.0, torch.Generator().manual_seed(0))
    again = photometric_jitter(x, 1.0, torch.Generator().manual_seed(0))
    assert torch.equal(y, again) and y.shape == x.shape and y.abs().max() <= 1
    assert not torch.allclose(y, x, atol=0.05)                       # colours moved
    red = y[:, :, 0].flatten(2).argmax(dim=2)                        # [6, 2]
    assert (red == 5 * 16 + 9).all()                                 # the dot did not
    with pytest.raises(RsclvizError, match="jitter must be <= 2"):
        from rsclviz.model.backbone import BackboneConfig
        BackboneConfig.for_size("tiny", jitter=3.0)


def test_cell_targets_put_the_objects_mean_cell_centre_where_it_is():
    from rsclviz.train.pretrain import cell_targets, detection_loss

    g = 4
    centre = (torch.arange(g, dtype=torch.float64) + 0.5) / g
    cu, cv = centre.repeat(g), centre.repeat_interleave(g)      # token order: row v, column u
    uv = torch.tensor([[0.2, 0.7, 1.0], [0.5, 0.5, 2.0], [0.13, 0.87, 0.5], [0.85, 0.2, 1.0]], dtype=torch.float64)
    t, vis = cell_targets(uv, g)
    assert vis.all() and torch.allclose(t.sum(-1), torch.ones(4, dtype=torch.float64))
    assert torch.allclose(torch.stack([t @ cu, t @ cv], -1), uv[:, :2])    # exact inside the centres
    # a point in a border half-cell is clamped to the border cells' centres
    t2, _ = cell_targets(torch.tensor([[0.05, 0.5, 1.0]], dtype=torch.float64), g)
    assert torch.isclose(t2 @ cu, torch.tensor([0.125], dtype=torch.float64)).all()
    # behind the camera or outside the image: not visible
    _, vis = cell_targets(torch.tensor([[0.5, 0.5, -1.0], [1.2, 0.5, 1.0], [0.5, -0.1, 1.0]]), g)
    assert not vis.any()
    # the loss is smallest (the targets' entropy) at log-target scores, and skips invisible objects
    tgt = t.float()[None, None]                                   # [1, 1, O=4, G]
    best = detection_loss(tgt.clamp(min=1e-12).log().transpose(-1, -2), tgt, torch.ones(1, 1, 4, dtype=torch.bool))
    entropy = -(tgt * tgt.clamp(min=1e-12).log()).sum(-1).mean()
    assert torch.isclose(best, entropy, atol=1e-5)
    other = detection_loss(torch.zeros(1, 1, g * g, 4), tgt, torch.ones(1, 1, 4, dtype=torch.bool))
    assert other > best + 0.1
    assert detection_loss(torch.zeros(1, 1, g * g, 4), tgt, torch.zeros(1, 1, 4, dtype=torch.bool)) == 0


def test_keypoint_maps_trained_to_the_cell_targets_soft_argmax_to_the_object():
    """The localisation term's layout: score maps equal to the log of `cell_targets` on the map's
    own grid are `detection_loss`'s minimum, and their soft-argmax (the keypoint token's input) is
    the annotated pixel position itself; the first N_OBJECTS keypoints are the objects'."""
    from rsclviz.model.backbone import N_OBJECTS, spatial_soft_argmax
    from rsclviz.sim.annotated import LABELS
    from rsclviz.train.pretrain import cell_targets, detection_loss, keypoint_maps

    assert N_OBJECTS == len(LABELS)
    b, v, k, h = 2, 3, 6, 16
    g = torch.Generator().manual_seed(0)
    uv = 0.05 + 0.9 * torch.rand(b, v, N_OBJECTS, 2, generator=g, dtype=torch.float64)  # inside the centres
    pix = torch.cat([uv, torch.ones(b, v, N_OBJECTS, 1, dtype=torch.float64)], -1)
    t, vis = cell_targets(pix, h)                                             # [B, V, O, h*h]
    logits = torch.randn(b * v, k, h, h, generator=g, dtype=torch.float64)
    logits[:, :N_OBJECTS] = t.clamp(min=1e-12).log().reshape(b * v, N_OBJECTS, h, h)
    maps = keypoint_maps(logits, b, v)
    assert maps.shape == (b, v, h * h, N_OBJECTS)
    best = detection_loss(maps, t, vis)
    assert torch.isclose(best, -(t * t.clamp(min=1e-12).log()).sum(-1).mean())
    assert detection_loss(torch.roll(maps, 1, dims=2), t, vis) > best + 0.5   # one cell off: worse
    kp = spatial_soft_argmax(logits).reshape(b, v, k, 2)[:, :, :N_OBJECTS]
    assert torch.allclose((kp + 1) / 2, uv, atol=1e-9)


def test_grounding_with_located_keypoints_reports_their_pixel_error(tmp_path, generated):
    from rsclviz.train.pretrain import pretrain_backbone

    data = generated
    with pytest.raises(RsclvizError, match="needs keypoints >= 4"):
        pretrain_backbone(data, tmp_path / "bb", size="tiny", objective="grounding", progress=False,
                          keypoints=3, locate=1.0)
    s = pretrain_backbone(data, tmp_path / "bb", size="tiny", steps=10, batch_size=8, scenes=6,
                          objective="grounding", workers=1, progress=False, keypoints=4, locate=1.0,
                          fuse=True, detect=1.0)
    px = s["heldout_keypoint_px"]
    assert s["heldout_detection_px"] and s["heldout_error"]
    assert px and all(0 <= e <= 32 * 2 ** 0.5 for e in px.values())   # within the 32-pixel view
    meta = json.loads((tmp_path / "bb" / "backbone.json").read_text())
    assert meta["config"]["locate"] == 1.0 and meta["config"]["fuse"] is True
    from rsclviz.model.backbone import load_backbone
    from rsclviz.train.pretrain import HEAD, image_features, load_head

    assert all("fused_cm" in e for e in s["heldout_error"].values())
    bb = load_backbone(tmp_path / "bb")
    # regression: the fusion MLP was left out of the optimizer (it stayed at its initialisation)
    one = pretrain_backbone(data, tmp_path / "bb1", size="tiny", steps=1, batch_size=8, scenes=6,
                            objective="grounding", workers=1, progress=False, keypoints=4, locate=1.0,
                            fuse=True, detect=1.0)
    assert one["steps"] == 1
    w1 = load_backbone(tmp_path / "bb1").fuse[0].weight
    assert not torch.allclose(bb.fuse[0].weight, w1)
    head, mean, scale = load_head(tmp_path / "bb" / HEAD)     # the head reads the fused token too
    x = torch.zeros(2, len(bb.cameras), 3, bb.cfg.image_size, bb.cfg.image_size)
    assert head(image_features(bb, x)).shape == (2, LABEL_DIM)


def test_image_size_is_a_pretraining_option_the_saved_backbone_keeps(tmp_path, generated):
    from rsclviz.model.backbone import load_backbone
    from rsclviz.train.pretrain import pretrain_backbone

    data = generated
    with pytest.raises(RsclvizError, match="image_size must be"):
        pretrain_backbone(data, tmp_path / "bb", size="tiny", objective="grounding", progress=False,
                          image_size=4)
    assert not (tmp_path / "bb").exists()
    s = pretrain_backbone(data, tmp_path / "bb", size="tiny", steps=2, batch_size=8, scenes=6,
                          objective="grounding", workers=1, progress=False, keypoints=4, locate=1.0,
                          image_size=48)
    assert all(0 <= e <= 48 * 2 ** 0.5 for e in s["heldout_keypoint_px"].values())
    meta = json.loads((tmp_path / "bb" / "backbone.json").read_text())
    assert meta["config"]["image_size"] == 48
    bb = load_backbone(tmp_path / "bb")
    # a 96-pixel dataset frame is resized to the backbone's 48 pixels: keypoint maps at half of it
    tok, logits = bb.image_tokens(torch.zeros(1, len(bb.cameras), 3, 48, 48))
    assert logits.shape[-2:] == (24, 24) and tok.shape[1] == len(bb.cameras) * bb.cfg.tokens_per_view()


def _rollout_projections(task: str, seed: int, family: int):
    """(rollout, its frames' object labels, every frame's object pixels through a fresh 16-pixel
    view [T, V, P, 3]) of the expert's rollout from `seed`: independent of annotated_frames."""
    from rsclviz.sim.annotated import object_points
    from rsclviz.sim.scene_view import SceneView

    traj = simulate(task, seed)
    f = traj.features
    env = f["observation.environment_state"].astype(np.float64)
    labels, _ = object_labels(task, traj.layout, env.astype(np.float32))
    view = SceneView(task, traj.layout, family, 0, image_size=16)
    try:
        ref = view.project_trajectory(f["observation.joints"].astype(np.float64), env, object_points(labels))
    finally:
        view.close()
    return traj, labels, ref


def test_own_arm_scenes_show_the_arm_of_the_expert_rollout_in_their_own_layout():
    from rsclviz.sim.annotated import TASKS
    from rsclviz.sim.env import layout_rng
    from rsclviz.sim.tasks import get_task

    from rsclviz.model.backbone import BackboneConfig

    with pytest.raises(RsclvizError, match=r"own_arm must be in \[0, 1\]"):
        annotated_frames(1, own_arm=1.5)
    with pytest.raises(RsclvizError, match="backbone config: own_arm must be <= 1"):
        BackboneConfig.for_size("tiny", objective="grounding", own_arm=2.0)
    a = annotated_frames(3, image_size=16, per_scene=3, per_view=1, bank_rollouts=1, workers=1, own_arm=1.0)
    b = annotated_frames(3, image_size=16, per_scene=3, per_view=1, bank_rollouts=1, workers=1)
    assert not np.array_equal(a.images, b.images)
    seeds = np.random.SeedSequence([0, 0x6A0D]).generate_state(3, np.uint32)
    for k, task in enumerate(TASKS):
        seed = SEED_BASE + int(seeds[k])
        # independently: every frame of the rollout projected through a fresh view; each annotated
        # frame's wrist-view object pixels are those of one rollout frame (the arm moves the wrist camera)
        traj, labels, ref = _rollout_projections(task, seed, int(a.family[3 * k]))
        # the rollout's layout is the one the scene draws (both from layout_rng(task, seed))
        assert traj.layout == get_task(task).sample_layout(layout_rng(task, seed))
        got = a.pixels[a.episode == k]
        for frame in got:
            d = np.abs(ref[:, 2] - frame[2]).reshape(len(ref), -1).max(1)     # wrist view
            assert d.min() < 1e-3, (task, d.min())
        assert np.all(np.isin(a.labels[a.episode == k], labels))   # labels from the rollout's frames


def test_own_noise_moves_half_of_the_own_arm_frames_off_the_rollout_and_keeps_the_labels():
    from rsclviz.sim.annotated import TASKS

    from rsclviz.model.backbone import BackboneConfig

    with pytest.raises(RsclvizError, match=r"own_noise must be in \[0, 1\] rad"):
        annotated_frames(1, own_arm=1.0, own_noise=-0.1)
    with pytest.raises(RsclvizError, match="backbone config: own_noise must be <= 1"):
        BackboneConfig.for_size("tiny", objective="grounding", own_noise=1.5)
    kw = dict(image_size=16, per_scene=8, per_view=1, bank_rollouts=1, workers=1, own_arm=1.0)
    a = annotated_frames(3, own_noise=0.05, **kw)
    b = annotated_frames(3, **kw)
    assert np.array_equal(annotated_frames(3, own_noise=0.0, **kw).images, b.images)   # 0: as before
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.mask, b.mask)     # objects unmoved
    seeds = np.random.SeedSequence([0, 0x6A0D]).generate_state(3, np.uint32)
    off = []
    for k, task in enumerate(TASKS):
        _, _, ref = _rollout_projections(task, SEED_BASE + int(seeds[k]), int(a.family[8 * k]))
        for frame in a.pixels[a.episode == k]:   # wrist view: on the rollout, or moved off it
            off.append(np.abs(ref[:, 2] - frame[2]).reshape(len(ref), -1).max(1).min() > 1e-3)
    assert 0 < sum(off) < len(off)   # some frames moved, some on the expert's path
    assert not np.array_equal(a.images, b.images)
