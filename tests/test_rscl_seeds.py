"""analyses/rscl_seeds.py: the loss-gap bookkeeping, pooled success with Wilson intervals, and
mean +- sd over seeds."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from rscl_seeds import loss_gaps, mean_sd, representation_rows, success_cells  # noqa: E402


def test_loss_gap_ratio_from_the_first_and_last_window():
    # L_RS-CL falls linearly 4.0 -> 3.0 over 30 steps, floor constant 2.5, L_FM 1.0 -> 0.1
    log = [{"step": i + 1, "fm": 1.0 - 0.9 * i / 29, "rscl": 4.0 - i / 29, "rscl_floor": 2.5} for i in range(30)]
    g = loss_gaps(log, window=10)
    head = sum(4.0 - i / 29 for i in range(10)) / 10
    tail = sum(4.0 - i / 29 for i in range(20, 30)) / 10
    assert g["rscl_start"] == pytest.approx(head) and g["rscl_end"] == pytest.approx(tail)
    assert g["gap_ratio"] == pytest.approx((tail - 2.5) / (head - 2.5))
    assert g["fm_final"] == pytest.approx(sum(1.0 - 0.9 * i / 29 for i in range(20, 30)) / 10)
    # an action-only run logs rscl = None: only the flow-matching loss
    assert set(loss_gaps([{"fm": 0.5, "rscl": None, "rscl_floor": None}] * 3)) == {"fm_final"}


def test_success_is_pooled_over_seeds_with_a_wilson_interval():
    from rsclviz.evaluate import wilson

    ev = lambda k: {"successes": k, "episodes": 20}  # noqa: E731
    cells = success_cells({0: {"reach": ev(3), "open_door": ev(0)}, 1: {"reach": ev(5), "open_door": ev(1)}},
                          ["open_door", "reach"])
    lo, hi = wilson(8, 40)
    assert cells[1] == f"8/40 = 20.0% [{100 * lo:.1f}, {100 * hi:.1f}] (seeds: 3, 5)"
    assert cells[0].startswith("1/40 = 2.5% [") and cells[0].endswith("(seeds: 0, 1)")
    assert success_cells({0: {}}, ["reach"]) == ["n/a"]


def test_mean_sd_and_rows_of_one_and_several_seeds():
    assert mean_sd([0.1, 0.2, 0.3], 100) == "20.0 ± 10.0" and mean_sd([0.5], 100) == "50.0"
    assert mean_sd([]) == "n/a"
    row = {"name": "RS-CL", "scene_accuracy": {"value": 0.9, "value_seeds": [0.8, 1.0]},
           "phase_accuracy": {"value": 0.1, "value_seeds": [0.1, 0.1]},
           "cknna": {"value": 0.4, "value_seeds": [0.3, 0.5], "cross_episode": {"value": 0.02, "value_std": 0.01}}}
    assert representation_rows({"representations": [row]}, 2) == [
        ["RS-CL", "90.0 ± 14.1", "10.0 ± 0.0", "0.400 ± 0.141", "0.020 ± 0.010"]]
    one = {"name": "x", "scene_accuracy": {"value": 0.5}, "phase_accuracy": None,
           "cknna": {"value": 0.25, "cross_episode": {"value": 0.125}}}
    assert representation_rows({"representations": [one]}, 1) == [["x", "50.0", "n/a", "0.250", "0.125"]]


def _hand_run(root: Path, name: str, seed: int, rscl: bool, reduction: str, evals: dict) -> Path:
    """A trained run as `rsclviz train` + `rsclviz evaluate` leave it: config.json, metrics.jsonl
    and one eval.json per evaluation subdirectory. evals: {(task, E): successes of 10}."""
    import json

    run = root / name
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": {"seed": seed, "rscl": rscl, "rscl_reduction": reduction}}))
    log = [{"step": i + 1, "fm": 0.5, "rscl": 4.0 if rscl else None, "rscl_floor": 3.0 if rscl else None}
           for i in range(20)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in log))
    for (task, horizon), k in evals.items():
        d = run / f"eval_e{horizon}_{task}"
        d.mkdir()
        (d / "eval.json").write_text(json.dumps({"protocol": {"task": task, "execute": horizon}, "successes": k,
                                                 "episodes": 10, "success_rate": k / 10, "ci95": [0, 1]}))
    return run


def _analyze_report(root: Path, name: str, rows: list[tuple[str, Path | None, float]], layer: str = "adapter") -> Path:
    """An `rsclviz analyze` output: report.json with one row per (name, checkpoint or None, value);
    the checkpoint rows at `layer`."""
    import json

    d = root / name
    d.mkdir()
    reps = []
    for row_name, ckpt, v in rows:
        meta = {"layer": layer, "checkpoint": str(ckpt), "stride": 16} if ckpt else {"stride": 16}
        reps.append({"name": row_name, "meta": meta, "n_episodes": 8, "scene_accuracy": {"value": v},
                     "phase_accuracy": {"value": v / 2},
                     "cknna": {"value": v / 4, "cross_episode": {"value": v / 8}}})
    (d / "report.json").write_text(json.dumps({"representations": reps}))
    return d


def test_hand_trained_models_are_named_from_their_configs_and_pooled_over_seeds(tmp_path):
    from rscl_seeds import analyze_models

    dirs = []
    for seed, (ao, rs) in enumerate([(0.4, 0.6), (0.6, 1.0)]):
        a = _hand_run(tmp_path, f"ao{seed}", seed, False, "mean", {("reach", 16): 3 + seed, ("reach", 4): 5})
        r = _hand_run(tmp_path, f"rs{seed}", seed, True, "sum", {("reach", 16): 7})
        dirs.append(_analyze_report(tmp_path, f"an{seed}", [("pre-trained backbone", None, 0.2),
                                                            (f"ao{seed}", a, ao), (f"rs{seed}", r, rs)]))
    rep, seeds, models = analyze_models(dirs)
    assert seeds == [0, 1]
    assert [r["name"] for r in rep["representations"]] == ["pre-trained backbone", "action prediction only",
                                                           "RS-CL (sum over anchors)"]
    rows = representation_rows(rep, 2)
    assert rows[1][1] == "50.0 ± 14.1" and rows[2][1] == "80.0 ± 28.3" and rows[0][1] == "20.0 ± 0.0"
    assert [(m.kind, sorted(m.runs)) for m in models] == [("action_only", [0, 1]), ("rscl_sum", [0, 1])]
    ao = models[0]
    assert sorted(ao.evals) == [4, 16] and ao.evals[16][1]["reach"]["successes"] == 4
    assert success_cells(ao.evals[16], ["reach"])[0].startswith("7/20 = 35.0% [")
    assert success_cells(models[1].evals[16], ["reach"])[0].endswith("(seeds: 7, 7)")


def test_hand_trained_reports_must_be_one_per_seed_with_the_same_rows(tmp_path):
    from rscl_seeds import analyze_models

    a0 = _hand_run(tmp_path, "a0", 0, False, "mean", {})
    r0 = _hand_run(tmp_path, "r0", 0, True, "mean", {})
    a1 = _hand_run(tmp_path, "a1", 1, False, "mean", {})
    both = _analyze_report(tmp_path, "both", [("a0", a0, 0.5), ("r0", r0, 0.5)])
    twice = _analyze_report(tmp_path, "twice", [("a0", a0, 0.5), ("r0", r0, 0.5)])
    short = _analyze_report(tmp_path, "short", [("a1", a1, 0.5)])
    mixed = _analyze_report(tmp_path, "mixed", [("a0", a0, 0.5), ("a1", a1, 0.5)])
    with pytest.raises(SystemExit, match="a second analyze output for training seed 0"):
        analyze_models([both, twice])
    with pytest.raises(SystemExit, match="differ from those of"):
        analyze_models([both, short])
    with pytest.raises(SystemExit, match=r"training seeds \[0, 1\]"):
        analyze_models([mixed])


def test_one_model_outputs_of_a_seed_merge_into_the_joint_table(tmp_path):
    # seed 0 analyzed one model at a time (each output with its own copy of the state row), seed 1
    # jointly with the RS-CL model listed first: the same table, rows in one order
    from rscl_seeds import analyze_models

    runs = {(s, rs): _hand_run(tmp_path, f"{'rs' if rs else 'ao'}{s}", s, rs, "mean", {("reach", 4): 2 + s + rs})
            for s in (0, 1) for rs in (False, True)}
    state = ("ground-truth proprioceptive state", None, 0.9)
    dirs = [_analyze_report(tmp_path, "an_ao0", [("x", runs[0, False], 0.4), state]),
            _analyze_report(tmp_path, "an_rs0", [("y", runs[0, True], 0.6), state]),
            _analyze_report(tmp_path, "an1", [("z", runs[1, True], 0.8), ("w", runs[1, False], 0.2), state])]
    rep, seeds, models = analyze_models(dirs)
    assert seeds == [0, 1] and [m.kind for m in models] == ["action_only", "rscl"]
    assert [r["name"] for r in rep["representations"]] == ["action prediction only", "RS-CL",
                                                           "ground-truth proprioceptive state"]
    assert [r[1] for r in representation_rows(rep, 2)] == ["30.0 ± 14.1", "70.0 ± 14.1", "90.0 ± 0.0"]
    assert success_cells(models[1].evals[4], ["reach"])[0].endswith("(seeds: 3, 4)")
    # the same model twice for a seed, or a reference row that differs between a seed's outputs
    again = _analyze_report(tmp_path, "again", [("x", runs[0, False], 0.5)])
    with pytest.raises(SystemExit, match="a second analyze output for training seed 0 with the row"):
        analyze_models([dirs[0], again])
    other = _analyze_report(tmp_path, "other", [("y", runs[0, True], 0.6), (state[0], None, 0.7)])
    with pytest.raises(SystemExit, match="differs from the same row of an earlier output for training seed 0"):
        analyze_models([dirs[0], other])
    # a seed missing a model another seed has
    with pytest.raises(SystemExit, match=r"training seed 1: its rows .* differ from those of seed 0"):
        analyze_models([dirs[0], dirs[1], _analyze_report(tmp_path, "an_ao1", [("w", runs[1, False], 0.2), state])])


def test_projector_and_summary_rows_are_named_by_layer(tmp_path):
    from rscl_seeds import analyze_models

    a0 = _hand_run(tmp_path, "a0", 0, False, "mean", {})
    r0 = _hand_run(tmp_path, "r0", 0, True, "sum", {})
    rep, _, models = analyze_models([_analyze_report(tmp_path, "z", [("r", r0, 0.3), ("a", a0, 0.1)], layer="projector")])
    assert [r["name"] for r in rep["representations"]] == ["action prediction only, projector",
                                                           "RS-CL (sum over anchors), projector"]
    # a backbone row read from a checkpoint is a reference, not a model
    bb = _analyze_report(tmp_path, "bb", [("pre-trained backbone", a0, 0.5)], layer="backbone")
    with pytest.raises(SystemExit, match=r"training seeds \[\]"):
        analyze_models([bb])


def test_two_evaluations_of_one_task_and_horizon_are_refused(tmp_path):
    import shutil

    from rscl_seeds import analyze_models

    a0 = _hand_run(tmp_path, "a0", 0, False, "mean", {("reach", 16): 3})
    shutil.copytree(a0 / "eval_e16_reach", a0 / "eval_reach")
    with pytest.raises(SystemExit, match="a second evaluation of reach with 16 actions per chunk"):
        analyze_models([_analyze_report(tmp_path, "an", [("a0", a0, 0.5)])])


def test_exact_mcnemar_matches_the_binomial_closed_form():
    from math import comb

    from rscl_seeds import mcnemar_exact

    # two-sided exact test = 2 * P(X <= min(b, c)) for X ~ Bin(b + c, 1/2), capped at 1
    for b, c in [(0, 5), (1, 9), (9, 1), (34, 51), (66, 34), (3, 3)]:
        n, k = b + c, min(b, c)
        closed = min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2 ** n)
        assert mcnemar_exact(b, c) == pytest.approx(closed, rel=1e-9), (b, c)
    assert mcnemar_exact(0, 5) == pytest.approx(0.0625) and mcnemar_exact(0, 0) == 1.0


def _episodes(task: str, outcomes: list[bool], seed0: int = 0) -> list[dict]:
    return [{"index": i, "task": task, "family": i % 4, "variant": i, "seed": seed0 + i, "success": o}
            for i, o in enumerate(outcomes)]


def test_paired_counts_pair_each_episode_with_itself_over_seeds():
    from rscl_seeds import paired_counts

    ev = lambda eps: {"reach": {"per_episode": eps}}  # noqa: E731
    a = {0: ev(_episodes("reach", [True, True, False, False])), 1: ev(_episodes("reach", [True, False]))}
    b = {0: ev(_episodes("reach", [True, False, True, False])), 1: ev(_episodes("reach", [False, True]))}
    assert paired_counts(a, b, "reach") == (2, 2, 6)
    # listed in another order: the same pairs
    b[0]["reach"]["per_episode"] = b[0]["reach"]["per_episode"][::-1]
    assert paired_counts(a, b, "reach") == (2, 2, 6)
    # episodes with the same total but other initial states (another evaluation seed) are not paired
    b[1] = ev(_episodes("reach", [False, True], seed0=100))
    assert paired_counts(a, b, "reach") is None
    # an episode listed twice in one evaluation cannot be paired
    twice = {0: ev(_episodes("reach", [True, False, True, False]) + _episodes("reach", [True]))}
    assert paired_counts({0: a[0]}, twice, "reach") is None and paired_counts(twice, {0: a[0]}, "reach") is None
    # an evaluation without per-episode results, or a task neither has, cannot be paired
    assert paired_counts({0: {"reach": {"successes": 1}}}, a, "reach") is None
    assert paired_counts(a, b, "open_door") is None


def test_the_table_gives_each_rscl_model_its_paired_row(tmp_path, monkeypatch, capsys):
    import json

    import rscl_seeds

    dirs = []
    for seed in (0, 1):
        a = _hand_run(tmp_path, f"ao{seed}", seed, False, "mean", {})
        r = _hand_run(tmp_path, f"rs{seed}", seed, True, "mean", {})
        for run, outcomes in ((a, [True] * 6 + [False] * 4), (r, [False] * 6 + [True] * 2 + [False] * 2)):
            d = run / "eval_e16_reach"
            d.mkdir()
            (d / "eval.json").write_text(json.dumps({
                "protocol": {"task": "reach", "execute": 16}, "successes": sum(outcomes), "episodes": 10,
                "success_rate": sum(outcomes) / 10, "ci95": [0, 1], "per_episode": _episodes("reach", outcomes)}))
        dirs.append(_analyze_report(tmp_path, f"an{seed}", [(f"ao{seed}", a, 0.5), (f"rs{seed}", r, 0.6)]))
    out = tmp_path / "out"
    monkeypatch.setattr(sys, "argv", ["rscl_seeds.py", "--analyze", *map(str, dirs), "--out", str(out)])
    rscl_seeds.main()
    md = (out / "rscl_seeds.md").read_text()
    # per seed: 6 only action-only solved (episodes 0-5), 2 only RS-CL (6-7); pooled 12 / 4
    p = rscl_seeds.mcnemar_exact(12, 4)
    assert f"| paired vs action-only | 12 / 4, p = {p:.3f} |" in md
    assert "Bonferroni over the 1 comparisons: p < 0.0500" in md
    res = json.loads((out / "rscl_seeds.json").read_text())
    assert res["models"]["rscl"]["paired_vs_action_only"]["16"]["reach"] == {
        "only_action_only": 12, "only_this": 4, "pairs": 20, "p": pytest.approx(p)}
