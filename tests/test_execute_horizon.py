"""analyses/execute_horizon.py: which of its own evaluations it reuses, and the pipeline config
it reads back (the script end to end runs on a real pipeline in tests/test_pipeline.py)."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from execute_horizon import current  # noqa: E402


def test_an_evaluation_is_reused_only_for_the_same_weights_episodes_seed_horizon_and_protocol():
    from rsclviz.evaluate import BATCH, EVAL_PROTOCOL

    ev = {"weights": "ab12", "episodes": 20,
          "protocol": {"seed": 1, "execute": 4, "batch": BATCH, "version": EVAL_PROTOCOL}}
    assert current(ev, 20, 1, 4, "ab12")
    assert not current(ev, 20, 1, 4, "ff00")      # the model was retrained, or another run's
    assert not current(ev, 20, 1, 16, "ab12") and not current(ev, 10, 1, 4, "ab12")
    assert not current(ev, 20, 0, 4, "ab12")
    for key, other in (("batch", BATCH + 1), ("version", EVAL_PROTOCOL - 1)):
        assert not current({**ev, "protocol": {**ev["protocol"], key: other}}, 20, 1, 4, "ab12")
    assert not current({k: v for k, v in ev.items() if k != "weights"}, 20, 1, 4, None)


def test_a_pipeline_config_reads_back_from_its_json():
    from rsclviz.pipeline import PipelineConfig, config_from_json

    cfg = PipelineConfig(preset="paper", seeds=(0, 2), train_settings=(("d_model", 128), ("steps", 1600)),
                         backbone_objective="grounding", backbone_settings=(("keypoints", 4), ("locate", 1.0)),
                         rscl_reductions=("mean", "sum"), eval_episodes=20, eval_execute=4, tasks="reach,open_door")
    d = json.loads(json.dumps(asdict(cfg)))
    assert config_from_json(d) == cfg
    old = {k: v for k, v in d.items() if k != "eval_execute"}   # written before the field existed
    assert config_from_json({**old, "retired_field": 1}).eval_execute == 16
