"""The closed-loop scorer: expert actions succeed, zero actions fail, outcomes are seeded."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rsclviz.cli import main
from rsclviz.evaluate import eval_episodes, evaluate, rollout, summarize, wilson, zero_policy
from rsclviz.sim.rollout import FEATURE_NAMES, simulate


def replay_policy(actions: np.ndarray):
    """Plays back a fixed action sequence, 16 actions per call (open loop)."""
    pos = [0]

    def act(images, obs, instruction):
        chunk = actions[pos[0]:pos[0] + 16]
        pos[0] += len(chunk)
        return chunk if len(chunk) else np.zeros((16, 7))

    return act


@pytest.mark.parametrize("task", ["reach", "pick_place", "open_door"])
def test_expert_actions_succeed_and_zero_actions_fail(task):
    ep = eval_episodes(task, 1, (1,), seed=3)[0]
    expert = simulate(task, ep.seed)  # the scripted expert from the same initial state
    assert expert.success
    ok = rollout(replay_policy(expert.features["action"]), ep, image_size=32)
    assert ok["success"] and ok["length"] <= len(expert.features["action"])
    bad = rollout(zero_policy, ep, image_size=32)
    assert not bad["success"] and bad["length"] > len(expert.features["action"])


def test_batched_rollouts_step_episodes_independently_and_check_the_policy():
    from rsclviz.errors import RsclvizError
    from rsclviz.evaluate import rollout_batch

    eps = eval_episodes("reach", 3, (0, 1, 2), seed=3)
    experts = [simulate("reach", ep.seed).features["action"] for ep in eps]
    # episodes 0 and 1 replay their own expert's actions, episode 2 gets zeros
    players = {eps[0].seed: replay_policy(experts[0]), eps[1].seed: replay_policy(experts[1]),
               eps[2].seed: zero_policy}
    calls = []

    def policy(images, obs, texts, keys):
        calls.append(list(keys))
        return [players[k[0]](i, o, t) for i, o, t, k in zip(images, obs, texts, keys)]

    res = rollout_batch(policy, eps, image_size=16, record=True)
    assert [r["success"] for r in res] == [True, True, False]
    # each episode of the batch sees and does exactly what it does alone (renderers share one GL
    # context; episodes leave the batch at different steps)
    players = {eps[0].seed: replay_policy(experts[0]), eps[1].seed: replay_policy(experts[1]),
               eps[2].seed: zero_policy}
    for r, ep in zip(res, eps):
        alone = rollout(players[ep.seed], ep, image_size=16, record=True)
        assert alone["length"] == r["length"] and alone["final"] == r["final"]
        assert np.array_equal(alone["trajectory"]["states"], r["trajectory"]["states"])
        assert alone["trajectory"]["replan_steps"] == r["trajectory"]["replan_steps"]
        assert all(np.array_equal(a[c], b[c]) for a, b in zip(alone["trajectory"]["frames"], r["trajectory"]["frames"])
                   for c in a)
    assert res[2]["length"] == 140 and all(r["length"] <= len(a) for r, a in zip(res[:2], experts))
    assert calls[0] == [(e.seed, 0) for e in eps] and calls[1] == [(e.seed, 1) for e in eps]
    assert [k for k, _ in calls[-1]] == [eps[2].seed]  # finished episodes leave the batch
    with pytest.raises(RsclvizError, match="returned 1 action chunks for 3 episodes"):
        rollout_batch(lambda i, o, t, k: [np.zeros((16, 7))], eps, image_size=16)


def test_episodes_are_fixed_by_the_seed_and_held_out_scenes_are_new():
    a = eval_episodes("reach", 6, (0, 1, 2, 3), seed=0)
    assert a == eval_episodes("reach", 6, (0, 1, 2, 3), seed=0)
    assert a != eval_episodes("reach", 6, (0, 1, 2, 3), seed=1)
    assert [e.family for e in a] == [0, 1, 2, 3, 0, 1]
    held = eval_episodes("reach", 6, (0, 1, 2, 3), seed=0, held_out=True)
    assert [e.seed for e in held] == [e.seed for e in a]  # same initial states, new scenes
    assert all(h.variant >= 10 ** 12 for h in held) and all(e.variant < 10 ** 6 for e in a)


def test_wilson_interval_and_summary():
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-3)
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    res = [{"index": i, "family": i % 2, "success": i < 3, "length": 10 + i} for i in range(6)]
    s = summarize(res, task="reach")
    assert s["successes"] == 3 and s["success_rate"] == 0.5
    assert s["per_family"]["wide_tabletop"]["successes"] == 2


def test_cli_zero_policy_writes_eval_json(tmp_path, capsys):
    assert main(["evaluate", "zero", "--task", "reach", "--episodes", "2", "--workers", "1",
                 "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "eval.json").read_text())
    assert res["successes"] == 0 and len(res["per_episode"]) == 2
    assert main(["evaluate", "zero", "--task", "fly"]) == 2
    assert "--task" in capsys.readouterr().err
    assert main(["evaluate", "zero", "--task", "reach", "--batch", "0"]) == 2
    assert "--batch must be >= 1" in capsys.readouterr().err
    assert main(["evaluate", "zero", "--task", "reach", "--seed", "-1"]) == 2
    assert "--seed must be >= 0" in capsys.readouterr().err


@pytest.mark.filterwarnings("error::DeprecationWarning")
def test_record_rrd_holds_cameras_states_and_actions(tmp_path):
    pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is not installed")
    from rsclviz.evaluate import evaluate
    from rsclviz.viz.rerun_compat import read_recording

    res = evaluate("zero", "reach", episodes=2, workers=1, progress=False,
                   record_rrd=tmp_path / "rollouts.rrd", image_size=32)
    assert res["episodes"] == 2 and "trajectory" not in res["per_episode"][0]
    rows: dict = {}
    for (entity, _static), batches in read_recording(tmp_path / "rollouts.rrd").items():
        rows[entity] = rows.get(entity, 0) + sum(rb.num_rows for rb in batches)
    length = res["per_episode"][0]["length"]
    assert rows["/rollouts/ep_000/state/eef_x"] == length + 1  # the initial state, then each step
    assert rows[f"/rollouts/ep_000/action/{FEATURE_NAMES['action'][0]}"] == length
    cams = [p for p in rows if p.startswith("/rollouts/ep_001/camera/")]
    assert len(cams) == 3 and all(rows[c] >= length // 16 for c in cams)  # a frame per re-plan
    assert "/rollouts/ep_001/info" in rows


def test_dead_workers_raise_instead_of_hanging():
    # regression: with mp.Pool, workers that cannot start (spawn re-imports a __main__ read from
    # stdin) were respawned forever and evaluate() hung
    import subprocess
    import sys

    code = ("from rsclviz.evaluate import evaluate\n"
            "try:\n    evaluate('zero', 'reach', episodes=2, workers=2, progress=False)\n"
            "except Exception as e:\n    print(type(e).__name__, e)\n")
    r = subprocess.run([sys.executable, "-"], input=code, capture_output=True, text=True, timeout=120)
    assert "RsclvizError an evaluation worker process died" in r.stdout


@pytest.mark.slow
def test_tiny_policy_trained_on_a_handful_of_reach_episodes_beats_the_zero_policy(tmp_path):
    """End to end: generate 8 reach demonstrations (feedback expert), train the tiny model on
    them, and roll it out from the same 8 initial states (--states-from), under 3 evaluation
    seeds (flow noise). The tiny 32x32 backbone cannot localize new targets (held-out states
    fail, see the README), so this measures whether training, the checkpoint, action chunking and
    the rollout work together: a broken link (action units, normalisation, chunk timing, camera
    order) drops the success rate to the zero policy's 0 (deterministic: 0/8, counted once per
    evaluation seed). Measured 2026-12-21 at 1500 steps, evaluation batch 4: 18/24 for training seeds 0 and 1
    (6, 6, 6 and 5, 7, 6 per evaluation seed); the scripted expert's demonstrations give 9/24 at
    1500 steps and 13/24 at 3000 (seed 0), the reason this test uses the feedback expert. The
    bar: >= 6/24 (25%), which is also one-sided Fisher p < 0.05 against 0/24 if the rollouts
    were independent (they share 8 initial states)."""
    from scipy.stats import fisher_exact

    from rsclviz.train.pretrain import pretrain_backbone
    from rsclviz.model.config import TrainConfig
    from rsclviz.sim.generate import generate
    from rsclviz.sim.plan import make_args
    from rsclviz.train.trainer import train

    data, bb, run = tmp_path / "data", tmp_path / "bb", tmp_path / "run"
    generate(data, make_args(preset=None, episodes=8, tasks="reach", families="0", image_size=32,
                             seed=0, replay_from=None, expert="feedback"), workers=1, progress=False)
    pretrain_backbone(data, bb, size="tiny", steps=50, progress=False)
    train(data, bb, run, TrainConfig.for_size("tiny", steps=1500, lr=3e-3, batch_size=32, rscl=False,
                                              ckpt_every=1500), progress=False)
    assert main(["evaluate", str(run), "--task", "reach", "--episodes", "8", "--states-from", str(data),
                 "--workers", "1", "--out", str(tmp_path / "ev")]) == 0
    first = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert first["protocol"]["states_from"] == str(data)
    runs = [first] + [evaluate(run, "reach", episodes=8, seed=s, workers=1, batch=4, progress=False,
                               states_from=data) for s in (1, 2)]
    zero = evaluate("zero", "reach", episodes=8, workers=1, progress=False, states_from=data, image_size=32)
    assert all([e["seed"] for e in r["per_episode"]] == [e["seed"] for e in zero["per_episode"]] for r in runs)
    assert zero["successes"] == 0
    k, n = sum(r["successes"] for r in runs), 24
    p = fisher_exact([[k, n - k], [0, n]], alternative="greater")[1]
    assert k >= 6 and p < 0.05, (k, [[e["final"] for e in r["per_episode"]] for r in runs])
    # outcomes are a function of the episodes, the seed and the batch grouping, not of the workers
    # (regression: the noise seed was a per-process call counter, so it depended on scheduling)
    two = evaluate(run, "reach", episodes=8, seed=2, workers=2, batch=4, progress=False, states_from=data)
    assert two["per_episode"] == runs[2]["per_episode"]


def test_states_from_reads_a_generated_dataset_and_rejects_others(tmp_path, capsys, make_dataset):
    from rsclviz.evaluate import HELD_OUT_BASE, dataset_episodes
    from rsclviz.sim.generate import generate
    from rsclviz.sim.plan import make_args

    from rsclviz.datasets.reader import open_dataset

    data = tmp_path / "data"
    generate(data, make_args(preset=None, episodes=3, tasks="reach,open_door,pick_place", families=None,
                             image_size=16, seed=0, replay_from=None), workers=1, progress=False)
    metas = [open_dataset(data).episode_meta(i) for i in range(3)]
    reach = [m for m in metas if m["task_name"] == "reach"]
    eps = dataset_episodes(data, "reach", 5, (0, 1, 2, 3))
    assert [(e.seed, e.family, e.variant) for e in eps] == [(m["seed"], m["family"], m["variant"]) for m in reach]
    held = dataset_episodes(data, "reach", 5, (0, 1, 2, 3), held_out=True)
    assert [e.seed for e in held] == [e.seed for e in eps] and all(e.variant >= HELD_OUT_BASE for e in held)
    fam = reach[0]["family"]
    others = tuple(f for f in range(4) if f != fam)
    assert main(["evaluate", "zero", "--task", "reach", "--states-from", str(data), "--workers", "1",
                 "--families", ",".join(map(str, others))]) == 2
    assert "no reach episodes in scene families" in capsys.readouterr().err
    foreign = make_dataset(tmp_path / "foreign")  # a LeRobot dataset not made by the generator
    assert main(["evaluate", "zero", "--task", "reach", "--states-from", str(foreign), "--workers", "1"]) == 2
    assert "needs a dataset made by `rsclviz generate`" in capsys.readouterr().err
