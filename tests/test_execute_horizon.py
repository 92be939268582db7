"""analyses/execute_horizon.py: which runs it scores and which evaluations it reuses (the script
end to end runs on a real pipeline in tests/test_pipeline.py)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from execute_horizon import matches, model_runs  # noqa: E402


def test_model_runs_are_the_finished_runs_by_kind_and_seed(tmp_path):
    for name in ("action_only-seed0", "action_only-seed2", "rscl_sum-seed1", "rscl-seed0", "notes"):
        (tmp_path / "runs" / name).mkdir(parents=True)
        if name != "rscl-seed0":   # rscl-seed0 has not finished: no weights yet
            (tmp_path / "runs" / name / "model.safetensors").write_bytes(b"")
    got = model_runs(tmp_path)
    assert {k: sorted(v) for k, v in got.items()} == {"action_only": [0, 2], "rscl_sum": [1]}
    assert got["rscl_sum"][1] == tmp_path / "runs" / "rscl_sum-seed1"
    assert model_runs(tmp_path / "absent") == {}


def test_an_evaluation_is_reused_only_for_the_same_episodes_seed_and_horizon():
    ev = {"episodes": 20, "protocol": {"seed": 1, "execute": 4}}
    assert matches(ev, 20, 1, 4)
    assert not matches(ev, 20, 1, 16) and not matches(ev, 10, 1, 4) and not matches(ev, 20, 0, 4)
    old = {"episodes": 20, "protocol": {"seed": 1}}   # written before `execute` was recorded: all 16
    assert matches(old, 20, 1, 16) and not matches(old, 20, 1, 4)
