"""Every long-running command takes --no-progress (regression: `pretrain-backbone` and `evaluate`
refused it while `generate` and `train` took it, so a script passing it to all failed)."""

from __future__ import annotations

import pytest

from rsclviz.cli import main


@pytest.mark.parametrize("flag,expected", [([], True), (["--no-progress"], False), (["--progress"], True)])
def test_evaluate_passes_progress_through(monkeypatch, capsys, flag, expected):
    import rsclviz.evaluate

    seen = {}

    def fake(run, task, **kw):
        seen.update(kw)
        return {"ci95": [0.0, 1.0], "successes": 0, "episodes": 1, "success_rate": 0.0, "mean_length": 1.0,
                "per_family": {}}

    monkeypatch.setattr(rsclviz.evaluate, "evaluate", fake)
    assert main(["evaluate", "zero", "--task", "reach", "--episodes", "1", *flag]) == 0
    assert seen["progress"] is expected


@pytest.mark.parametrize("flag,expected", [([], True), (["--no-progress"], False)])
def test_pretrain_backbone_passes_progress_through(monkeypatch, tmp_path, capsys, flag, expected):
    import rsclviz.train.pretrain

    seen = {}

    def fake(data, out, **kw):
        seen.update(kw)
        return {}

    monkeypatch.setattr(rsclviz.train.pretrain, "pretrain_backbone", fake)
    assert main(["pretrain-backbone", "--data", str(tmp_path), "--out", str(tmp_path / "bb"), *flag]) == 0
    assert seen["progress"] is expected
