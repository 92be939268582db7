"""analyses/learning_curve.py: training minutes per checkpoint across resumed sessions, the
checkpoints it finds, and its table."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from learning_curve import checkpoints, curve_table, minutes_at, pipeline_tasks, training_minutes  # noqa: E402


def test_minutes_add_up_over_resumed_sessions():
    # session 1 logs steps 1..4 (kill after step 4, last checkpoint at 3); session 2 redoes 4..6
    log = [{"step": s, "time_s": t} for s, t in ((1, 6), (2, 12), (3, 18), (4, 24))] + \
          [{"step": s, "time_s": t} for s, t in ((4, 5), (5, 11), (6, 17))]
    curve = training_minutes(log)
    assert curve[:4] == [(1, 0.1), (2, 0.2), (3, 0.3), (4, 0.4)]
    assert [round(m * 60, 6) for _, m in curve[4:]] == [29, 35, 41]   # 24 s of session 1 added
    assert minutes_at(curve, 4) * 60 == 29         # the redone step's last record
    assert minutes_at(curve, 3) * 60 == 18
    assert round(minutes_at(curve, 100) * 60, 6) == 41   # a step past the log: the last record
    assert minutes_at(curve, 0) is None


def test_checkpoints_are_the_step_dirs_in_step_order(tmp_path):
    ck = tmp_path / "run" / "checkpoints"
    for name in ("step-00000200", "step-00000010", "latest.json", "step-x", "tmp-step-00000300"):
        (ck / name).mkdir(parents=True) if not name.endswith(".json") else (ck / name).write_text("{}")
    assert [(s, p.name) for s, p in checkpoints(tmp_path / "run")] == [(10, "step-00000010"), (200, "step-00000200")]
    assert checkpoints(tmp_path / "none") == []


def test_table_has_a_row_per_model_and_step_and_the_zero_policy_last():
    pt = lambda model, step, task, k: {"model": model, "step": step, "minutes": None if model == "zero" else step / 100,  # noqa: E731
                                       "task": task, "successes": k, "episodes": 4, "success_rate": k / 4,
                                       "ci95": [0.0, 1.0]}
    points = [pt("rscl-seed0", 200, "reach", 3), pt("zero", 0, "reach", 0), pt("rscl-seed0", 100, "reach", 1),
              pt("rscl-seed0", 100, "open_door", 0)]
    header, rows = curve_table(points)
    assert header == ["model", "step", "training min", "open_door success (%)", "reach success (%)"]
    assert [r[:3] for r in rows] == [["rscl-seed0", "100", "1.0"], ["rscl-seed0", "200", "2.0"], ["zero", "", ""]]
    assert rows[1][4].startswith("75.0 [0.0, 100.0] (3/4)") and rows[1][3] == ""


def test_the_default_tasks_are_the_pipelines(tmp_path):
    # a pipeline generated with two tasks: its models are never scored on the third
    import json
    from dataclasses import asdict

    from rsclviz.pipeline import PipelineConfig

    (tmp_path / "pipeline.json").write_text(json.dumps({"config": asdict(PipelineConfig(tasks="reach,open_door"))}))
    assert sorted(pipeline_tasks(tmp_path)) == ["open_door", "reach"]
    assert sorted(pipeline_tasks(tmp_path / "absent")) == ["open_door", "pick_place", "reach"]
