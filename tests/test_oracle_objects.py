"""The perception-oracle diagnostic (`TrainConfig.oracle_objects`): the decoder's state gets the
task objects' true positions, identical in training (from the dataset) and in evaluation (from
the environment), and the option refuses what it cannot mean."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rsclviz.cli import main
from rsclviz.errors import RsclvizError
from rsclviz.model.config import TrainConfig
from rsclviz.sim.annotated import LABEL_DIM, TASKS, label_slices


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Three generated episodes (one per task, 16 x 16 frames) and a tiny backbone on them."""
    from rsclviz.sim.generate import generate
    from rsclviz.sim.plan import make_args
    from rsclviz.train.pretrain import pretrain_backbone

    root = tmp_path_factory.mktemp("oracle")
    data = root / "data"
    generate(data, make_args(preset=None, episodes=3, tasks="reach,open_door,pick_place", families="0",
                             image_size=16, seed=0, replay_from=None, expert="feedback"),
             workers=1, progress=False)
    pretrain_backbone(data, root / "bb", size="tiny", steps=2, batch_size=16, progress=False)
    return data, root / "bb"


def test_oracle_needs_action_only_training():
    with pytest.raises(RsclvizError, match="oracle_objects is an action-only diagnostic.*rscl = false"):
        TrainConfig.for_size("tiny", oracle_objects=True)
    assert TrainConfig.for_size("tiny", oracle_objects=True, rscl=False).oracle_objects


def test_training_states_carry_the_true_objects_and_evaluation_sees_the_same(generated):
    """Per task: the appended vector is each object's position (the layout's target, the
    environment state's cube, the door's handle) minus the TCP's, 0 for other tasks' objects, and
    replaying the episode's actions in a fresh environment gives `observation()["objects"]` equal
    to it at every frame (the cube moves, the handle swings)."""
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.sim.env import TaskEnv
    from rsclviz.sim.tasks.open_door import handle_pose
    from rsclviz.train.data import TrainData

    data, _ = generated
    ds = open_dataset(data)
    plain = TrainData._numeric(ds, None, 16)
    oracle = TrainData._numeric(ds, None, 16, oracle=True)
    st, ep = oracle[0], oracle[4]
    assert st.shape == (len(plain[0]), 10 + LABEL_DIM)
    np.testing.assert_array_equal(st[:, :10], plain[0])
    sl = label_slices()
    assert {ds.episode_meta(i)["task_name"] for i in ds.episode_indices} == set(TASKS)
    for i in ds.episode_indices:
        meta, e = ds.episode_meta(i), ds.load_episode(i, images=False)
        tcp, obj = st[ep == i, :3], st[ep == i, 10:]
        env_state = e.features["observation.environment_state"]
        lay, task = meta["layout"], meta["task_name"]
        if task == "reach":
            world = {"target": np.broadcast_to(lay["target"], (e.length, 3))}
        elif task == "pick_place":
            world = {"cube": env_state[:, 1:4], "place": np.broadcast_to(lay["target_xy"], (e.length, 2))}
        else:
            world = {"handle": np.stack([handle_pose(lay, float(a))[0] for a in env_state[:, 0]])}
        for name, s in sl.items():
            if name in world:
                n = s.stop - s.start
                np.testing.assert_allclose(obj[:, s], world[name] - tcp[:, :n], atol=1e-6)
                assert np.ptp(obj[:, s], axis=0).max() > 0.05      # it changes as the arm moves
            else:
                assert not obj[:, s].any(), (meta["task_name"], name)
        env = TaskEnv.from_meta(meta, render=False)
        seen = [env.reset()["objects"]]
        for a in e.features["action"][:-1]:
            seen.append(env.step(a)["objects"])
        np.testing.assert_allclose(np.array(seen), obj, atol=1e-5)


def test_an_oracle_model_trains_and_evaluates_and_a_foreign_dataset_is_refused(generated, tmp_path, capsys,
                                                                                 make_dataset, make_backbone,
                                                                                 monkeypatch):
    from rsclviz.evaluate import checkpoint_policy, evaluate
    from rsclviz.pipeline import PipelineConfig
    from rsclviz.policy import Policy, load_policy
    from rsclviz.sim.env import TaskEnv
    from rsclviz.train.trainer import train

    data, bb = generated
    cfg = TrainConfig.for_size("tiny", steps=4, batch_size=8, rscl=False, oracle_objects=True, ckpt_every=4)
    train(data, bb, tmp_path / "run", cfg, progress=False)
    pol = load_policy(tmp_path / "run")
    assert pol.config.oracle_objects and pol.vla.state_dim == 10 + LABEL_DIM
    r = evaluate(tmp_path / "run", "open_door", episodes=1, workers=1, progress=False, image_size=16)
    assert r["episodes"] == 1 and r["per_episode"][0]["length"] > 0
    # what the evaluation's policy hands the decoder: the state, then the environment's objects
    seen, predict = [], Policy.predict
    monkeypatch.setattr(Policy, "predict", lambda self, tokens, state, seed=0, noise=None, **kw:
                        seen.append(state.clone()) or predict(self, tokens, state, seed, noise, **kw))
    env = TaskEnv("pick_place", 0, 0, 5, image_size=16)
    obs = env.reset()
    chunks = checkpoint_policy(tmp_path / "run")([env.render()], [obs], [env.instruction], [(5, 0)])
    env.close()
    assert obs["objects"].any() and chunks[0].shape == (16, 7)
    np.testing.assert_allclose(seen[0][0].numpy(), np.concatenate([obs["state"], obs["objects"]]), rtol=1e-6)
    # a config that says oracle_objects for a model with a plain state is refused in one line
    plain = tmp_path / "plain"
    train(data, bb, plain, cfg.replace(oracle_objects=False), progress=False)
    info = json.loads((plain / "config.json").read_text())
    info["config"]["oracle_objects"] = True
    (plain / "config.json").write_text(json.dumps(info))
    with pytest.raises(RsclvizError, match="oracle_objects with a 10-d state"):
        load_policy(plain)
    with pytest.raises(RsclvizError, match="oracle_objects is an action-only diagnostic the pipeline does not run"):
        PipelineConfig(train_settings=(("oracle_objects", True),))
    toml = tmp_path / "oracle.toml"
    toml.write_text("size = 'tiny'\noracle_objects = true\nsteps = 2\nbatch_size = 8\n")
    foreign = make_dataset(tmp_path / "foreign")       # a LeRobot dataset not made by the generator
    fbb = make_backbone(tmp_path / "fbb", foreign)
    assert main(["train", "--data", str(foreign), "--backbone", str(fbb), "--out", str(tmp_path / "r2"),
                 "--config", str(toml), "--no-rscl"]) == 2
    err = capsys.readouterr().err
    assert "oracle_objects needs a dataset made by `rsclviz generate`" in err and "Traceback" not in err
    assert main(["train", "--data", str(data), "--backbone", str(bb), "--out", str(tmp_path / "r3"),
                 "--config", str(toml)]) == 2
    assert "set rscl = false" in capsys.readouterr().err


def test_oracle_noise_perturbs_only_present_objects_and_needs_the_oracle():
    import torch

    from rsclviz.train.trainer import oracle_noisy

    with pytest.raises(RsclvizError, match="oracle_noise .* needs oracle_objects = true"):
        TrainConfig.for_size("tiny", rscl=False, oracle_noise=0.01)
    with pytest.raises(RsclvizError, match="oracle_noise must be <= 0.5"):
        TrainConfig.for_size("tiny", rscl=False, oracle_objects=True, oracle_noise=1.0)
    state = torch.zeros(4096, 10 + LABEL_DIM)
    state[:, :10] = 0.3
    state[:, 10:13] = 0.1                                # the reach target present, the rest absent
    out = oracle_noisy(state, 0.02, seed=0, step=7, batch_size=4096)
    d = out - state
    assert torch.equal(d[:, :10], torch.zeros(4096, 10)) and torch.equal(d[:, 13:], torch.zeros(4096, LABEL_DIM - 3))
    assert abs(d[:, 10:13].std().item() - 0.02) < 0.001 and abs(d[:, 10:13].mean().item()) < 0.001
    # deterministic in (seed, step); a rank's half of the global batch is the global batch's half
    assert torch.equal(out, oracle_noisy(state, 0.02, seed=0, step=7, batch_size=4096))
    assert not torch.equal(out, oracle_noisy(state, 0.02, seed=0, step=8, batch_size=4096))
    half = oracle_noisy(state[2048:], 0.02, seed=0, step=7, batch_size=4096, offset=2048)
    assert torch.equal(half, out[2048:])


def test_evaluation_noise_of_the_analysis_leaves_absent_objects_and_repeats_per_key():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
    from oracle_noise import noisy

    o = np.zeros(LABEL_DIM)
    o[3:6] = [0.1, -0.2, 0.05]
    a = noisy(o, 0.01, 0, (5, 2))
    assert np.array_equal(a[[i for i in range(LABEL_DIM) if i not in (3, 4, 5)]], np.zeros(LABEL_DIM - 3))
    assert not np.allclose(a[3:6], o[3:6]) and np.abs(a[3:6] - o[3:6]).max() < 0.06
    np.testing.assert_array_equal(a, noisy(o, 0.01, 0, (5, 2)))
    assert not np.array_equal(a, noisy(o, 0.01, 0, (5, 3)))
    np.testing.assert_array_equal(noisy(o, 0.0, 0, (5, 2)), o)
