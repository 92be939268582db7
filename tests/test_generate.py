"""`rsclviz generate`: the plan, the staged and resumable generation, replay, CLI errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from rsclviz.cli import main
from rsclviz.datasets.reader import open_dataset
from rsclviz.errors import RsclvizError
from rsclviz.sim import staging
from rsclviz.sim.generate import generate
from rsclviz.sim.plan import make_args, plan_generation
from rsclviz.sim.rollout import FEATURE_NAMES, generate_episode

SMALL = dict(preset=None, episodes=5, tasks=None, families=None, image_size=24, seed=3, replay_from=None)
CLI_SMALL = ["--episodes", "5", "--image-size", "24", "--seed", "3", "--no-progress"]


def _args(**kw):
    return make_args(**{**SMALL, **kw})


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """An uninterrupted in-process run: 5 episodes, 24x24."""
    out = tmp_path_factory.mktemp("gen") / "small"
    result = generate(out, _args(), workers=1, progress=False)
    assert result.episodes == 5 and result.made == 5
    assert not staging.staging_dir(out).exists()
    return out


# -- the plan ----------------------------------------------------------------------------------
def test_paper_preset_spreads_episodes_over_tasks_and_families():
    specs = plan_generation(make_args(**{**SMALL, "preset": "paper", "episodes": None, "image_size": 96}))
    assert len(specs) == 240
    assert Counter(s.task for s in specs) == {"open_door": 80, "pick_place": 80, "reach": 80}
    assert set(Counter((s.task, s.family) for s in specs).values()) == {20}
    assert len({s.variant for s in specs}) == 240 and len({s.seed for s in specs}) == 240
    assert [s.index for s in specs] == list(range(240))
    quick = plan_generation(make_args(**{**SMALL, "preset": "quick", "episodes": None}))
    assert set(Counter((s.task, s.family) for s in quick).values()) == {2}
    tiny = plan_generation(_args(episodes=3))
    assert [s.family for s in tiny] == [0, 1, 2]  # small runs still cover several families
    other_seed = plan_generation(_args(seed=4))
    assert not {s.variant for s in other_seed} & {s.variant for s in plan_generation(_args())}


def test_feedback_expert_is_recorded_where_it_changes_the_data(tmp_path):
    assert "expert" not in _args().to_json()  # the default's arguments (and digests) predate it
    args = _args(episodes=2, tasks="reach", expert="feedback")
    assert args.to_json()["expert"] == "feedback"
    assert {s.expert for s in plan_generation(args)} == {"feedback"}
    out = tmp_path / "fb"
    generate(out, args, workers=1, progress=False)
    ep = open_dataset(out).load_episode(0, images=False)
    assert ep.meta["expert"] == "feedback" and ep.meta["success"]
    assert [p["name"] for p in ep.meta["phases"]] == ["approach", "hold"]
    # a staged scripted run is not resumed as a feedback one
    stage = staging.staging_dir(tmp_path / "x")
    staging.open_stage(stage, _args(episodes=2, tasks="reach").to_json())
    with pytest.raises(RsclvizError, match=r"\(expert: None there, 'feedback' now\)"):
        staging.open_stage(stage, args.to_json())


@pytest.mark.parametrize("kw, message", [
    (dict(preset="huge"), "unknown preset"),
    (dict(tasks="reach,swim"), "unknown task 'swim'"),
    (dict(tasks="reach,reach"), "listed twice"),
    (dict(tasks="reach,"), "empty item"),
    (dict(families="0,9"), "families: unknown scene family '9'"),
    (dict(families="1,stove_front_right"), "listed twice"),
    (dict(episodes=0), "episodes must be >= 1"),
    (dict(image_size=8), "image_size must be in 16..1024"),
    (dict(seed=-1), "seed must be >= 0"),
    (dict(replay_from="x", tasks="reach"), "do not apply with `replay_from`"),
    (dict(expert="oracle"), "expert: unknown expert 'oracle' (choose from scripted, feedback"),
    (dict(replay_from="x", expert="feedback"), "`expert` does not apply with `replay_from`"),
    (dict(pushes=0.1), "pushes need the feedback expert"),
    (dict(expert="feedback", pushes=-0.1), "pushes must be >= 0"),
])
def test_bad_arguments_are_one_line_errors(kw, message):
    with pytest.raises(RsclvizError, match=message.replace("(", r"\(")) as e:
        _args(**kw)
    assert "\n" not in str(e.value)


def test_cli_messages_name_the_flags(tmp_path, capsys):
    from rsclviz.cli import main

    assert main(["generate", "--out", str(tmp_path / "d"), "--image-size", "8"]) == 2
    assert "--image-size must be in 16..1024" in capsys.readouterr().err
    assert main(["generate", "--out", str(tmp_path / "d"), "--replay-from", "x", "--tasks", "reach"]) == 2
    assert "--preset and --tasks do not apply with --replay-from" in capsys.readouterr().err


# -- generation --------------------------------------------------------------------------------
def test_dataset_holds_the_deterministic_episodes(small):
    ds = open_dataset(small)
    assert ds.num_episodes == 5 and ds.cameras == ["left_shoulder", "right_shoulder", "wrist"]
    assert ds.meta["feature_names"] == FEATURE_NAMES
    for spec in plan_generation(_args()):
        ep = ds.load_episode(spec.index)
        ref = generate_episode(spec)  # same spec -> the same arrays, in another run
        for k in ref.features:
            np.testing.assert_array_equal(ep.features[k], ref.features[k])
        for cam in ref.images:
            np.testing.assert_array_equal(ep.images[cam], ref.images[cam])
        meta = ds.episode_meta(spec.index)
        assert meta["success"] is True and meta["task_name"] == spec.task
        assert (meta["family"], meta["variant"], meta["seed"]) == (spec.family, spec.variant, spec.seed)
        assert meta["family_name"] and meta["success_criterion"] and meta["layout"]
        assert ep.task == ref.task


def test_killed_run_resumes_to_the_same_dataset(small, tmp_path):
    """Kill a real `rsclviz generate` after its first staged episode, rerun with two workers."""
    out = tmp_path / "resumed"
    stage = staging.staging_dir(out)
    cmd = [sys.executable, "-m", "rsclviz", "generate", "--out", str(out), *CLI_SMALL, "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "RSCLVIZ_DEBUG": "0"})
    try:
        deadline = time.monotonic() + 300   # a bound for a slow, loaded machine: the loop leaves at the first episode
        while not (stage.is_dir() and staging.finished(stage)) and time.monotonic() < deadline:
            assert proc.poll() is None, "generate ended before it could be killed"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    done = staging.finished(stage)
    assert 1 <= len(done) < 5 and not out.exists()
    (stage / f"episode_{done[0]:06d}.npz").unlink()           # lose a finished one too
    (stage / ".episode_000004.npz.dead.tmp.npz").write_bytes(b"half-written")  # and a torn write

    assert main(["generate", "--out", str(out), *CLI_SMALL, "--workers", "2"]) == 0
    assert _files(out) == _files(small)
    assert not stage.exists()


def test_other_arguments_do_not_resume_a_staged_run(tmp_path):
    out = tmp_path / "x"
    staging.open_stage(staging.staging_dir(out), _args().to_json())
    with pytest.raises(RsclvizError, match=r"different arguments \(episodes: 5 there, 4 now\)"):
        generate(out, _args(episodes=4), workers=1, progress=False)


def test_existing_output_needs_overwrite(small, capsys):
    assert main(["generate", "--out", str(small), *CLI_SMALL]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"rsclviz: error: {small}: already exists (pass --overwrite to replace it)"


# -- replay ------------------------------------------------------------------------------------
def test_replay_redraws_the_same_motion_in_other_scenes(small, tmp_path):
    src = open_dataset(small)
    same = tmp_path / "same"
    assert main(["generate", "--replay-from", str(small), "--out", str(same), "--image-size", "24",
                 "--seed", "3", "--workers", "1", "--no-progress"]) == 0
    oven = tmp_path / "oven"
    assert main(["generate", "--replay-from", str(small), "--out", str(oven), "--families", "oven_front",
                 "--episodes", "3", "--image-size", "32", "--workers", "1", "--no-progress"]) == 0
    a, b = open_dataset(same), open_dataset(oven)
    assert a.num_episodes == 5 and b.num_episodes == 3
    for i in range(3):
        s, r_same, r_oven = src.load_episode(i), a.load_episode(i), b.load_episode(i)
        for cam in s.images:  # replaying into the source's own scenes reproduces it bit for bit
            np.testing.assert_array_equal(r_same.images[cam], s.images[cam])
            assert r_oven.images[cam].shape == (len(s.images[cam]), 32, 32, 3)
        for k in s.features:  # the motion is the stored one, whatever the scene
            np.testing.assert_array_equal(r_oven.features[k], s.features[k])
        m = b.episode_meta(i)
        assert m["family_name"] == "oven_front" and m["replay_of"]["episode"] == i
        assert m["layout"] == src.episode_meta(i)["layout"]


def test_replay_refuses_datasets_it_cannot_replay(small, tmp_path, capsys):
    assert main(["generate", "--replay-from", str(small), "--out", str(small)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["generate", "--replay-from", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "no such dataset" in capsys.readouterr().err
    assert main(["generate", "--replay-from", str(small), "--out", str(tmp_path / "o"), "--episodes", "9"]) == 2
    assert "--episodes must be <= 5" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "fly"], "--tasks: unknown task 'fly'"),
    (["--families", "moon"], "families: unknown scene family 'moon'"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--preset", "big"], "--preset: unknown preset 'big'"),
])
def test_cli_errors_exit_2_with_one_line(tmp_path, capsys, argv, message):
    assert main(["generate", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rsclviz: error: ") and message in err
    assert not (tmp_path / "o").exists()
