"""Regression tests of issue 13's option / output / leftover defects (one per defect; the
property-based sweep over every subcommand is tests/test_fuzz_options.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from rsclviz.cli import main
from rsclviz.errors import RsclvizError
from rsclviz.model.config import TrainConfig


@pytest.fixture(scope="module")
def fx(tmp_path_factory, make_dataset, make_backbone):
    root = tmp_path_factory.mktemp("regr")
    data = make_dataset(root / "data", episodes=2, length=24, size=32)
    return {"root": root, "data": data, "bb": make_backbone(root / "bb", data, steps=2)}


def one_error(capsys) -> str:
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("rsclviz: error: "), err
    return err[0]


# -- 1. outputs that are not regular files ------------------------------------------------------

def test_the_rename_itself_refuses_a_target_that_became_a_fifo(tmp_path):
    from rsclviz.io import atomic_path

    target = tmp_path / "out.txt"
    with pytest.raises(RsclvizError, match="out.txt: the output exists and is not a regular file"):
        with atomic_path(target) as tmp:
            tmp.write_text("data")
            os.mkfifo(target)          # appears between the first check and the rename
    assert target.is_fifo() if hasattr(target, "is_fifo") else not target.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]   # no temporary left


def test_staged_outputs_refuse_a_target_that_became_a_directory(tmp_path):
    from rsclviz.io import staged_outputs

    out = tmp_path / "rep"
    out.mkdir()
    with pytest.raises(RsclvizError, match="report.json: the output exists and is a directory"):
        with staged_outputs(out) as st:
            (st / "report.json").write_text("{}")
            (out / "report.json").mkdir()
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]


def test_output_paths_under_a_file_or_on_a_device_are_refused(tmp_path):
    from rsclviz.io import check_output_dir, check_output_file

    (tmp_path / "f").write_text("x")
    with pytest.raises(RsclvizError, match=r"f/a/b.npz: cannot write there, .*f is not a directory"):
        check_output_file(tmp_path / "f" / "a" / "b.npz")
    with pytest.raises(RsclvizError, match="f: the output directory exists and is not a directory"):
        check_output_dir(tmp_path / "f")
    with pytest.raises(RsclvizError, match="/dev/null: the output exists and is not a regular file"):
        check_output_file("/dev/null")
    check_output_file(tmp_path / "new" / "deeper" / "x.npz")   # new folders are fine
    check_output_dir(tmp_path / "new" / "dir")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]   # checks create nothing


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_an_unwritable_place_is_refused(tmp_path):
    from rsclviz.io import check_output_file

    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    with pytest.raises(RsclvizError, match="is not writable"):
        check_output_file(ro / "x.npz")


# -- 2. pretrain-backbone --steps 0 / -1 -------------------------------------------------------

@pytest.mark.parametrize("steps", ["0", "-1"])
def test_pretrain_with_no_steps_fails_first_and_leaves_nothing(fx, capsys, steps):
    out = fx["root"] / f"bb-{steps}"
    assert main(["pretrain-backbone", "--data", str(fx["data"]), "--out", str(out), "--size", "tiny",
                 f"--steps={steps}"]) == 2
    assert one_error(capsys) == f"rsclviz: error: --steps must be >= 1, got {steps}"
    assert not out.exists()


def test_a_pretrain_failing_late_removes_its_output(fx, monkeypatch):
    import rsclviz.train.pretrain as pretrain

    out = fx["root"] / "bb-late"

    def boom(*a, **k):
        (Path(out) / "backbone.json").parent.mkdir(parents=True, exist_ok=True)
        (Path(out) / "backbone.json").write_text("{}")   # a complete-looking start
        raise OSError("disk full")

    monkeypatch.setattr(pretrain, "_pretrain_simclr", boom)
    with pytest.raises(OSError):
        pretrain.pretrain_backbone(fx["data"], out, size="tiny", steps=1, progress=False)
    assert not out.exists()


# -- 3. a failed train leaves nothing that blocks the rerun -------------------------------------

@pytest.mark.parametrize("change, message", [
    (dict(batch_size=100000), "config: batch_size must be <= 4096 (the limit), got 100000"),
    (dict(seed=-5), "config: seed must be >= 0, got -5"),
    (dict(tau=float("inf")), "config: tau must be finite, got inf"),
    (dict(noise_s=0), "config: noise_s must be > 0, got 0"),
    (dict(dit_heads=-2), "config: dit_heads must be >= 1, got -2"),
    (dict(lambda_init="x"), "config: lambda_init must be a number, got 'x'"),
    (dict(noise_beta_alpha=-1), "config: noise_beta_alpha must be > 0, got -1"),
    (dict(horizon=100000), "config: horizon must be <= 128 (the limit), got 100000"),
    (dict(threads=0), "config: threads must be >= 1, got 0"),
    (dict(dit_heads=3), "config: d_model 32 is not divisible by dit_heads 3"),
])
def test_train_config_values_are_checked_in_the_config(change, message):
    with pytest.raises(RsclvizError) as e:
        TrainConfig.for_size("tiny", **change)
    assert str(e.value) == message


def test_train_toml_values_fail_before_any_output(fx, capsys):
    toml = fx["root"] / "inf.toml"
    toml.write_text('size = "tiny"\ntau = inf\n')
    out = fx["root"] / "run-inf"
    assert main(["train", "--data", str(fx["data"]), "--backbone", str(fx["bb"]), "--out", str(out),
                 "--config", str(toml), "--no-progress"]) == 2
    assert one_error(capsys) == "rsclviz: error: config: tau must be finite, got inf"
    assert not out.exists()


def test_train_checks_the_batch_against_the_dataset_and_the_heads_against_the_backbone(fx):
    from rsclviz.train.trainer import train

    out = fx["root"] / "run-big"
    with pytest.raises(RsclvizError, match="48 frames, fewer than the batch_size 64"):
        train(fx["data"], fx["bb"], out, TrainConfig.for_size("tiny", batch_size=64), progress=False)
    with pytest.raises(RsclvizError, match="backbone width 16 is not divisible by adapter_heads 3"):
        train(fx["data"], fx["bb"], out, TrainConfig.for_size("tiny", adapter_heads=3), progress=False)
    assert not out.exists()


def test_a_train_failing_mid_run_is_removed_and_the_rerun_needs_no_resume(fx):
    from rsclviz.train.trainer import train

    out = fx["root"] / "mid" / "deeper" / "run"
    cfg = TrainConfig.for_size("tiny", steps=3, batch_size=8, ckpt_every=1)

    def fail_at_2(step, rec):
        if step == 2:
            raise RuntimeError("a bug at step 2")

    with pytest.raises(RuntimeError):
        train(fx["data"], fx["bb"], out, cfg, progress=False, callback=fail_at_2)
    # checkpoint step 1, metrics, backbone copy and the folders made for --out: all removed
    assert not (fx["root"] / "mid").exists()
    s = train(fx["data"], fx["bb"], out, cfg, progress=False)   # no "a run already exists"
    assert s["steps"] == 3 and (out / "model.safetensors").is_file()


def test_an_interrupted_train_is_kept_for_resume_and_a_failure_keeps_older_files(fx):
    from rsclviz.train.trainer import train

    out = fx["root"] / "run-int"
    cfg = TrainConfig.for_size("tiny", steps=3, batch_size=8, ckpt_every=1)

    def interrupt(step, rec):
        if step == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(fx["data"], fx["bb"], out, cfg, progress=False, callback=interrupt)
    assert (out / "checkpoints").is_dir()
    assert train(fx["data"], fx["bb"], out, cfg, resume=True, progress=False)["resumed_from"] == 2
    # a directory holding the user's own file: a failed run removes only what it added
    mine = fx["root"] / "run-mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError):
        train(fx["data"], fx["bb"], mine, cfg, progress=False,
              callback=lambda s, r: (_ for _ in ()).throw(RuntimeError("x")))
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]


# -- 4. options and --out checked before long work ----------------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["pipeline", "--projections", "foo"], "--projections must be one of tsne, umap, pca, got 'foo'"),
    (["pipeline", "--size", "huge"], "--size must be one of tiny, small, got 'huge'"),
    (["pipeline", "--steps", "0"], "--steps must be >= 1, got 0"),
    (["pipeline", "--workers", "0"], "--workers must be >= 1, got 0"),
    (["demo", "--stride", "0"], "--stride must be >= 1, got 0"),
    (["demo", "--workers", "0"], "--workers must be >= 1, got 0"),
])
def test_pipeline_and_demo_options_fail_before_generating(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    assert main(argv[:1] + ["--out", str(out)] + argv[1:]) == 2
    assert one_error(capsys) == f"rsclviz: error: {message}"
    assert not out.exists()


def test_bad_out_of_analyze_extract_evaluate_pretrain_fails_first(fx, tmp_path, capsys, write_arrays):
    paths = write_arrays(tmp_path, n_ep=4, t=6)
    bundle = tmp_path / "b.npz"
    assert main(["bundle", "from-arrays", "--embeddings", str(paths["embeddings"]), "--states",
                 str(paths["states"]), "--episode", str(paths["episode"]), "--out", str(bundle)]) == 0
    capsys.readouterr()
    f = tmp_path / "file"
    f.write_text("x")
    cases = [
        (["analyze", str(bundle), "--out", str(f)], f"{f}: the output directory exists and is not a directory"),
        (["analyze", str(bundle), "--out", str(f / "rep")], f"{f / 'rep'}: cannot write there, {f} is not a directory"),
        (["extract", str(bundle), "--data", str(fx["data"]), "--out", str(tmp_path)],
         f"{tmp_path}: the output exists and is a directory; refusing to replace it"),
        (["evaluate", "zero", "--episodes", "1", "--out", str(f)], f"{f}: the output directory exists and is not a directory"),
        (["pretrain-backbone", "--data", str(fx["data"]), "--out", str(f / "bb")],
         f"{f / 'bb'}: cannot write there, {f} is not a directory"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        assert one_error(capsys) == f"rsclviz: error: {message}"


# -- 5. analyze on 1-D and 0-D embeddings -------------------------------------------------------

def test_tsne_figures_of_one_dimensional_embeddings(tmp_path, capsys, write_arrays):
    paths = write_arrays(tmp_path, n_ep=6, t=10)
    np.save(paths["embeddings"], np.load(paths["embeddings"])[:, :1])
    bundle = tmp_path / "b1.npz"
    assert main(["bundle", "from-arrays", "--embeddings", str(paths["embeddings"]), "--states",
                 str(paths["states"]), "--episode", str(paths["episode"]), "--out", str(bundle)]) == 0
    out = tmp_path / "rep"
    assert main(["analyze", str(bundle), "--out", str(out), "--projections", "tsne", "--n-perm", "5",
                 "--n-boot", "10"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"report.json", "tsne_progress.png", "tsne_progress.pdf"} <= names, names   # no scenes: no scene figure


def test_zero_width_embeddings_are_refused():
    from rsclviz.bundle import Bundle

    with pytest.raises(RsclvizError, match="key 'embeddings': has 0 columns"):
        Bundle(np.zeros((4, 0), np.float32), np.zeros((4, 2), np.float32), np.array([0, 0, 1, 1]),
               np.array([0, 1, 0, 1]))


# -- 7. / 8. unvalidated and unbounded sizes ------------------------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["pretrain-backbone", "--batch-size", "0"], "--batch-size must be >= 2, got 0"),
    (["pretrain-backbone", "--batch-size", "100000"], "--batch-size must be <= 1024 (the limit), got 100000"),
    (["pretrain-backbone", "--threads", "0"], "--threads must be >= 1, got 0"),
    (["extract", "--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    (["extract", "--batch-size", "100000"], "--batch-size must be <= 4096 (the limit), got 100000"),
    (["evaluate", "--workers", "0"], "--workers must be >= 1, got 0"),
    (["evaluate", "--batch", "1000"], "--batch must be <= 256 (the limit), got 1000"),
    (["train", "--batch-size", "0"], "--batch-size must be >= 1, got 0"),
])
def test_sizes_are_validated_and_bounded(fx, tmp_path, capsys, argv, message):
    cmd = argv[0]
    base = {"pretrain-backbone": ["--data", str(fx["data"]), "--out", str(tmp_path / "o"), "--size", "tiny"],
            "extract": [str(fx["bb"]), "--data", str(fx["data"]), "--out", str(tmp_path / "o.npz")],
            "evaluate": ["zero", "--episodes", "1"],
            "train": ["--data", str(fx["data"]), "--backbone", str(fx["bb"]), "--out", str(tmp_path / "o"),
                      "--size", "tiny"]}[cmd]
    assert main([cmd] + base + argv[1:]) == 2
    assert one_error(capsys) == f"rsclviz: error: {message}"
    assert list(tmp_path.iterdir()) == []


# -- 9. temporaries of a killed writer ------------------------------------------------------------

def test_a_killed_writers_temporary_is_removed_by_the_next_write(tmp_path, make_episode):
    from rsclviz.datasets import write_dataset
    from rsclviz.io import temp_prefix

    root = tmp_path / "ds"
    code = ("import os, signal, sys; from rsclviz.io import make_temp_dir; "
            f"d = make_temp_dir({str(tmp_path)!r}, 'ds'); (d / 'part.parquet').write_text('x'); "
            "print(d, flush=True); os.kill(os.getpid(), signal.SIGKILL)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert r.returncode == -signal.SIGKILL
    stale = Path(r.stdout.strip())
    assert stale.is_dir() and stale.name.startswith(".ds.")
    live = tmp_path / (temp_prefix("ds") + "mine.tmp")   # this (live) process's: kept
    live.mkdir()
    other = tmp_path / ".ds.unrelated.tmp"                # not a writer's name: kept
    other.mkdir()
    write_dataset(root, [make_episode(0, 6, 16)], fps=10, progress=False)
    assert not stale.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["ds", live.name, other.name])


def test_a_killed_atomic_write_is_cleaned_by_the_next_one(tmp_path):
    from rsclviz.io import write_text

    code = ("import os, signal; from rsclviz.io import atomic_path\n"
            f"with atomic_path({str(tmp_path / 'r.json')!r}) as t:\n"
            "    t.write_text('half'); os.kill(os.getpid(), signal.SIGKILL)")
    r = subprocess.run([sys.executable, "-c", code], timeout=300,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert r.returncode == -signal.SIGKILL
    assert len(list(tmp_path.iterdir())) == 1   # the temporary
    write_text(tmp_path / "r.json", "{}")
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


# -- 10. one line on stderr -----------------------------------------------------------------------

def test_usage_errors_are_one_line_with_exit_2(capsys):
    assert main(["analyze", "--bogus"]) == 2
    line = one_error(capsys)
    assert line.startswith("rsclviz: error: No such option: --bogus") and "--help" in line
    assert main(["generate", "--out", "x", "--workers", "abc"]) == 2
    assert "Invalid value for '--workers'" in one_error(capsys)
    assert main(["frobnicate"]) == 2
    assert one_error(capsys) == "rsclviz: error: No such command 'frobnicate'. (see 'rsclviz --help')"


def test_multi_line_messages_and_warnings_become_one_line(monkeypatch, capsys):
    import typer

    def fails():
        warnings.warn("invalid value encountered in divide", RuntimeWarning)
        raise RsclvizError("x.parquet: corrupt\n  column 'a'\n\n  at row 3")

    def warns():
        warnings.warn("invalid value encountered in divide\nsecond line", RuntimeWarning)
        warnings.warn("invalid value encountered in divide\nsecond line", RuntimeWarning)

    app = typer.Typer()
    app.command("fails")(fails)
    app.command("warns")(warns)
    monkeypatch.setattr(sys.modules["rsclviz.cli"], "app", app)
    assert main(["fails"]) == 2
    assert capsys.readouterr().err == "rsclviz: error: x.parquet: corrupt column 'a' at row 3\n"
    assert main(["warns"]) == 0
    assert capsys.readouterr().err == ("rsclviz: warning: RuntimeWarning: invalid value encountered "
                                       "in divide second line\n")


@pytest.mark.parametrize("seed", ["-1", str(2**32)])
def test_seeds_outside_what_umap_and_tsne_accept_are_refused_first(tmp_path, capsys, seed, write_arrays):
    paths = write_arrays(tmp_path, n_ep=4, t=6)
    bundle = tmp_path / "b.npz"
    assert main(["bundle", "from-arrays", "--embeddings", str(paths["embeddings"]), "--states",
                 str(paths["states"]), "--episode", str(paths["episode"]), "--out", str(bundle)]) == 0
    capsys.readouterr()
    bound = ">= 0" if seed == "-1" else "<= 4294967295 (the limit)"
    for argv in (["view", str(bundle), "--save", str(tmp_path / "v.rrd"), "--projection", "umap"],
                 ["analyze", str(bundle), "--out", str(tmp_path / "rep"), "--projections", "umap"]):
        assert main(argv + [f"--seed={seed}"]) == 2
        assert one_error(capsys) == f"rsclviz: error: --seed must be {bound}, got {seed}"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["b.npz"] + [p.name for p in paths.values()])
