"""Pushes (`rsclviz.sim.pushes`): recovery demonstrations whose recorded actions stay the
feedback expert's, and the chunk entries training masks after a push."""

from __future__ import annotations

import numpy as np
import pytest

from rsclviz.errors import RsclvizError
from rsclviz.sim.feedback import PHASES, FeedbackExpert
from rsclviz.sim.geometry import rot_from_6d
from rsclviz.sim.plan import make_args
from rsclviz.sim.pushes import PUSH_SPEED, PUSH_STEPS, Pushes, pushed_steps
from rsclviz.sim.rollout import simulate
from rsclviz.sim.env import TaskEnv, clip_action, expert_rng
from rsclviz.train.data import push_valid

SMALL = dict(preset=None, episodes=3, tasks="reach", families="0", image_size=16, seed=0, replay_from=None)


def test_push_valid_masks_the_entries_recorded_after_a_push():
    # pushes at steps 3 and 4 of 8, horizon 4: entry j of frame t counts iff no push in t..t+j-1
    v = push_valid([[3, 5]], 8, 4)
    expect = np.array([[1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 0, 0], [1, 0, 0, 0],
                       [1, 0, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1]], bool)
    np.testing.assert_array_equal(v, expect)
    # brute force on random spans, entries past the episode end included (the padding mask is separate)
    rng = np.random.default_rng(0)
    for _ in range(20):
        n, h = int(rng.integers(1, 30)), int(rng.integers(1, 9))
        starts = np.sort(rng.choice(n, size=min(3, n), replace=False))
        spans = [[int(s), int(min(n, s + rng.integers(1, 4)))] for s in starts]
        pushed = pushed_steps(spans, n)
        brute = np.array([[not pushed[t:min(t + j, n)].any() for j in range(h)] for t in range(n)])
        np.testing.assert_array_equal(push_valid(spans, n, h), brute)
    assert push_valid(None, 5, 3).all() and push_valid([], 5, 3).all()


def test_a_push_replaces_the_motion_keeps_the_gripper_and_ends_where_not_pushable():
    p = Pushes(0.5, np.random.default_rng(3))
    label = np.array([0.01, 0.0, 0.0, 0.05, 0.0, 0.0, 1.0])
    out = [p.command(t, label, pushable=True) for t in range(40)]
    pushed = [t for t, a in enumerate(out) if not np.array_equal(a, label)]
    assert pushed == p.pushed and pushed and len(pushed) < 40
    for t in pushed:
        speed = np.linalg.norm(out[t][:3])
        assert PUSH_SPEED[0] <= speed <= PUSH_SPEED[1] and not out[t][3:6].any() and out[t][6] == 1.0
    runs = [e - s for s, e in p.spans()]
    assert min(runs[:-1]) >= PUSH_STEPS[0]     # one push or several back to back (the last may be cut at 40)
    # a step that is not pushable executes the label and ends the push under way
    q = Pushes(0.5, np.random.default_rng(3))
    for t in range(100):
        q.command(t, label, True)
        if q.left > 0:
            break
    assert q.left > 0
    np.testing.assert_array_equal(q.command(1, label, pushable=False), label)
    assert q.left == 0
    assert not Pushes(0.0, np.random.default_rng(0)).spans()
    with pytest.raises(ValueError, match="push rate"):
        Pushes(0.9, np.random.default_rng(0))


def test_without_pushes_the_episode_is_unchanged_and_with_them_only_the_motion_changes():
    plain = simulate("reach", 11, "feedback")
    zero = simulate("reach", 11, "feedback", 0.0)
    for k in plain.features:
        np.testing.assert_array_equal(plain.features[k], zero.features[k])
    assert zero.pushes == []
    pushed = simulate("reach", 11, "feedback", 0.3)
    assert pushed.pushes and pushed.success
    assert pushed.layout == plain.layout
    assert not np.allclose(pushed.features["observation.state"][:40], plain.features["observation.state"][:40])


@pytest.mark.parametrize("task", ["reach", "open_door", "pick_place"])
def test_pushed_steps_lie_in_approach_phases_and_the_labels_are_the_experts(task):
    """The recorded action at every step is the feedback expert's command at the recorded state
    (re-derived from the stored observations by a fresh expert with the same noise stream), also
    at and after pushed steps; pushes only happen while the gripper is open and moving to a goal;
    the expert still succeeds."""
    traj = simulate(task, 21, "feedback", 0.2)
    assert traj.success and traj.pushes
    f = traj.features
    starts = [p["start"] for p in traj.phases] + [len(f["action"])]
    phase_of = np.concatenate([[p["name"]] * (e - p["start"]) for p, e in zip(traj.phases, starts[1:])])
    allowed = {"reach": {"approach"}, "open_door": {"approach", "reach_handle"},
               "pick_place": {"approach", "descend"}}[task]
    assert set(phase_of[pushed_steps(traj.pushes, len(phase_of))]) <= allowed
    env = TaskEnv(task, seed=21, render=False)
    st = f["observation.state"].astype(np.float64)
    expert = FeedbackExpert(PHASES[task](env.layout, (st[0, :3], rot_from_6d(st[0, 3:9]))), expert_rng(task, 21))
    env.close()
    for t in range(len(st)):
        a = clip_action(expert.act({"state": st[t],
                                    "env_state": f["observation.environment_state"][t].astype(np.float64)}))
        np.testing.assert_allclose(a[:6], f["action"][t, :6], atol=2e-4, err_msg=f"step {t}")
        assert a[6] == f["action"][t, 6]


def test_pushes_are_validated_before_any_work():
    with pytest.raises(RsclvizError, match="pushes need the feedback expert"):
        make_args(**SMALL, pushes=0.1)
    with pytest.raises(RsclvizError, match="pushes must be <= 0.5"):
        make_args(**SMALL, expert="feedback", pushes=0.7)
    assert "pushes" not in make_args(**SMALL, expert="feedback").to_json()   # earlier digests unchanged
    assert make_args(**SMALL, expert="feedback", pushes=0.1).to_json()["pushes"] == 0.1


def test_generated_pushes_reach_the_metadata_and_the_training_mask(tmp_path):
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.sim.generate import generate
    from rsclviz.train.data import TrainData

    generate(tmp_path / "d", make_args(**SMALL, expert="feedback", pushes=0.2), workers=1, progress=False)
    ds = open_dataset(tmp_path / "d")
    valid = TrainData._numeric(ds, None, 16)[3]
    at = 0
    for i in ds.episode_indices:
        meta = ds.episode_meta(i)
        n = meta["length"]
        assert meta["push_rate"] == 0.2 and meta["pushes"]
        expect = push_valid(meta["pushes"], n, 16) & (np.arange(n)[:, None] + np.arange(16) < n)
        np.testing.assert_array_equal(valid[at:at + n], expect)
        assert not valid[at:at + n].all()
        at += n
