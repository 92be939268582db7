"""Perceived objects (`TrainConfig.perceived_objects`): the decoder's state gets the frozen
grounding backbone's own object estimates relative to the TCP, computed from the tokens the model
is conditioned on; the readout is the saved head, frozen, and the option refuses what it cannot
mean."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rsclviz.cli import main
from rsclviz.errors import RsclvizError
from rsclviz.model.config import TrainConfig
from rsclviz.sim.annotated import LABEL_DIM, label_slices


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Three generated episodes (one per task, 16 x 16 frames), a tiny grounding backbone (with its
    head) and a tiny SimCLR backbone (without) on them."""
    from rsclviz.sim.generate import generate
    from rsclviz.sim.plan import make_args
    from rsclviz.train.pretrain import pretrain_backbone

    root = tmp_path_factory.mktemp("perceived")
    data = root / "data"
    generate(data, make_args(preset=None, episodes=3, tasks="reach,open_door,pick_place", families="0",
                             image_size=16, seed=0, replay_from=None, expert="feedback"),
             workers=1, progress=False)
    pretrain_backbone(data, root / "gbb", size="tiny", steps=3, batch_size=16, scenes=6, objective="grounding",
                      workers=1, progress=False)
    pretrain_backbone(data, root / "sbb", size="tiny", steps=2, batch_size=16, progress=False)
    return data, root / "gbb", root / "sbb"


def _frames(data, n: int = 6):
    from rsclviz.datasets.reader import open_dataset

    ds = open_dataset(data)
    i = ds.episode_indices[0]
    e = ds.load_episode(i, images=True)
    imgs = np.stack([np.stack([e.images[c][t] for c in ds.cameras]) for t in range(n)])
    return ds, imgs, np.array(e.features["observation.state"][:n], np.float32), e.task


def test_the_readout_is_the_grounding_head_on_the_frames_minus_the_tcp(generated):
    """Two paths: the readout on the conditioning tokens (text, image tokens and position code, as
    the cache holds them) and the saved head on the backbone's image tokens of the same frames;
    each label coordinate is taken relative to the TCP's matching axis; the instruction does not
    move the estimates."""
    from rsclviz.model.backbone import load_backbone, preprocess
    from rsclviz.train.pretrain import HEAD, image_features, load_head
    from rsclviz.train.trainer import object_readout

    data, gbb, _ = generated
    ds, imgs, state, task = _frames(data)
    bb = load_backbone(gbb)
    bb.set_cameras(ds.cameras)
    ro = object_readout(gbb, bb, len(ds.cameras))
    tokens = bb.encode(imgs, [task] * len(imgs)).tokens
    head, mean, scale = load_head(gbb / HEAD)
    x = preprocess(torch.from_numpy(imgs).flatten(0, 1), bb.cfg.image_size).reshape(
        len(imgs), len(ds.cameras), 3, bb.cfg.image_size, bb.cfg.image_size)
    with torch.no_grad():
        world = head(image_features(bb, x)) * scale + mean
    torch.testing.assert_close(ro.positions(tokens), world, rtol=1e-4, atol=1e-5)
    rel = ro(tokens, torch.from_numpy(state))
    for name, sl in label_slices().items():
        n = sl.stop - sl.start
        torch.testing.assert_close(rel[:, sl], world[:, sl] - torch.from_numpy(state[:, :n]), rtol=1e-4, atol=1e-5)
    other = bb.encode(imgs, ["a different instruction entirely"] * len(imgs)).tokens
    assert not torch.equal(other, tokens)
    torch.testing.assert_close(ro.positions(other), ro.positions(tokens))


def test_a_perceived_model_trains_with_rscl_reloads_and_evaluates(generated, tmp_path, monkeypatch):
    from rsclviz.evaluate import checkpoint_policy, evaluate
    from rsclviz.policy import Policy, load_policy
    from rsclviz.sim.env import TaskEnv
    from rsclviz.train.pretrain import HEAD, load_head
    from rsclviz.train.trainer import train

    data, gbb, _ = generated
    cfg = TrainConfig.for_size("tiny", steps=4, batch_size=8, perceived_objects=True, ckpt_every=4)
    s = train(data, gbb, tmp_path / "run", cfg, progress=False)
    assert s["last"]["rscl"] is not None and np.isfinite(s["last"]["loss"])
    info = json.loads((tmp_path / "run" / "config.json").read_text())
    assert info["model"]["readout"]["dim"] == LABEL_DIM and info["model"]["state_dim"] == 10
    pol = load_policy(tmp_path / "run")
    assert pol.vla.readout is not None and pol.vla.dit.state_encoder[0].in_features == 10 + LABEL_DIM
    head, mean, _ = load_head(gbb / HEAD)
    torch.testing.assert_close(pol.vla.readout.mean, mean)
    # the normaliser's range: each object's estimates over the frames of its own task only (what
    # the head says about absent objects is unconstrained), computed here episode by episode
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.sim.annotated import label_mask

    ds = open_dataset(data)
    ests, owns = [], []
    for i in ds.episode_indices:
        e = ds.load_episode(i, images=True)
        imgs = np.stack([e.images[c] for c in pol.backbone.cameras], axis=1)
        st = torch.from_numpy(np.array(e.features["observation.state"], np.float32))
        with torch.no_grad():
            ests.append(pol.vla.readout(pol.encode(imgs, [e.task] * e.length), st).numpy())
        owns.append(np.broadcast_to(label_mask(ds.episode_meta(i)["task_name"]) > 0, ests[-1].shape))
    est, own = np.concatenate(ests), np.concatenate(owns)
    lo, hi = np.where(own, est, np.inf).min(0), np.where(own, est, -np.inf).max(0)
    np.testing.assert_allclose(pol.vla.object_norm.lo.numpy(), lo, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(pol.vla.object_norm.hi.numpy(), hi, rtol=1e-4, atol=1e-5)
    assert (est.min(0) < lo - 1e-4).any() or (est.max(0) > hi + 1e-4).any()   # all frames: wider
    # the reloaded policy predicts what the trained model does
    _, imgs, state, task = _frames(data, 2)
    tokens = pol.encode(imgs, [task] * 2)
    noise = torch.randn(2, cfg.horizon, 7, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(pol.predict(tokens, torch.from_numpy(state), noise=noise),
                               s["vla"].predict(tokens, torch.from_numpy(state), noise=noise))
    # the evaluation hands the model the proprioceptive state only (the objects come from the frames)
    seen, predict = [], Policy.predict
    monkeypatch.setattr(Policy, "predict", lambda self, tokens, state, seed=0, noise=None, **kw:
                        seen.append(state.clone()) or predict(self, tokens, state, seed, noise, **kw))
    env = TaskEnv("reach", 0, 0, 5, image_size=16)
    obs = env.reset()
    chunks = checkpoint_policy(tmp_path / "run")([env.render()], [obs], [env.instruction], [(5, 0)])
    env.close()
    assert chunks[0].shape == (16, 7)
    np.testing.assert_allclose(seen[0][0].numpy(), obs["state"], rtol=1e-6)
    monkeypatch.undo()
    r = evaluate(tmp_path / "run", "reach", episodes=1, workers=1, progress=False, image_size=16)
    assert r["episodes"] == 1 and r["per_episode"][0]["length"] > 0
    # a config that disagrees with the weights about the readout is refused in one line
    info["config"]["perceived_objects"] = False
    (tmp_path / "run" / "config.json").write_text(json.dumps(info))
    with pytest.raises(RsclvizError, match="perceived_objects is False but the model has an object readout"):
        load_policy(tmp_path / "run")


def test_perceived_objects_refuses_a_backbone_without_a_head_and_the_oracle(generated, tmp_path, capsys):
    data, _, sbb = generated
    toml = tmp_path / "perceived.toml"
    toml.write_text("size = 'tiny'\nperceived_objects = true\nsteps = 2\nbatch_size = 8\n")
    assert main(["train", "--data", str(data), "--backbone", str(sbb), "--out", str(tmp_path / "r"),
                 "--config", str(toml)]) == 2
    err = capsys.readouterr().err
    assert "perceived_objects needs a grounding backbone with its head" in err and "Traceback" not in err
    assert not (tmp_path / "r" / "model.safetensors").exists()
    with pytest.raises(RsclvizError, match="exclude each other"):
        TrainConfig.for_size("tiny", perceived_objects=True, oracle_objects=True, rscl=False)


def test_the_pipeline_refuses_perceived_objects_without_a_grounding_backbone():
    from rsclviz.pipeline import PipelineConfig

    with pytest.raises(RsclvizError, match="perceived_objects reads the grounding backbone's head"):
        PipelineConfig(train_settings=(("perceived_objects", True),))
    PipelineConfig(backbone_objective="grounding", train_settings=(("perceived_objects", True),))   # accepted


def test_truth_training_feeds_the_true_positions_of_each_frames_own_objects(generated, tmp_path, monkeypatch):
    """perceived_training = "truth": in training the decoder reads each frame's own task objects at
    their true positions (computed here from the layout and environment state, independently of
    the trainer) and the head's estimates for the other tasks' objects; the saved model is an
    ordinary perceived-objects model (it reads the head at evaluation), with RS-CL's soft targets
    on the proprioceptive state alone."""
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.model.vla import VLA
    from rsclviz.policy import load_policy
    from rsclviz.sim.tasks.open_door import handle_pose
    from rsclviz.train.trainer import train

    data, gbb, _ = generated
    ds = open_dataset(data)
    truth, own = {}, {}
    sl = label_slices()
    for i in ds.episode_indices:
        e, meta = ds.load_episode(i, images=False), ds.episode_meta(i)
        st = np.array(e.features["observation.state"], np.float32)
        env = np.array(e.features["observation.environment_state"], np.float32)
        y, m = np.zeros((e.length, LABEL_DIM), np.float32), np.zeros(LABEL_DIM, bool)
        if meta["task_name"] == "reach":
            y[:, sl["target"]] = np.asarray(meta["layout"]["target"]) - st[:, :3]
            m[sl["target"]] = True
        elif meta["task_name"] == "pick_place":
            y[:, sl["cube"]] = env[:, 1:4] - st[:, :3]
            y[:, sl["place"]] = np.asarray(meta["layout"]["target_xy"]) - st[:, :2]
            m[sl["cube"]] = m[sl["place"]] = True
        else:
            y[:, sl["handle"]] = np.stack([handle_pose(meta["layout"], float(a))[0] for a in env[:, 0]]) - st[:, :3]
            m[sl["handle"]] = True
        for t in range(e.length):
            truth[(i, t)], own[(i, t)] = y[t], m
    seen, decoder_state = [], VLA.decoder_state
    monkeypatch.setattr(VLA, "decoder_state", lambda self, tokens, state, t=None, o=None:
                        seen.append((self, tokens, state, t, o)) or decoder_state(self, tokens, state, t, o))
    cfg = TrainConfig.for_size("tiny", steps=2, batch_size=8, perceived_objects=True,
                               perceived_training="truth", ckpt_every=2)
    s = train(data, gbb, tmp_path / "run", cfg, progress=False)
    monkeypatch.undo()
    assert s["last"]["rscl"] is not None and np.isfinite(s["last"]["loss"])
    assert len(seen) == 2
    from rsclviz.train.data import global_rows

    n = sum(ds.episode_length(i) for i in ds.episode_indices)
    keys = [(i, t) for i in ds.episode_indices for t in range(ds.episode_length(i))]
    for step, (vla, tokens, state, t, o) in enumerate(seen, 1):
        rows = global_rows(step, 8, n, cfg.seed)
        want_truth = np.stack([truth[keys[r]] for r in rows])
        want_own = np.stack([own[keys[r]] for r in rows])
        assert state.shape == (8, 10)
        np.testing.assert_array_equal(o.numpy(), want_own)
        np.testing.assert_allclose(t.numpy()[want_own], want_truth[want_own], rtol=1e-5, atol=1e-6)
        with torch.no_grad():
            est = vla.readout(tokens, state)
            got = decoder_state(vla, tokens, state, t, o)
            want = torch.where(torch.from_numpy(want_own), torch.from_numpy(want_truth), est)
        torch.testing.assert_close(got[:, 10:], vla.object_norm(want))
        assert not torch.allclose(got[:, 10:], decoder_state(vla, tokens, state)[:, 10:])   # not the head
    pol = load_policy(tmp_path / "run")
    assert pol.config.perceived_training == "truth" and pol.vla.readout is not None
    _, imgs, st, task = _frames(data, 2)
    tokens = pol.encode(imgs, [task] * 2)
    torch.testing.assert_close(pol.vla.decoder_state(tokens, torch.from_numpy(st)),
                               s["vla"].decoder_state(tokens, torch.from_numpy(st)))


def test_truth_training_needs_perceived_objects():
    with pytest.raises(RsclvizError, match="needs perceived_objects = true"):
        TrainConfig.for_size("tiny", perceived_training="truth")
    with pytest.raises(RsclvizError, match="perceived_training"):
        TrainConfig.for_size("tiny", perceived_objects=True, perceived_training="oracle")


def _reach_start(pol):
    """A reach episode's first observation, its rendered views and instruction, and the policy's
    head's estimate of the objects relative to the TCP there [LABEL_DIM]."""
    from rsclviz.sim.env import TaskEnv

    env = TaskEnv("reach", 0, 0, 5, image_size=16)
    obs = env.reset()
    img, instr = env.render(), env.instruction
    env.close()
    tokens = pol.encode(np.stack([img[c] for c in pol.backbone.cameras])[None], [instr])
    with torch.no_grad():
        said = pol.vla.readout(tokens, torch.as_tensor(obs["state"], dtype=torch.float32)[None])[0].numpy()
    return obs, img, instr, said


def test_the_truth_fed_rollout_policy_reads_the_simulators_objects_and_nothing_else(generated, tmp_path):
    """analyses/closed_loop_perception.py --feed truth: handed the head's own estimates as the
    observation's objects it reproduces the evaluator's chunks exactly (same noise, keys and
    executed actions); handed the truth it does not read the head for the owned coordinates (a
    changed head moves the evaluator's chunks, not its); the model is left as it was."""
    import sys
    from pathlib import Path

    from rsclviz.evaluate import checkpoint_policy
    from rsclviz.policy import load_policy
    from rsclviz.train.trainer import train

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
    from closed_loop_perception import owners_mask, truth_fed_policy

    data, gbb, _ = generated
    train(data, gbb, tmp_path / "run", TrainConfig.for_size("tiny", steps=2, batch_size=8, perceived_objects=True,
                                                            rscl=False, ckpt_every=2), progress=False)
    pol = load_policy(tmp_path / "run")
    assert owners_mask("reach").sum() == 3 and owners_mask("pick_place").sum() == 5
    obs, img, instr, said = _reach_start(pol)
    assert not np.allclose(said[:3], obs["objects"][:3], atol=1e-3)     # the tiny head is off
    key = [(5, 2)]
    evaluator = checkpoint_policy(tmp_path / "run", execute=8, seed=3)
    fed = truth_fed_policy(pol, owners_mask("reach"), seed=3, execute=8)
    as_head = dict(obs, objects=said.astype(np.float64))
    np.testing.assert_allclose(fed([img], [as_head], [instr], key)[0], evaluator([img], [obs], [instr], key)[0],
                               rtol=1e-5, atol=1e-6)
    assert "decoder_state" not in vars(pol.vla)
    truth = fed([img], [obs], [instr], key)[0]
    assert truth.shape == (8, 7) and not np.allclose(truth, evaluator([img], [obs], [instr], key)[0], atol=1e-4)
    # a different head: the chunks fed the truth for every coordinate stay, those fed none move
    everything = np.ones_like(owners_mask("reach"))
    fed_all, fed_none = (truth_fed_policy(pol, m, seed=3, execute=8) for m in (everything, ~everything))
    before_all, before_none = fed_all([img], [obs], [instr], key)[0], fed_none([img], [obs], [instr], key)[0]
    with torch.no_grad():
        pol.vla.readout.mean.add_(0.05)
    np.testing.assert_allclose(fed_all([img], [obs], [instr], key)[0], before_all, rtol=1e-6, atol=1e-6)
    assert not np.allclose(fed_none([img], [obs], [instr], key)[0], before_none, atol=1e-4)


def test_own_task_training_reads_only_each_frames_own_objects(generated, tmp_path, monkeypatch):
    """perceived_own_task: in training (head estimates) the decoder reads each frame's own task's
    coordinates as the head gives them and 0 (mid-range) for the other tasks'; the owners are the
    frames' episode tasks (`label_mask`), computed here independently of the trainer."""
    from rsclviz.datasets.reader import open_dataset
    from rsclviz.model.vla import VLA
    from rsclviz.sim.annotated import label_mask
    from rsclviz.train.data import global_rows
    from rsclviz.train.trainer import train

    data, gbb, _ = generated
    ds = open_dataset(data)
    own = [label_mask(ds.episode_meta(i)["task_name"]) > 0 for i in ds.episode_indices
           for _ in range(ds.episode_length(i))]
    seen, decoder_state = [], VLA.decoder_state
    monkeypatch.setattr(VLA, "decoder_state", lambda self, tokens, state, truth=None, owners=None:
                        seen.append((self, tokens, state, truth, owners))
                        or decoder_state(self, tokens, state, truth, owners))
    cfg = TrainConfig.for_size("tiny", steps=2, batch_size=8, perceived_objects=True, perceived_own_task=True,
                               rscl=False, ckpt_every=2)
    train(data, gbb, tmp_path / "run", cfg, progress=False)
    monkeypatch.undo()
    assert len(seen) == 2
    for step, (vla, tokens, state, truth, owners) in enumerate(seen, 1):
        want = np.stack([own[r] for r in global_rows(step, 8, len(own), cfg.seed)])
        assert truth is None and state.shape == (8, 10)
        np.testing.assert_array_equal(owners.numpy(), want)
        with torch.no_grad():
            got = decoder_state(vla, tokens, state, owners=owners)[:, 10:]
            est = vla.object_norm(vla.readout(tokens, state))
        torch.testing.assert_close(got[torch.from_numpy(want)], est[torch.from_numpy(want)])
        assert (got[torch.from_numpy(~want)] == 0).all() and (est[torch.from_numpy(~want)] != 0).any()


def test_an_own_task_policy_needs_the_instruction_and_ignores_the_other_tasks_objects(generated, tmp_path):
    """At prediction the instruction names the task: the chunks do not move when the head's
    estimates of the other tasks' objects do, and move with its own; without instructions, or
    with an instruction of no generated task, predict refuses in one line; the evaluator and the
    truth feed pass the instructions through."""
    import sys
    from pathlib import Path

    from rsclviz.datasets.reader import open_dataset
    from rsclviz.evaluate import checkpoint_policy, evaluate
    from rsclviz.extract import checkpoint_bundle
    from rsclviz.policy import load_policy
    from rsclviz.sim.annotated import instruction_owners, label_mask
    from rsclviz.sim.tasks import TASKS
    from rsclviz.train.trainer import train

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
    from closed_loop_perception import owners_mask, truth_fed_policy

    for name, task in TASKS.items():
        np.testing.assert_array_equal(instruction_owners([task.instruction])[0], label_mask(name) > 0)
    data, gbb, _ = generated
    train(data, gbb, tmp_path / "run", TrainConfig.for_size("tiny", steps=2, batch_size=8, perceived_objects=True,
                                                            perceived_own_task=True, ckpt_every=2), progress=False)
    pol = load_policy(tmp_path / "run")
    assert pol.config.perceived_own_task
    meta = checkpoint_bundle(tmp_path / "run", open_dataset(data), stride=50).meta   # the bundle says so too
    assert meta["perceived_objects"] and meta["perceived_own_task"] and meta["perceived_training"] == "head"
    _, imgs, state, task = _frames(data, 2)
    tokens, st = pol.encode(imgs, [task] * 2), torch.from_numpy(state)
    noise = torch.randn(2, pol.config.horizon, 7, generator=torch.Generator().manual_seed(1))
    with pytest.raises(RsclvizError, match="pass predict\\(..., instructions=...\\)"):
        pol.predict(tokens, st, noise=noise)
    with pytest.raises(RsclvizError, match="names none of the generated tasks"):
        pol.predict(tokens, st, noise=noise, instructions=["dance"] * 2)
    with pytest.raises(RsclvizError, match="1 instructions for 2 samples"):
        pol.predict(tokens, st, noise=noise, instructions=[task])
    reach = TASKS["reach"].instruction
    before = pol.predict(tokens, st, noise=noise, instructions=[reach] * 2)
    mean = pol.vla.readout.mean
    keep = mean.clone()
    with torch.no_grad():
        mean.add_(torch.from_numpy(~(label_mask("reach") > 0)).float() * 0.05)   # others' objects only
    torch.testing.assert_close(pol.predict(tokens, st, noise=noise, instructions=[reach] * 2), before)
    with torch.no_grad():
        mean.copy_(keep + torch.from_numpy(label_mask("reach")) * 0.05)          # reach's own
    assert not torch.allclose(pol.predict(tokens, st, noise=noise, instructions=[reach] * 2), before, atol=1e-4)
    with torch.no_grad():
        mean.copy_(keep)
    # the evaluator hands the policy the episode's instruction; the truth feed fed the head's own
    # estimates reproduces it
    obs, img, instr, said = _reach_start(pol)
    key = [(5, 1)]
    evaluator = checkpoint_policy(tmp_path / "run", execute=8, seed=2)([img], [obs], [instr], key)[0]
    fed = truth_fed_policy(pol, owners_mask("reach"), seed=2, execute=8)
    np.testing.assert_allclose(fed([img], [dict(obs, objects=said.astype(np.float64))], [instr], key)[0],
                               evaluator, rtol=1e-5, atol=1e-6)
    r = evaluate(tmp_path / "run", "reach", episodes=1, workers=1, progress=False, image_size=16)
    assert r["episodes"] == 1 and r["per_episode"][0]["length"] > 0


def test_own_task_needs_perceived_objects():
    with pytest.raises(RsclvizError, match="perceived_own_task .* needs perceived_objects = true"):
        TrainConfig.for_size("tiny", perceived_own_task=True)
    with pytest.raises(RsclvizError, match="perceived_own_task must be true or false"):
        TrainConfig.for_size("tiny", perceived_objects=True, perceived_own_task="yes")
