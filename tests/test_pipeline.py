"""The pipeline end to end on a tiny setting, and resume after a kill."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

TINY = ["--size", "tiny", "--episodes", "8", "--tasks", "reach,open_door", "--image-size", "32",
        "--steps", "6", "--pretrain-steps", "3", "--projections", "pca", "--evaluate", "1"]


# Every timeout here only stops a hung run: .ci/run gives the suite a lower priority beside the
# LeRobot check, where a step that takes 80 s alone can take 3x as long
HANG_S = 900


def run_cli(out: Path, env: dict, timeout: int = HANG_S, extra: tuple = ()) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rsclviz", "pipeline", "--out", str(out), *TINY, *extra],
                          capture_output=True, text=True, env=env, timeout=timeout)


@pytest.fixture()
def env(tmp_path):
    e = dict(os.environ)
    e["RSCLVIZ_CACHE"] = str(tmp_path / "proj-cache")
    e["OMP_NUM_THREADS"] = "1"
    return e


@pytest.mark.slow
def test_pipeline_killed_then_resumed_matches_uninterrupted(tmp_path, env):
    # the reference trains its two models at once in worker processes; the killed-and-resumed
    # run below trains them one after another: the reports must be equal
    ref = tmp_path / "ref"
    done = run_cli(ref, env, extra=["--train-jobs", "2"])
    assert done.returncode == 0, done.stderr[-2000:]
    assert "[run]  train-rscl-seed0 (in a worker process)" in done.stderr and "[done] train-rscl-seed0" in done.stderr
    rep = json.loads((ref / "report.json").read_text())
    names = [r["name"] for r in rep["representations"]]
    assert names == ["pre-trained backbone", "action prediction only", "RS-CL",
                     "ground-truth proprioceptive state"]
    import importlib.util

    has_rerun = importlib.util.find_spec("rerun") is not None  # viewer.rrd needs the extra
    for f in ("report.md", "measures.png", "pca_progress.png") + (("viewer.rrd",) if has_rerun else ()) + (
              "eval/rscl-seed0/eval.json", "eval/action_only-seed0/reach/eval.json"):
        assert (ref / f).exists(), f
    assert has_rerun or not (ref / "viewer.rrd").exists()
    assert rep["representations"][2]["success"]["episodes"] == 2  # 1 episode x 2 tasks
    assert "Success (%)" in (ref / "report.md").read_text()
    # a second run skips every stage and gives the same report
    again = run_cli(ref, env)
    assert again.returncode == 0 and "[run]" not in again.stderr
    assert json.loads((ref / "report.json").read_text())["representations"] == rep["representations"]
    # the analysis scripts run on the pipeline's outputs and write their tables and figures
    root = Path(__file__).resolve().parent.parent
    for script, extra in (("knn_phase_table.py", []), ("representation_table.py", []),
                          ("cknna_figure.py", []), ("tsne_figure.py", ["--method", "pca"]),
                          ("ablation_augmentation.py", ["--steps", "2"]),
                          ("object_probe.py", ["--scenes", "6", "--stride", "8"]),
                          ("learning_curve.py", ["--episodes", "1", "--tasks", "reach", "--workers", "1"])):
        r = subprocess.run([sys.executable, str(root / "analyses" / script), "--run", str(ref),
                            "--out", str(tmp_path / "analyses"), *extra],
                           capture_output=True, text=True, env=env, timeout=HANG_S)
        assert r.returncode == 0, (script, r.stderr[-2000:])
    table = (tmp_path / "analyses" / "knn_phase_table.md").read_text()
    assert "| RS-CL |" in table and "paper" in table
    assert (tmp_path / "analyses" / "ablation_augmentation.md").read_text().count("cutoff") >= 4
    assert (tmp_path / "analyses" / "tsne" / "pca_progress.png").exists()
    curve = json.loads((tmp_path / "analyses" / "learning_curve.json").read_text())["points"]
    assert {(p["model"], p["step"]) for p in curve} == {("zero", 0), ("action_only-seed0", 6), ("rscl-seed0", 6)}
    assert all(p["minutes"] > 0 for p in curve if p["model"] != "zero")
    assert (tmp_path / "analyses" / "learning_curve.png").exists()
    probe = json.loads((tmp_path / "analyses" / "object_probe.json").read_text())
    assert [r[0] for r in probe["rows"]] == ["pre-trained backbone, all tokens",
                                             "action prediction only, adapter output h", "RS-CL, adapter output h"]

    # a second RS-CL reduction adds one model per seed: the others' stages are reused
    both = subprocess.run([sys.executable, "-m", "rsclviz", "pipeline", "--out", str(ref), *TINY,
                           "--rscl-reductions", "mean,sum"], capture_output=True, text=True, env=env, timeout=HANG_S)
    assert both.returncode == 0, both.stderr[-2000:]
    assert "[skip] train-rscl-seed0" in both.stderr and "[run]  train-rscl_sum-seed0" in both.stderr
    assert "[run]  extract-rscl-seed0" not in both.stderr and "[run]  eval-rscl_sum-seed0" in both.stderr
    rep2 = json.loads((ref / "report.json").read_text())
    assert [r["name"] for r in rep2["representations"]] == names[:3] + ["RS-CL (sum over anchors)", names[3]]
    assert rep2["representations"][:3] == rep["representations"][:3]
    cfg_sum = json.loads((ref / "runs" / "rscl_sum-seed0" / "config.json").read_text())["config"]
    cfg_mean = json.loads((ref / "runs" / "rscl-seed0" / "config.json").read_text())["config"]
    assert (cfg_sum["rscl_reduction"], cfg_mean["rscl_reduction"], cfg_sum["rscl"]) == ("sum", "mean", True)
    assert {k: v for k, v in cfg_sum.items() if k != "rscl_reduction"} == {
        k: v for k, v in cfg_mean.items() if k != "rscl_reduction"}
    assert rep2["representations"][3]["success"]["episodes"] == 2
    assert "| RS-CL (sum over anchors) |" in (ref / "report.md").read_text()
    r = subprocess.run([sys.executable, str(root / "analyses" / "rscl_seeds.py"), "--run", str(ref),
                        "--out", str(tmp_path / "analyses")], capture_output=True, text=True, env=env, timeout=HANG_S)
    assert r.returncode == 0, r.stderr[-2000:]
    seeds_json = json.loads((tmp_path / "analyses" / "rscl_seeds.json").read_text())
    assert list(seeds_json["models"]) == ["action_only", "rscl", "rscl_sum"]
    assert seeds_json["models"]["rscl_sum"]["success"]["0"]["reach"]["episodes"] == 1
    assert "gap_ratio" in seeds_json["models"]["rscl_sum"]["optimisation"][0]
    assert "gap_ratio" not in seeds_json["models"]["action_only"]["optimisation"][0]
    assert re.search(r"\| RS-CL \(sum over anchors\) \| [01]/1 = [0-9.]+% \[", (tmp_path / "analyses" / "rscl_seeds.md").read_text())
    assert "- 16 of each predicted chunk's 16 actions executed" in (tmp_path / "analyses" / "rscl_seeds.md").read_text()
    # success against the execution horizon: E = 16 is the pipeline's own evaluation, reused
    r = subprocess.run([sys.executable, str(root / "analyses" / "execute_horizon.py"), "--run", str(ref),
                        "--out", str(tmp_path / "analyses"), "--execute", "16,8", "--episodes", "1",
                        "--tasks", "reach", "--workers", "1"], capture_output=True, text=True, env=env, timeout=HANG_S)
    assert r.returncode == 0, r.stderr[-2000:]
    written = tmp_path / "analyses" / "execute_horizon"
    assert sorted(p.relative_to(written).as_posix() for p in written.rglob("eval.json")) == [
        f"{k}-seed0/e8/reach/eval.json" for k in ("action_only", "rscl", "rscl_sum")]
    eh = json.loads((tmp_path / "analyses" / "execute_horizon.json").read_text())
    assert eh["execute"] == [16, 8] and eh["models"]["rscl"]["16"]["0"]["reach"] == {
        k: json.loads((ref / "eval/rscl-seed0/reach/eval.json").read_text())[k]
        for k in ("successes", "episodes", "success_rate")}
    assert (tmp_path / "analyses" / "execute_horizon.png").exists()
    for bad, msg in ((["--tasks", "pick_place"], "--tasks: expected some of the pipeline's tasks"),
                     (["--episodes", "0"], "--episodes must be >= 1"), (["--execute", "32"], "in 1..16")):
        r = subprocess.run([sys.executable, str(root / "analyses" / "execute_horizon.py"), "--run", str(ref),
                            "--out", str(tmp_path / "analyses"), *bad], capture_output=True, text=True, env=env,
                           timeout=120)
        assert r.returncode != 0 and r.stderr.count("\n") == 1 and msg in r.stderr, (bad, r.stderr)

    # another execution horizon re-runs only the evaluations, and says so in eval.json and report.md
    # (last: the analyses above read the evaluations at the default horizon)
    ex8 = run_cli(ref, env, extra=["--execute", "8"])
    assert ex8.returncode == 0, ex8.stderr[-2000:]
    assert {ln.split()[1] for ln in ex8.stderr.splitlines() if ln.startswith("[run]")} == {
        "eval-action_only-seed0", "eval-rscl-seed0"}
    assert json.loads((ref / "eval/rscl-seed0/reach/eval.json").read_text())["protocol"]["execute"] == 8
    assert "8 of each predicted chunk's 16 actions" in (ref / "report.md").read_text()
    assert "16 of each predicted chunk's 16 actions" not in (ref / "report.md").read_text()

    # kill a fresh pipeline as soon as its first training stage has finished, then resume
    out = tmp_path / "killed"
    # (without evaluations: they are compared above; here the models and their measures are)
    no_eval = TINY[:TINY.index("--evaluate")] + ["--evaluate", "0"]
    p = subprocess.Popen([sys.executable, "-m", "rsclviz", "pipeline", "--out", str(out), *no_eval],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    stamp = out / ".stages" / "train-action_only-seed0.json"
    t0 = time.time()
    while not stamp.exists() and p.poll() is None and time.time() - t0 < HANG_S:
        time.sleep(0.2)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert stamp.exists() and not (out / "report.json").exists()
    resumed = subprocess.run([sys.executable, "-m", "rsclviz", "pipeline", "--out", str(out), *no_eval],
                             capture_output=True, text=True, env=env, timeout=HANG_S)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "[skip] data" in resumed.stderr and "[skip] train-action_only-seed0" in resumed.stderr
    assert "[run]  train-rscl-seed0" in resumed.stderr and "eval-" not in resumed.stderr
    got = json.loads((out / "report.json").read_text())["representations"]
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("source", "meta", "success")}  # noqa: E731
                          for r in rows]
    assert strip(got) == strip(rep["representations"])
    for kind in ("action_only", "rscl"):   # trained in workers (ref) and one after another (killed)
        w = [(d / "runs" / f"{kind}-seed0" / "model.safetensors").read_bytes() for d in (ref, out)]
        assert w[0] == w[1], kind


def test_pipeline_bad_arguments(tmp_path, capsys):
    from rsclviz.cli import main

    assert main(["pipeline", "--out", str(tmp_path / "p"), "--preset", "huge"]) == 2
    assert "--preset must be one of" in capsys.readouterr().err
    assert main(["pipeline", "--out", str(tmp_path / "p"), "--seeds", "0,0"]) == 2
    assert "duplicate" in capsys.readouterr().err
    assert main(["pipeline", "--out", str(tmp_path / "p"), "--rscl-reductions", "mean,max"]) == 2
    assert "--rscl-reductions must be one of mean, sum, got 'max'" in capsys.readouterr().err
    assert main(["pipeline", "--out", str(tmp_path / "p"), "--execute", "17"]) == 2
    assert "--execute must be <= 16 (the limit), got 17" in capsys.readouterr().err
    assert main(["pipeline", "--out", str(tmp_path / "p"), "--evaluate", "-1"]) == 2
    assert "--evaluate must be >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_train_settings_and_backbone_objective_are_checked_before_any_work(tmp_path):
    from rsclviz.errors import RsclvizError
    from rsclviz.pipeline import PipelineConfig

    cfg = PipelineConfig(size="tiny", train_settings=(("lr", 1e-3), ("steps", 3)))
    assert dict(cfg.train_settings)["lr"] == 1e-3
    with pytest.raises(RsclvizError, match="seed is set by the pipeline"):
        PipelineConfig(train_settings=(("seed", 3),))
    with pytest.raises(RsclvizError, match="rscl, seed are set by the pipeline"):
        PipelineConfig(train_settings=(("seed", 3), ("rscl", False)))
    # the reduction is chosen per RS-CL model (rscl_reductions), not for all models at once
    with pytest.raises(RsclvizError, match=r"rscl_reduction is set by the pipeline \(choose it with `rscl_reductions`\)"):
        PipelineConfig(train_settings=(("rscl_reduction", "sum"),))
    assert [k for k, _, _ in PipelineConfig(rscl_reductions=("sum", "mean")).models()] == ["action_only", "rscl_sum", "rscl"]
    with pytest.raises(RsclvizError, match="rscl_reductions must be one of mean, sum"):
        PipelineConfig(rscl_reductions=("max",))
    for bad in ((), ("mean", "mean")):
        with pytest.raises(RsclvizError, match="rscl_reductions: give each of mean, sum at most once"):
            PipelineConfig(rscl_reductions=bad)
    with pytest.raises(RsclvizError, match="backbone_objective must be simclr or grounding"):
        PipelineConfig(backbone_objective="mae")
    with pytest.raises(RsclvizError, match="backbone_positives must be one of frame, episode, got 'time'"):
        PipelineConfig(backbone_positives="time")
    assert PipelineConfig(backbone_positives="episode").backbone_config().positives == "episode"
    toml = tmp_path / "t.toml"
    toml.write_text('rscl_reduction = "max"\n')
    r = subprocess.run([sys.executable, "-m", "rsclviz", "pipeline", "--out", str(tmp_path / "p"),
                        "--train-config", str(toml)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "rscl_reduction" in r.stderr
    assert not (tmp_path / "p").exists()


def test_backbone_settings_reach_pretraining_and_are_checked_before_any_work(tmp_path, monkeypatch):
    from rsclviz import pipeline as pl
    from rsclviz.errors import RsclvizError

    cfg = pl.PipelineConfig(backbone_objective="grounding", pretrain_steps=7,
                            backbone_settings=(("keypoints", 4), ("locate", 1.0), ("fuse", True), ("steps", 3)))
    bb = cfg.backbone_config()
    assert (bb.keypoints, bb.locate, bb.fuse, bb.steps, bb.objective) == (4, 1.0, True, 7, "grounding")
    # the stage hands exactly these options to pretrain_backbone, and its stamp depends on them
    seen = {}
    monkeypatch.setattr(pl, "pretrain_backbone", lambda data, out, **kw: seen.update(kw) or {})
    job = pl._Job(tmp_path, cfg, pl.Stages(tmp_path, lambda m: None), 1, False, lambda m: None)
    _, inputs = pl._backbone_stage(job, tmp_path / "data", {"g": 1})
    assert {k: seen[k] for k in ("keypoints", "locate", "fuse", "steps", "objective")} == \
        {"keypoints": 4, "locate": 1.0, "fuse": True, "steps": 7, "objective": "grounding"}
    plain = pl._backbone_stage(pl._Job(tmp_path / "b", pl.PipelineConfig(backbone_objective="grounding"),
                                       pl.Stages(tmp_path / "b", lambda m: None), 1, False, lambda m: None),
                               tmp_path / "data", {"g": 1})[1]
    assert inputs != plain
    with pytest.raises(RsclvizError, match="backbone_settings: unknown objective, size"):
        pl.PipelineConfig(backbone_settings=(("objective", "simclr"), ("size", "tiny")))
    with pytest.raises(RsclvizError, match="locate > 0 trains one keypoint per task object"):
        pl.PipelineConfig(backbone_objective="grounding", backbone_settings=(("locate", 1.0),))
    toml = tmp_path / "bb.toml"
    toml.write_text("keypoints = -1\n")
    r = subprocess.run([sys.executable, "-m", "rsclviz", "pipeline", "--out", str(tmp_path / "p"),
                        "--backbone-config", str(toml)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "keypoints" in r.stderr, r.stderr
    assert not (tmp_path / "p").exists()


def test_success_over_seeds_is_the_pooled_count_with_its_own_interval():
    from rsclviz.evaluate import wilson
    from rsclviz.pipeline import pooled_success

    got = pooled_success([{"successes": 5, "episodes": 60, "success_rate": 5 / 60},
                          {"successes": 0, "episodes": 60, "success_rate": 0.0},
                          {"successes": 2, "episodes": 60, "success_rate": 2 / 60}])
    assert (got["successes"], got["episodes"]) == (7, 180) and got["value"] == pytest.approx(7 / 180)
    assert got["ci95"] == pytest.approx(list(wilson(7, 180)))
    assert got["ci95"][0] < got["value"] < got["ci95"][1]        # the interval is the value's own
    assert got["seeds"] == [5 / 60, 0.0, 2 / 60]
    one = pooled_success([{"successes": 1, "episodes": 2, "success_rate": 0.5}])
    assert one["value"] == 0.5 and one["ci95"] == pytest.approx(list(wilson(1, 2)))


def test_a_training_stage_keeps_a_finished_run_and_retrains_one_made_from_other_inputs(tmp_path, data_and_backbone,
                                                                                      make_backbone):
    """What a training stage finds in its run directory when its stamp is missing or stale: a
    finished run with the same config and backbone is kept (not re-trained, its summary kept);
    one with another config, or trained on another backbone, is removed and trained afresh (it
    used to be "resumed" at its last step: zero steps, the old weights reported as new)."""
    from rsclviz import pipeline as pl
    from rsclviz.model.config import TrainConfig

    data, backbone = data_and_backbone
    run = tmp_path / "run"
    cfg = TrainConfig.for_size("tiny", steps=3, batch_size=16)
    first = pl._train_model(data, backbone, run, cfg, tmp_path / "cache", False)["summary"]
    weights = (run / "model.safetensors").read_bytes()
    again = pl._train_model(data, backbone, run, cfg, tmp_path / "cache", False)["summary"]
    assert again == first and (run / "model.safetensors").read_bytes() == weights
    assert first["resumed_from"] == 0 and first["steps"] == 3

    assert "note" not in pl._train_model(data, backbone, run, cfg, tmp_path / "cache", False)
    # another checkpoint cadence is the same model: kept, not retrained, and the stage says so
    bookkeeping = cfg.replace(ckpt_every=1, keep_checkpoints=5)
    kept = pl._train_model(data, backbone, run, bookkeeping, tmp_path / "cache", False)
    assert kept["summary"] == first and (run / "model.safetensors").read_bytes() == weights
    assert f"kept the finished run, whose checkpoints were written every {cfg.ckpt_every} steps" in kept["note"]
    # another log interval is not bookkeeping (the reports average the last logged records)
    pl._train_model(data, backbone, run, cfg.replace(log_every=2), tmp_path / "cache", False)
    assert json.loads((run / "config.json").read_text())["config"]["log_every"] == 2   # retrained

    longer = cfg.replace(steps=4, lr=cfg.lr * 2)
    s = pl._train_model(data, backbone, run, longer, tmp_path / "cache", False)["summary"]
    assert (s["steps"], s["resumed_from"]) == (4, 0)
    assert json.loads((run / "config.json").read_text())["config"]["steps"] == 4

    other = make_backbone(tmp_path / "bb2", data, steps=2)
    s = pl._train_model(data, other, run, longer, tmp_path / "cache", False)["summary"]
    assert s["resumed_from"] == 0
    from rsclviz.model.backbone import load_backbone
    assert json.loads((run / "config.json").read_text())["backbone"]["fingerprint"] == load_backbone(other).fingerprint


def test_checkpoint_cadence_and_log_interval_do_not_change_the_weights(tmp_path, data_and_backbone):
    """What makes BOOKKEEPING safe to ignore: writing a checkpoint every step or only at the end,
    keeping 5 or 1, trains the same bytes."""
    from rsclviz.model.config import TrainConfig
    from rsclviz.pipeline import BOOKKEEPING
    from rsclviz.train.trainer import train

    data, backbone = data_and_backbone
    cfg = TrainConfig.for_size("tiny", steps=3, batch_size=16)
    weights = []
    for i, changes in enumerate([dict(ckpt_every=1, keep_checkpoints=5), dict(ckpt_every=100, keep_checkpoints=1)]):
        assert set(changes) == set(BOOKKEEPING)
        run = tmp_path / f"run{i}"
        train(data, backbone, run, cfg.replace(**changes), cache_dir=tmp_path / "cache", progress=False)
        weights.append((run / "model.safetensors").read_bytes())
    n_ckpts = [len(list((tmp_path / f"run{i}" / "checkpoints").glob("step-*"))) for i in range(2)]
    assert n_ckpts == [3, 1]   # the cadences did differ
    assert weights[0] == weights[1]
