"""Which checkpoints rsclviz reads, and the one-line errors for everything else: LeRobot
directories (training output, save_pretrained, step dir) without lerobot installed, Isaac-GR00T
and Hugging Face directories, pickles, bare weights; `analyze` without matplotlib; outputs that
are not regular files. The real LeRobot path is checked by tests/lerobot_venv.sh."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rsclviz.checkpoints import checkpoint_kind
from rsclviz.cli import main
from rsclviz.errors import RsclvizError
from rsclviz.lerobot_policy import display_name, find_lerobot_checkpoint
from rsclviz.train.checkpoint import FORMAT

HAS_LEROBOT = importlib.util.find_spec("lerobot") is not None


def fake_lerobot(d: Path, ptype: str = "act") -> Path:
    """The files a lerobot 0.4 `save_pretrained` writes (contents are not read by these tests)."""
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps({
        "type": ptype, "n_obs_steps": 1, "device": "cpu",
        "input_features": {"observation.state": {"type": "STATE", "shape": [10]}},
        "output_features": {"action": {"type": "ACTION", "shape": [7]}}}))
    (d / "model.safetensors").write_bytes(b"")
    (d / "policy_preprocessor.json").write_text("{}")
    return d


def test_kinds_and_where_the_lerobot_model_is(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"format": FORMAT, "config": {}, "model": {}}))
    assert checkpoint_kind(run) == "rsclviz"
    out = tmp_path / "act-run"
    pm = fake_lerobot(out / "checkpoints" / "000020" / "pretrained_model")
    os.symlink("000020", out / "checkpoints" / "last")
    for p in (out, out / "checkpoints" / "last", pm):  # training output, step dir, model dir
        assert checkpoint_kind(p) == "lerobot"
        assert find_lerobot_checkpoint(p).resolve() == pm.resolve()
    assert display_name(out, find_lerobot_checkpoint(out)) == "act-run"
    assert display_name(pm, pm) == "act-run"  # .../act-run/checkpoints/<step>/pretrained_model
    assert checkpoint_kind(tmp_path / "b.npz") is None  # a file: a bundle, not a checkpoint


@pytest.mark.parametrize("setup, message", [
    (lambda d: (d / "config.json").write_text('{"model_type": "gr00t_n1_5", "backbone_cfg": {}}'),
     "an Isaac-GR00T checkpoint"),
    (lambda d: (d / "config.json").write_text('{"model_type": "siglip_vision_model"}'),
     "a Hugging Face model"),
    (lambda d: (d / "config.json").write_text('{"lr": 0.1}'),
     "neither an rsclviz training config nor a LeRobot policy config"),
    (lambda d: (d / "checkpoints").mkdir(), "without a readable checkpoint"),
    (lambda d: (d / "notes.txt").write_text("x"), "no config.json"),
])
def test_unsupported_directories_name_what_they_are_and_what_is_supported(tmp_path, setup, message):
    d = tmp_path / "ck"
    d.mkdir()
    setup(d)
    with pytest.raises(RsclvizError, match=message) as e:
        checkpoint_kind(d)
    assert "supported checkpoints:" in str(e.value) and "rsclviz.extract.capture" in str(e.value)


def test_pickles_and_bare_weights_are_refused(tmp_path):
    (tmp_path / "model.pt").write_bytes(b"\x80\x04")
    with pytest.raises(RsclvizError, match="refusing to load a pickle"):
        checkpoint_kind(tmp_path / "model.pt")
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(RsclvizError, match="a bare weights file"):
        checkpoint_kind(tmp_path / "model.safetensors")


@pytest.mark.skipif(HAS_LEROBOT, reason="lerobot is installed here")
def test_lerobot_checkpoint_without_lerobot_is_a_one_line_error(tmp_path, capsys):
    ck = fake_lerobot(tmp_path / "out" / "checkpoints" / "last" / "pretrained_model")
    rc = main(["analyze", str(tmp_path / "out"), "--data", str(tmp_path), "--out",
               str(tmp_path / "rep")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert "a LeRobot act checkpoint; reading it needs lerobot" in err and str(ck) in err
    assert not (tmp_path / "rep").exists()


def test_lerobot_checkpoint_without_preprocessor(tmp_path):
    from rsclviz.lerobot_policy import load_lerobot_policy

    ck = fake_lerobot(tmp_path / "pm")
    (ck / "policy_preprocessor.json").unlink()
    with pytest.raises(RsclvizError, match="no policy_preprocessor.json"):
        load_lerobot_policy(ck)


def test_analyze_without_matplotlib_writes_nothing(tmp_path, bundle_from_arrays):
    rc, bundle = bundle_from_arrays(tmp_path)
    assert rc == 0
    out = tmp_path / "rep"
    code = ("import sys; sys.modules['matplotlib'] = None\n"  # import matplotlib -> ImportError
            "from rsclviz.cli import main\n"
            f"sys.exit(main(['analyze', {str(bundle)!r}, '--out', {str(out)!r}, '--n-perm', '5', "
            "'--n-boot', '10']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "figures need matplotlib" in r.stderr and "--no-figures" in r.stderr
    assert not out.exists()


def test_a_failing_figure_stage_leaves_out_untouched(tmp_path, monkeypatch, bundle_from_arrays):
    import rsclviz.viz.figures as figures

    rc, bundle = bundle_from_arrays(tmp_path)
    out = tmp_path / "rep"
    out.mkdir()
    (out / "report.md").write_text("old")

    def boom(*a, **k):
        raise RsclvizError("figure failed")

    monkeypatch.setattr(figures, "report_figures", boom)
    assert main(["analyze", str(bundle), "--out", str(out), "--n-perm", "5", "--n-boot", "10",
                 "--projections", "pca"]) == 2
    assert sorted(p.name for p in out.iterdir()) == ["report.md"]  # no staging dir left either
    assert (out / "report.md").read_text() == "old"


def test_outputs_that_are_not_regular_files_are_refused(tmp_path, capsys, bundle_from_arrays):
    rc, bundle = bundle_from_arrays(tmp_path)
    (tmp_path / "dir.npz").mkdir()
    os.symlink(bundle, tmp_path / "link.npz")
    for target, kind in (("dir.npz", "a directory"), ("link.npz", "a symlink")):
        rc = main(["bundle", "from-arrays", "--embeddings", str(tmp_path / "embeddings.npy"),
                   "--states", str(tmp_path / "states.npy"), "--episode",
                   str(tmp_path / "episode.npy"), "--out", str(tmp_path / target)])
        err = capsys.readouterr().err
        assert rc == 2 and f"exists and is {kind}; refusing to replace it" in err
    assert (tmp_path / "dir.npz").is_dir() and (tmp_path / "link.npz").is_symlink()
    out = tmp_path / "rep"
    out.mkdir()
    (out / "report.json").mkdir()  # analyze refuses before moving anything in
    assert main(["analyze", str(bundle), "--out", str(out), "--no-figures", "--n-perm", "5",
                 "--n-boot", "10"]) == 2
    assert "report.json: the output exists and is a directory" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]


def _run_blocking(module: str, argv: list[str], version: str | None = None):
    """Run the CLI in a subprocess where `import rerun` fails (version None) or reports `version`."""
    fake = ("import sys, types; m = types.ModuleType('rerun'); m.__version__ = %r; "
            "sys.modules['rerun'] = m" % version) if version else f"import sys; sys.modules[{module!r}] = None"
    code = f"{fake}\nfrom rsclviz.cli import main\nsys.exit(main({argv!r}))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("version, message", [
    (None, "rsclviz view needs rerun-sdk >= 0.24, which is not installed here: pip install 'rsclviz[viewer]'"),
    ("0.22.1", "rsclviz view needs rerun-sdk >= 0.24; this environment has 0.22.1"),
])
def test_viewer_without_a_usable_rerun_is_a_one_line_error(tmp_path, version, message, bundle_from_arrays):
    rc, bundle = bundle_from_arrays(tmp_path)
    out = tmp_path / "v.rrd"
    r = _run_blocking("rerun", ["view", str(bundle), "--save", str(out)], version)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and message in r.stderr, r.stderr
    assert not out.exists()
    r = _run_blocking("rerun", ["evaluate", "zero", "--task", "reach", "--episodes", "1",
                                "--record-rrd", "--out", str(tmp_path / "ev")],
                      version)
    assert r.returncode == 2 and "--record-rrd needs rerun-sdk >= 0.24" in r.stderr, r.stderr
    assert not (tmp_path / "ev").exists()


def test_staged_outputs_move_all_or_nothing(tmp_path):
    from rsclviz.io import staged_outputs

    out = tmp_path / "out"
    with staged_outputs(out) as st:
        (st / "sub").mkdir()
        (st / "sub" / "f.txt").write_text("f")
        (st / "a.txt").write_text("a")
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == ["a.txt", "sub", "sub/f.txt"]
    (out / "sub" / "f.txt").write_text("old")
    (out / "b").write_text("a file where a folder would go")
    with pytest.raises(RsclvizError, match="exists and is not a directory"):
        with staged_outputs(out) as st:
            (st / "a.txt").write_text("new")
            (st / "b").mkdir()
            (st / "b" / "x.txt").write_text("x")
    assert (out / "a.txt").read_text() == "a" and (out / "sub" / "f.txt").read_text() == "old"
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "b", "sub"]  # nothing moved, no stage
    fresh = tmp_path / "fresh"
    with pytest.raises(ValueError):
        with staged_outputs(fresh) as st:
            (st / "a.txt").write_text("a")
            raise ValueError("the work failed")
    assert not fresh.exists()  # the directory it created is gone again
