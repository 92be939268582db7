import json

import numpy as np

from rsclviz.bundle import Bundle
from rsclviz.cli import main
from rsclviz.viz.figures import task_rows


def make_bundle(path, seed=0):
    rng = np.random.default_rng(seed)
    n_ep, t = 8, 12
    tt = np.tile(np.linspace(0, 1, t), n_ep)
    states = np.stack([tt, np.sin(3 * tt), tt ** 2], 1) + 0.01 * rng.normal(size=(n_ep * t, 3))
    task = np.repeat(np.array(["open the door", "reach"] * (n_ep // 2)), t)
    scene = np.repeat(np.arange(n_ep) % 4, t)
    emb = np.concatenate([states, np.eye(4)[scene]], 1) + 0.05 * rng.normal(size=(n_ep * t, 7))
    b = Bundle(emb, states, np.repeat(np.arange(n_ep), t), np.tile(np.arange(t), n_ep),
               scene=scene, task=task)
    b.save(path)
    return b


def test_analyze_writes_png_and_pdf_figures(tmp_path, monkeypatch):
    monkeypatch.setenv("RSCLVIZ_CACHE", str(tmp_path / "cache"))
    make_bundle(tmp_path / "a.npz")
    out = tmp_path / "rep"
    assert main(["analyze", str(tmp_path / "a.npz"), "--out", str(out), "--projections", "pca",
                 "--n-perm", "10", "--n-boot", "50"]) == 0
    for stem in ("measures", "pca_progress", "pca_scene"):
        png, pdf = out / f"{stem}.png", out / f"{stem}.pdf"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
        assert pdf.read_bytes()[:5] == b"%PDF-"
    assert json.loads((out / "report.json").read_text())["representations"][0]["n_samples"] == 96


def test_task_rows_default_and_errors(tmp_path, capsys):
    b = make_bundle(tmp_path / "a.npz")
    assert np.all(b.task[task_rows(b, None)] == "open the door")  # the paper's door task
    assert np.all(b.task[task_rows(b, "reach")] == "reach")
    assert main(["analyze", str(tmp_path / "a.npz"), "--out", str(tmp_path / "r"),
                 "--figure-task", "fly"]) == 2
    assert "--figure-task: 'fly' is no task" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    assert main(["analyze", str(tmp_path / "a.npz"), "--out", str(tmp_path / "r"),
                 "--projections", "isomap"]) == 2


def test_analyze_aligns_each_distinct_states_once(tmp_path, monkeypatch):
    # the report and the figures share the task phases: DTW runs once per distinct states,
    # here once for two bundles of the same states (it ran twice per bundle before)
    import rsclviz.metrics.phase as phase

    calls = []  # one minmax_normalise per phase_labels call, whoever imported it
    real = phase.minmax_normalise
    monkeypatch.setattr(phase, "minmax_normalise", lambda x: calls.append(1) or real(x))
    monkeypatch.setenv("RSCLVIZ_CACHE", str(tmp_path / "cache"))
    make_bundle(tmp_path / "a.npz")
    make_bundle(tmp_path / "b.npz", seed=0)
    assert main(["analyze", str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--out", str(tmp_path / "rep"),
                 "--projections", "pca", "--n-perm", "5", "--n-boot", "10"]) == 0
    assert len(calls) == 1


def _row(name, scene, ci, std):
    acc = {"value": scene, "ci95": ci, "chance_prior": 0.25, "value_std": std}
    return {"name": name, "cknna": {"value": 0.1, "cross_episode": {"value": 0.05}},
            "scene_accuracy": acc, "phase_accuracy": dict(acc)}


def test_accuracy_bars_of_a_seed_aggregate_are_the_sd_not_the_first_seeds_interval(tmp_path):
    from rsclviz.viz.figures import accuracy_bar, measures_figure

    # regression: the mean over seeds (0.719) lies above seed 0's interval (0.60-0.70); the
    # interval's distances were a negative error bar and matplotlib refused the figure
    e = _row("a", 0.719, [0.60, 0.70], 0.049)["scene_accuracy"]
    assert np.allclose(accuracy_bar(e, over_seeds=True), (71.9, 4.9, 4.9))
    assert np.allclose(accuracy_bar(e, over_seeds=False), (71.9, 11.9, -1.9))
    assert np.isnan(accuracy_bar(None, over_seeds=True)[0])
    report = {"seeds": [0, 1, 2], "representations": [_row("a", 0.719, [0.60, 0.70], 0.049),
                                                       _row("b", 0.5, [0.45, 0.55], 0.0)]}
    paths = measures_figure(report, tmp_path / "measures")
    assert sorted(p.suffix for p in paths) == [".pdf", ".png"]
    assert all(p.stat().st_size > 0 for p in paths)


def test_long_panel_titles_are_wrapped_and_do_not_run_into_each_other():
    # Bug: analyze --name "action-only, truth-trained, wrist, seed 0" drew titles across the
    # neighbouring panels' (one line each, wider than the 2.6 in panel).
    import matplotlib.pyplot as plt

    from rsclviz.viz.figures import STYLE, Panel, trajectory_axes

    rng = np.random.default_rng(0)
    names = ["pre-trained backbone", "action-only, truth-trained, wrist, seed 0",
             "RS-CL (mean), truth-trained, wrist, seed 0", "ground-truth proprioceptive state"]
    panels = [Panel(n, rng.normal(size=(20, 2)), np.linspace(0, 1, 20), np.repeat(np.arange(4), 5))
              for n in names]
    with plt.rc_context(STYLE):
        fig, axes = trajectory_axes(panels)
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        boxes = [ax.title.get_window_extent(renderer) for ax in axes[0]]
        texts = [ax.title.get_text() for ax in axes[0]]
        plt.close(fig)
    assert texts[0] == names[0]                      # a short title stays on one line
    assert "\n" in texts[1] and texts[1].replace("\n", " ") == names[1]
    for left, right in zip(boxes, boxes[1:]):
        assert left.x1 < right.x0, (left, right)


def test_figure_dependencies_find_umap_without_importing_it(tmp_path, monkeypatch):
    # Bug: the check imported umap-learn, which compiles umap's and pynndescent's numba code
    # (~2 min on a cold cache on 2 cores), before analyze looked at --out: a bad --out cost
    # minutes, and CI paid the compile in tests that draw no UMAP at all.
    import subprocess
    import sys

    code = ("import sys\nfrom rsclviz.viz.figures import require_figure_dependencies as r\n"
            "r(('tsne', 'umap'))\nprint(sorted(m for m in ('umap', 'pynndescent', 'numba', 'openTSNE') "
            "if m in sys.modules))")
    env = {k: v for k, v in __import__("os").environ.items() if k != "NUMBA_CACHE_DIR"}
    env["RSCLVIZ_CACHE"] = str(tmp_path / "cache")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split("\n")[0] == "['numba', 'openTSNE']"   # numba checked, umap only found


def test_a_missing_figure_library_is_named_and_a_bad_out_comes_first(tmp_path, monkeypatch, capsys):
    import sys

    import pytest

    from rsclviz.errors import RsclvizError
    from rsclviz.viz.figures import require_figure_dependencies

    monkeypatch.setitem(sys.modules, "pynndescent", None)     # None in sys.modules: not importable
    with pytest.raises(RsclvizError, match=r"^umap figures need umap-learn, which cannot be imported "
                                           r"here \(No module named 'pynndescent'\)"):
        require_figure_dependencies(("umap",))
    require_figure_dependencies(("tsne", "pca"))              # the others do not need it
    b = Bundle(np.zeros((4, 2), np.float32), np.zeros((4, 2), np.float32), np.array([0, 0, 1, 1]),
               np.array([0, 1, 0, 1]))
    b.save(tmp_path / "b.npz")
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["analyze", str(tmp_path / "b.npz"), "--out", str(f)]) == 2
    assert capsys.readouterr().err.strip() == f"rsclviz: error: {f}: the output directory exists and is not a directory"
    assert main(["analyze", str(tmp_path / "b.npz"), "--out", str(tmp_path / "rep")]) == 2
    assert "umap figures need umap-learn" in capsys.readouterr().err
    assert not (tmp_path / "rep").exists()
