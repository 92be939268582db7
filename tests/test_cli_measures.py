import json

import numpy as np
import pytest

from rsclviz.cli import main


def test_from_arrays_and_analyze_write_the_report(tmp_path, capsys, bundle_from_arrays):
    rc, bundle = bundle_from_arrays(tmp_path)
    assert rc == 0 and bundle.exists()
    out = tmp_path / "rep"
    rc = main(["analyze", str(bundle), str(bundle), "--out", str(out), "--n-perm", "20", "--n-boot", "100", "--no-figures"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["protocol"]["k_cknna"] == 10 and rep["protocol"]["n_phases"] == 32
    r0, r1 = rep["representations"]
    assert r0["name"] == "b" and r1["name"] == "b (2)"
    for key in ("value", "k"):
        assert key in r0["cknna"]
    for m in ("phase_accuracy", "scene_accuracy"):
        assert set(r0[m]) >= {"value", "ci95", "chance"}
        assert r0[m]["ci95"][0] <= r0[m]["value"] <= r0[m]["ci95"][1]
    assert r0["n_samples"] == 120 and r0["n_episodes"] == 12
    assert r0["meta"]["layer"] == "adapter"
    assert "| b |" in (out / "report.md").read_text()
    # deterministic: the same inputs give the same report
    out2 = tmp_path / "rep2"
    assert main(["analyze", str(bundle), str(bundle), "--out", str(out2), "--n-perm", "20", "--n-boot", "100", "--no-figures"]) == 0
    assert (out2 / "report.json").read_text().replace("rep2", "rep") == (out / "report.json").read_text()


def one_error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rsclviz: error:"), err
    assert "Traceback" not in err[0]
    return err[0]


def test_nan_input_is_one_line_exit_2_and_no_file(tmp_path, capsys, bundle_from_arrays):
    rc, out = bundle_from_arrays(tmp_path, nan=True)
    assert rc == 2 and not out.exists()
    assert "'embeddings'" in one_error_line(capsys)


def test_an_npz_given_as_embeddings_is_refused_before_it_is_read(tmp_path, capsys, monkeypatch,
                                                                  write_arrays):
    """Regression: the .npy options went through a reader of both formats, which decompressed a
    whole .npz before refusing it."""
    import rsclviz.io

    p = write_arrays(tmp_path)
    np.savez_compressed(tmp_path / "e.npz", embeddings=np.load(p["embeddings"]))

    def never(*a, **k):
        raise AssertionError("the archive was read")

    monkeypatch.setattr(rsclviz.io, "read_npz", never)
    out = tmp_path / "b.npz"
    rc = main(["bundle", "from-arrays", "--embeddings", str(tmp_path / "e.npz"), "--states",
               str(p["states"]), "--episode", str(p["episode"]), "--out", str(out)])
    assert rc == 2 and not out.exists()
    assert one_error_line(capsys).endswith(
        f"{tmp_path / 'e.npz'}: an .npz archive, expected a single .npy array (--embeddings)")


@pytest.mark.parametrize("args_fn,needle", [
    (lambda b, t: ["analyze", str(b), "--out", str(t / "r"), "--k-cknna", "200"], "too few"),
    (lambda b, t: ["analyze", str(t / "missing.npz"), "--out", str(t / "r")], "no such file"),
    (lambda b, t: ["analyze", str(b), "--out", str(t / "r"), "--knn-metric", "manhattan"], "--knn-metric"),
])
def test_analyze_bad_input(tmp_path, capsys, args_fn, needle, bundle_from_arrays):
    rc, b = bundle_from_arrays(tmp_path)
    capsys.readouterr()
    assert main(args_fn(b, tmp_path)) == 2
    assert needle in one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_name_sets_each_inputs_row_name(tmp_path, bundle_from_arrays):
    _, bundle = bundle_from_arrays(tmp_path)
    out = tmp_path / "rep"
    assert main(["analyze", str(bundle), str(bundle), "--name", "action-only", "--name", "RS-CL (mean), B=64",
                 "--out", str(out), "--n-perm", "20", "--n-boot", "100", "--no-figures"]) == 0
    rows = json.loads((out / "report.json").read_text())["representations"]
    assert [r["name"] for r in rows] == ["action-only", "RS-CL (mean), B=64"]
    assert "| RS-CL (mean), B=64 |" in (out / "report.md").read_text()
    # the names change nothing else: the same numbers as without them
    out2 = tmp_path / "rep2"
    assert main(["analyze", str(bundle), str(bundle), "--out", str(out2), "--n-perm", "20", "--n-boot", "100",
                 "--no-figures"]) == 0
    plain = json.loads((out2 / "report.json").read_text())["representations"]
    for a, b in zip(rows, plain):
        assert a["cknna"]["value"] == b["cknna"]["value"]
        assert a["phase_accuracy"]["value"] == b["phase_accuracy"]["value"]


@pytest.mark.parametrize("names,needle", [
    (["a"], "--name given 1 time(s) for 2 input(s)"),
    (["a", "b", "c"], "--name given 3 time(s) for 2 input(s)"),
    (["a", " "], "--name: a row name is empty"),
    (["a", "a"], "--name: ['a'] given more than once"),
])
def test_name_errors_before_any_output(tmp_path, capsys, bundle_from_arrays, names, needle):
    _, bundle = bundle_from_arrays(tmp_path)
    capsys.readouterr()
    args = ["analyze", str(bundle), str(bundle), "--out", str(tmp_path / "r"), "--no-figures"]
    for n in names:
        args += ["--name", n]
    assert main(args) == 2
    assert needle in one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_single_episode_and_unknown_keys_and_mismatch(tmp_path, capsys):
    rng = np.random.default_rng(0)
    base = dict(embeddings=rng.normal(size=(30, 4)).astype(np.float32),
                states=rng.normal(size=(30, 3)).astype(np.float32),
                episode=np.zeros(30, dtype=np.int64), frame=np.arange(30))
    np.savez(tmp_path / "one.npz", **base)
    assert main(["analyze", str(tmp_path / "one.npz"), "--out", str(tmp_path / "r")]) == 2
    assert "at least 2 episodes" in one_error_line(capsys)
    np.savez(tmp_path / "unk.npz", **base, colour=np.zeros(30))
    assert main(["analyze", str(tmp_path / "unk.npz"), "--out", str(tmp_path / "r")]) == 2
    assert "unknown key" in one_error_line(capsys)
    np.savez(tmp_path / "mis.npz", **{**base, "states": base["states"][:20]})
    assert main(["analyze", str(tmp_path / "mis.npz"), "--out", str(tmp_path / "r")]) == 2
    assert "'states': has 20 rows" in one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_bundle_info(tmp_path, capsys, bundle_from_arrays):
    _, b = bundle_from_arrays(tmp_path)
    capsys.readouterr()
    assert main(["bundle", "info", str(b)]) == 0
    out = capsys.readouterr().out
    assert "N=120 samples, 12 episodes" in out and '"layer": "adapter"' in out
