"""The MuJoCo simulator: model, frames, experts, determinism, replay, the closed-loop env."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import rsclviz.sim  # noqa: F401  (selects EGL before mujoco renders)
from rsclviz.errors import RsclvizError
from rsclviz.sim import arm
from rsclviz.sim.env import TaskEnv
from rsclviz.sim.feedback import PHASES
from rsclviz.sim.geometry import rot_from_6d
from rsclviz.sim.model import CAMERAS, build_model
from rsclviz.sim.rollout import (FEATURE_NAMES, EpisodeSpec, generate_episode, replay_episode,
                                 simulate)
from rsclviz.sim.scene_view import SceneView
from rsclviz.sim.scenes import ARM_WORKSPACE, FAMILIES, family_id, scene_spec
from rsclviz.sim.tasks import ENV_STATE_DIM, TASK_NAMES, get_task

SIZE = 48


@pytest.fixture(scope="module")
def trajectories():
    """One simulated expert trajectory per task (seed 1)."""
    return {task: simulate(task, 1) for task in TASK_NAMES}


def _check_image(img: np.ndarray, what: str) -> None:
    assert img.dtype == np.uint8 and img.shape == (SIZE, SIZE, 3), what
    assert img.std() > 8, f"{what}: nearly constant image (std {img.std():.1f})"
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 8, f"{what}: too few colours"
    assert 10 < img.mean() < 245, f"{what}: blank image (mean {img.mean():.1f})"


# -- frames ------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", TASK_NAMES)
def test_frames_differ_between_families_with_identical_robot_pose(trajectories, task):
    traj = trajectories[task]
    T = len(traj.features["action"])
    mid = T // 2
    views = [SceneView(task, traj.layout, family, variant=7, image_size=SIZE) for family in (0, 2)]
    try:
        frames, qpos = [], []
        for v in views:
            v.set_state(traj.features["observation.joints"][mid], traj.features["observation.environment_state"][mid])
            frames.append(v.render())
            qpos.append(v.data.qpos.copy())
        # replay poses the robot exactly as stored, whatever the scene
        np.testing.assert_array_equal(qpos[0], qpos[1])
        np.testing.assert_array_equal(qpos[0][:arm.N_JOINTS], traj.features["observation.joints"][mid])
        for cam in CAMERAS:
            for fam, f in zip((0, 2), frames):
                _check_image(f[cam], f"{task} family {fam} {cam}")
            diff = np.abs(frames[0][cam].astype(int) - frames[1][cam].astype(int)).mean()
            assert diff > 10, f"{task} {cam}: families 0 and 2 look alike (mean abs diff {diff:.1f})"
        # the wrist camera moves with the hand
        v = views[0]
        wrist = []
        for t in (0, T - 1):
            v.set_state(traj.features["observation.joints"][t], traj.features["observation.environment_state"][t])
            wrist.append(v.render()["wrist"].astype(int))
        change = np.mean(np.abs(wrist[0] - wrist[1]).max(axis=-1) > 30)
        assert change > 0.03, f"{task}: wrist view barely changes while the arm moves ({change:.1%} of pixels)"
    finally:
        for v in views:
            v.close()


def test_wrist_view_shows_the_fingers_closing():
    """Closing only the gripper changes the wrist image (the fingers are in view)."""
    traj_task = "reach"
    env = TaskEnv(traj_task, family=1, variant=3, seed=0, image_size=SIZE)
    try:
        open_img = env.render()["wrist"]
        env.view.data.qpos[arm.N_ARM:arm.N_JOINTS] = 0.0
        mujoco.mj_kinematics(env.view.model, env.view.data)
        closed_img = env.view.render()["wrist"]
        assert np.abs(open_img.astype(int) - closed_img.astype(int)).mean() > 1.0
    finally:
        env.close()


def test_every_family_and_camera_renders_a_real_image():
    task = get_task("open_door")
    layout = task.sample_layout(np.random.default_rng(0))
    means = []
    for family in range(len(FAMILIES)):
        v = SceneView("open_door", layout, family, variant=family, image_size=SIZE)
        v.set_state(np.r_[layout["q0"], arm.FINGER_MAX, arm.FINGER_MAX], np.zeros(ENV_STATE_DIM))
        imgs = v.render()
        v.close()
        for cam, img in imgs.items():
            _check_image(img, f"family {family} {cam}")
        means.append(np.mean([imgs["left_shoulder"], imgs["right_shoulder"]], axis=0))
    for a in range(len(means)):
        for b in range(a + 1, len(means)):
            assert np.abs(means[a] - means[b]).mean() > 5, f"families {a} and {b} look alike"


def test_families_differ_by_more_than_their_variants():
    """Within the cameras' view a family's variants look alike and the families do not: every
    pair of variants of one family is closer (mean abs pixel difference over the three views)
    than any pair of frames from two families."""
    import itertools

    task = get_task("pick_place")
    layout = task.sample_layout(np.random.default_rng(0))
    frames = {}
    for family in range(len(FAMILIES)):
        for variant in range(4):
            v = SceneView("pick_place", layout, family, variant=variant, image_size=32)
            v.set_state(np.r_[layout["q0"], arm.FINGER_MAX, arm.FINGER_MAX], np.zeros(ENV_STATE_DIM))
            frames[family, variant] = np.stack(list(v.render().values())).astype(float)
            v.close()
    within, between = [], []
    for a, b in itertools.combinations(frames, 2):
        (within if a[0] == b[0] else between).append(np.abs(frames[a] - frames[b]).mean())
    assert max(within) < min(between), (max(within), min(between))
    assert np.mean(between) > 2 * np.mean(within), (np.mean(within), np.mean(between))


# -- scenes never touch physics ----------------------------------------------------------------
def test_scene_geoms_are_visual_only_and_outside_the_workspace():
    task = get_task("pick_place")
    layout = task.sample_layout(np.random.default_rng(0))
    phys = build_model(task, layout)
    for family in range(len(FAMILIES)):
        for variant in range(300):
            scene_spec(family, variant)  # raises if a visual element enters ARM_WORKSPACE
        m = build_model(task, layout, scene_spec(family, 5))
        assert (m.nq, m.nv, m.nu, m.nbody) == (phys.nq, phys.nv, phys.nu, phys.nbody)
        for g in range(m.ngeom):
            if m.geom_bodyid[g] == 0 and m.geom(g).name not in ("table_collision", "floor_collision"):
                assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0


def test_arm_stays_inside_the_workspace(trajectories):
    lo, hi = ARM_WORKSPACE[:, 0], ARM_WORKSPACE[:, 1]
    for task, traj in trajectories.items():
        t = get_task(task)
        m = build_model(t, traj.layout)
        d = mujoco.MjData(m)
        arm_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0 and m.geom_contype[g] == 2]
        for joints, env_state in zip(traj.features["observation.joints"], traj.features["observation.environment_state"]):
            d.qpos[:arm.N_JOINTS] = joints
            t.set_env_state(m, d, env_state.astype(np.float64))
            mujoco.mj_kinematics(m, d)
            for g in arm_geoms:  # world-aligned bounding box of the geom
                R = d.geom_xmat[g].reshape(3, 3)
                center = d.geom_xpos[g] + R @ m.geom_aabb[g, :3]
                half = np.abs(R) @ m.geom_aabb[g, 3:]
                assert np.all(center - half > lo - 1e-3) and np.all(center + half < hi), (task, m.geom(g).name)


def test_physics_does_not_depend_on_the_scene(trajectories):
    traj = trajectories["pick_place"]
    runs = []
    for family in (0, 3):
        env = TaskEnv("pick_place", family=family, variant=11, seed=1, render=False)
        runs.append(np.array([env.step(a)["joints"] for a in traj.features["action"][:30]]))
    np.testing.assert_array_equal(runs[0], runs[1])


# -- experts -----------------------------------------------------------------------------------
@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_succeeds_on_every_sampled_seed(task):
    """The full numbers (200 seeds per task) come from benchmarks/bench_generate.py --success."""
    results = [simulate(task, seed) for seed in range(100, 106)]
    failed = [(s, r.success_info) for s, r in zip(range(100, 106), results) if not r.success]
    assert not failed, f"{task}: expert failed on {failed}"
    lengths = [len(r.features["action"]) for r in results]
    assert len(set(lengths)) > 1, "executions should differ in timing"
    assert 55 <= min(lengths) and max(lengths) <= 130


@pytest.mark.parametrize("task", TASK_NAMES)
def test_feedback_expert_succeeds_within_the_evaluation_time_limit(task):
    from rsclviz.evaluate import TIME_LIMIT

    results = [simulate(task, seed, "feedback") for seed in range(100, 106)]
    failed = [(s, r.success_info) for s, r in zip(range(100, 106), results) if not r.success]
    assert not failed, f"{task}: feedback expert failed on {failed}"
    lengths = [len(r.features["action"]) for r in results]
    assert len(set(lengths)) > 1 and max(lengths) < TIME_LIMIT[task]
    names = [p["name"] for p in results[0].phases]
    assert names == [p.name for p in PHASES[task](results[0].layout, None)]  # every phase was reached


def test_feedback_actions_follow_from_the_observation_alone():
    """Noise off, two experts with different generators act identically on the same observations
    (nothing is drawn per episode), while the scripted experts' drawn via points differ; the
    steps are capped, and the phase ends on arrival."""
    from rsclviz.sim.experts import make_expert
    from rsclviz.sim.feedback import MAX_STEP_POS, FeedbackExpert

    env = TaskEnv("reach", seed=3, render=False)
    obs = env.observation()
    start = (obs["state"][:3], rot_from_6d(obs["state"][3:9]))
    fb = [FeedbackExpert(PHASES["reach"](env.layout, start), np.random.default_rng(k), pos_noise=0.0,
                         rot_noise=0.0) for k in (1, 2)]
    scripted = [make_expert("reach", env.layout, start, np.random.default_rng(k)) for k in (1, 2)]
    a, b = (e.act(obs) for e in fb)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(scripted[0].act(obs), scripted[1].act(obs))
    far = np.linalg.norm(np.asarray(env.layout["target"]) - obs["state"][:3])
    assert far > 0.05 and np.linalg.norm(a[:3]) == pytest.approx(MAX_STEP_POS)  # capped far away
    np.testing.assert_allclose(a[:3] / np.linalg.norm(a[:3]),
                               (np.asarray(env.layout["target"]) - obs["state"][:3]) / far, atol=1e-12)
    at = dict(obs, state=np.concatenate([env.layout["target"], obs["state"][3:]]))
    e = fb[0]
    assert e.phase == "approach"
    near = e.act(at)  # at the goal's position: only the rotation remains
    assert np.linalg.norm(near[:3]) < 1e-12


def test_success_criteria_measure_the_physics(trajectories):
    door = trajectories["open_door"]
    angle = door.features["observation.environment_state"][:, 0]
    assert angle[0] < 0.01 and angle[-1] > np.deg2rad(55) and door.success_info["door_angle_deg"] >= 60
    pick = trajectories["pick_place"]
    cube_z = pick.features["observation.environment_state"][:, 3]
    assert cube_z.max() - cube_z[0] > 0.05  # lifted
    assert abs(cube_z[-1] - cube_z[0]) < 0.01  # back on the table
    assert pick.success_info["target_dist_cm"] < 3
    # a do-nothing policy fails every task
    for task in TASK_NAMES:
        env = TaskEnv(task, seed=1, render=False)
        for _ in range(20):
            env.step(np.zeros(7))
        assert not env.success()[0], task


# -- determinism and replay --------------------------------------------------------------------
def test_same_seed_gives_identical_episodes():
    spec = EpisodeSpec(index=0, task="pick_place", family=1, variant=4, seed=9, image_size=32)
    a, b = generate_episode(spec), generate_episode(spec)
    for k in a.features:
        np.testing.assert_array_equal(a.features[k], b.features[k])
    for cam in a.images:
        np.testing.assert_array_equal(a.images[cam], b.images[cam])
    assert a.meta == b.meta
    other = simulate("pick_place", 10)
    assert not np.array_equal(other.features["observation.state"][:5], a.features["observation.state"][:5])


def test_replay_is_bit_identical_and_moves_the_same_in_another_scene():
    ep = generate_episode(EpisodeSpec(index=3, task="open_door", family=0, variant=2, seed=4, image_size=32))
    same = replay_episode(ep, index=3, family=0, variant=2, image_size=32)
    for cam in ep.images:
        np.testing.assert_array_equal(same.images[cam], ep.images[cam])
    other = replay_episode(ep, index=0, family=3, variant=8, image_size=32)
    for k in ep.features:
        np.testing.assert_array_equal(other.features[k], ep.features[k])
    for cam in ep.images:
        assert np.abs(other.images[cam].astype(int) - ep.images[cam].astype(int)).mean() > 5
    assert other.meta["family_name"] == "oven_front" and other.meta["replay_of"]["family"] == 0
    with pytest.raises(RsclvizError, match="not an rsclviz-generated"):
        replay_episode(type(ep)(index=0, task="x", features={"action": ep.features["action"]}), index=0,
                       family=0, variant=0)


# -- the closed-loop environment -----------------------------------------------------------------
def test_env_resets_to_the_experts_initial_state_and_replays_its_actions(trajectories):
    for task, traj in trajectories.items():
        env = TaskEnv(task, family=2, variant=1, seed=1, render=False)
        obs = env.reset()
        np.testing.assert_allclose(obs["state"], traj.features["observation.state"][0], atol=1e-6)
        assert env.layout == traj.layout
        assert obs["state"].shape == (10,) and obs["joints"].shape == (9,) and obs["env_state"].shape == (8,)
        for a in traj.features["action"]:
            obs = env.step(a)
        ok, info = env.success()
        assert ok, (task, info)
        np.testing.assert_allclose(env.joint_targets, traj.features["action.joints"][-1], atol=1e-4)


def test_env_from_episode_meta_starts_where_the_episode_did():
    ep = generate_episode(EpisodeSpec(index=0, task="reach", family=3, variant=5, seed=21, image_size=32))
    env = TaskEnv.from_meta(ep.meta)
    try:
        np.testing.assert_allclose(env.observation()["state"], ep.features["observation.state"][0], atol=1e-6)
        first = env.render()
        for cam in CAMERAS:  # float64 state vs the stored float32 one: at most a few pixels differ
            assert np.mean(first[cam] != ep.images[cam][0]) < 0.01
    finally:
        env.close()


def test_env_observation_layout():
    env = TaskEnv("reach", seed=0, image_size=SIZE)
    obs = env.observation()
    R6 = obs["state"][3:9]
    assert abs(np.linalg.norm(R6[:3]) - 1) < 1e-9 and abs(R6[:3] @ R6[3:]) < 1e-9
    assert abs(obs["state"][9] - 2 * arm.FINGER_MAX) < 1e-6
    imgs = env.render()
    assert set(imgs) == set(CAMERAS)
    env.close()
    assert len(FEATURE_NAMES["observation.state"]) == 10 and len(FEATURE_NAMES["action"]) == 7


def test_lookups_give_one_line_errors():
    with pytest.raises(RsclvizError, match="unknown task"):
        get_task("fly")
    with pytest.raises(RsclvizError, match="unknown scene family"):
        family_id("moon_base")
    assert family_id("oven_front") == 3 and family_id("2") == 2


def test_projection_lands_on_the_rendered_object():
    """SceneView.project agrees with the renderer: the pixels that change when the reach target is
    moved out of the scene (its own pixels, whatever the palette) centre on its projection, in each
    shoulder view, within a pixel; a point behind a camera has depth <= 0."""
    env = TaskEnv("reach", family=1, variant=3, seed=11, image_size=96)
    view = env.view
    view.set_qpos(env.data.qpos)
    with_target = view.render()
    uvd = view.project(np.array([env.layout["target"]]))
    view.relayout({**env.layout, "target": [5.0, 5.0, -5.0]})
    view.set_qpos(env.data.qpos)   # body positions follow the model on the next kinematics
    without = view.render()
    checked = 0
    for k, cam in enumerate(view.cameras):
        diff = np.abs(with_target[cam].astype(int) - without[cam].astype(int)).sum(-1) > 30
        if cam == "wrist" or not diff.any():
            continue
        ys, xs = np.nonzero(diff)
        assert abs((xs.mean() + 0.5) / 96 - uvd[k, 0, 0]) < 1.0 / 96
        assert abs((ys.mean() + 0.5) / 96 - uvd[k, 0, 1]) < 1.0 / 96
        assert uvd[k, 0, 2] > 0.3
        checked += 1
    assert checked == 2
    cam = view.model.camera(view.cameras[0]).id
    behind = view.data.cam_xpos[cam] + view.data.cam_xmat[cam].reshape(3, 3)[:, 2]  # +z: behind
    assert view.project(behind[None])[0, 0, 2] < 0
    env.close()


def test_the_reach_target_is_the_only_thing_of_its_colour_in_every_family():
    """A detector can key on the target's colour: in every family's shoulder views (3 variants,
    props included) no pixel of the scene drawn without the target lies within 60 (RGB, 0-255) of
    the target's median colour. The earlier orange target failed this on family 0's oak planks
    (~2000 pixels) and family 3's terracotta; its detector missed it in 23% of family-0 views."""
    checked = 0
    for family in range(4):
        for variant in range(3):
            env = TaskEnv("reach", family=family, variant=variant, seed=20 + variant, image_size=96)
            view = env.view
            view.set_qpos(env.data.qpos)
            with_target = view.render()
            view.relayout({**env.layout, "target": [5.0, 5.0, -5.0]})
            view.set_qpos(env.data.qpos)
            without = view.render()
            for cam in view.cameras:
                mask = np.abs(with_target[cam].astype(int) - without[cam].astype(int)).sum(-1) > 30
                if cam == "wrist" or mask.sum() < 2:     # occluded by the arm in its start pose
                    continue
                key = np.median(with_target[cam][mask].astype(float), 0)
                near = np.linalg.norm(without[cam].astype(float) - key, axis=-1) < 60
                assert not near.any(), (family, variant, cam, int(near.sum()))
                checked += 1
            env.close()
    assert checked >= 16
