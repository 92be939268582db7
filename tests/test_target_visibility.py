"""analyses/target_visibility.py: the target's pixel mask on real renders (it finds the target,
and nothing once the target is hidden), and the failure split by visibility."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from target_visibility import run_failures, target_mask, visibility_rows  # noqa: E402


def test_the_mask_finds_the_target_and_nothing_else_in_every_family():
    from rsclviz.evaluate import eval_episodes
    from rsclviz.sim.env import TaskEnv

    for ep in eval_episodes("reach", 8, (0, 1, 2, 3), 0):   # two episodes of each family
        env = TaskEnv(ep.task, ep.family, ep.variant, ep.seed, image_size=96)
        try:
            env.reset()
            seen = {c: int(target_mask(im).sum()) for c, im in env.render().items()}
            gid = mujoco.mj_name2id(env.view.model, mujoco.mjtObj.mjOBJ_GEOM, "target_sphere")
            env.view.model.geom_rgba[gid, 3] = 0.0          # the same frame without the target
            hidden = {c: int(target_mask(im).sum()) for c, im in env.render().items()}
        finally:
            env.close()
        assert max(seen.values()) >= 2, (ep.index, seen)
        assert hidden == {c: 0 for c in seen}, (ep.index, hidden)


def test_the_target_colour_under_lighting_is_masked_and_scene_colours_are_not():
    from rsclviz.sim.tasks.reach import TARGET_RGBA

    rgb = np.array([float(x) for x in TARGET_RGBA.split()[:3]])
    shades = np.stack([np.clip(255 * rgb * s, 0, 255) for s in (0.6, 0.8, 1.0)]).astype(np.uint8)
    assert target_mask(shades[None]).all()
    others = np.array([[[200, 40, 40], [40, 40, 200], [230, 230, 230], [120, 60, 20], [180, 60, 90]]], np.uint8)
    assert not target_mask(others).any()


def test_failures_split_by_what_the_first_frame_shows(tmp_path):
    pixels = {0: {"left_shoulder": 5, "right_shoulder": 4, "wrist": 30},
              1: {"left_shoulder": 5, "right_shoulder": 0, "wrist": 0},
              2: {"left_shoulder": 1, "right_shoulder": 9, "wrist": 1}}
    rows = visibility_rows(pixels, {0: 0, 1: 2, 2: 1}, n_runs=2)
    assert rows == [["2 of 2", "yes", "1", "0/2 = 0.0%", "0"], ["1 of 2", "no", "2", "3/4 = 75.0%", "1"]]
    run = tmp_path / "run"
    for name, execute, outcomes in (("eval_e16_reach", 16, [True, False]), ("eval_e4_reach", 4, [False, False])):
        (run / name).mkdir(parents=True)
        (run / name / "eval.json").write_text(json.dumps({
            "protocol": {"task": "reach", "seed": 0, "execute": execute}, "episodes": 2,
            "per_episode": [{"index": i, "success": s} for i, s in enumerate(outcomes)]}))
    assert run_failures([run], seed=0, execute=16, episodes=2) == {0: 0, 1: 1}
    assert run_failures([run, run], seed=0, execute=4, episodes=2) == {0: 2, 1: 2}
    with pytest.raises(SystemExit, match="0 reach evaluations with seed 1"):
        run_failures([run], seed=1, execute=16, episodes=2)
