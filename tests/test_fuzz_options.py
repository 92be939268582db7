"""Property-based fuzz of every subcommand's options and output paths (hypothesis).

For each subcommand, one option at a time gets an out-of-range or ill-typed value, or an
output option gets a bad path (an existing file where a directory goes, a directory / FIFO /
device where a file goes, a path under a file, a symlink). Whatever the value, the command
must fail as the README promises: exit status 2, exactly one line on stderr (`rsclviz: error:
...`), no traceback, and nothing new or changed on disk (neither in the fixture directory nor in
the working directory). The CLI runs in-process on tiny fixtures, and every bad value must be
found before any real work, so the whole file takes seconds.
"""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rsclviz.cli import main

FUZZ = settings(max_examples=20, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def fx(tmp_path_factory, make_dataset, make_backbone, write_arrays):
    """Tiny dataset, backbone, trained run and bundle, plus a directory of bad output paths."""
    from rsclviz.model.config import TrainConfig
    from rsclviz.train.trainer import train

    root = tmp_path_factory.mktemp("fuzz")
    data = make_dataset(root / "data", episodes=2, length=24, size=32)
    bb = make_backbone(root / "bb", data, steps=2)
    run = root / "run"
    train(data, bb, run, TrainConfig.for_size("tiny", steps=1, batch_size=8), progress=False)
    arrays = write_arrays(root, n_ep=6, t=8)
    bundle = root / "b.npz"
    assert main(["bundle", "from-arrays", "--embeddings", str(arrays["embeddings"]), "--states",
                 str(arrays["states"]), "--episode", str(arrays["episode"]), "--scene",
                 str(arrays["scene"]), "--out", str(bundle)]) == 0
    bad = root / "bad"
    bad.mkdir()
    (bad / "file").write_text("a file")
    (bad / "file.rrd").write_text("a file")
    (bad / "dir").mkdir()
    (bad / "dir.npz").mkdir()
    (bad / "dir.rrd").mkdir()
    os.mkfifo(bad / "fifo")
    os.mkfifo(bad / "fifo.npz")
    os.mkfifo(bad / "fifo.rrd")
    os.symlink(bad / "dir", bad / "link")
    os.symlink(bad / "file", bad / "link.npz")
    cwd = root / "cwd"
    cwd.mkdir()
    return {"root": root, "data": data, "bb": bb, "run": run, "bundle": bundle, "arrays": arrays,
            "bad": bad, "cwd": cwd}


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under root with its type, size and mtime (FIFOs are never opened)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            s = p.lstat()
            out[str(p.relative_to(root))] = (s.st_mode, s.st_size if not p.is_dir() else 0,
                                             s.st_mtime_ns if p.is_file() else 0)
    return out


def fails_cleanly(fx, argv: list[str]) -> str:
    """Run the CLI in fx's working directory; assert the failure contract; return the line."""
    before = snapshot(fx["root"])
    err = io.StringIO()
    old = os.getcwd()
    os.chdir(fx["cwd"])
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(argv)
    finally:
        os.chdir(old)
    lines = err.getvalue().splitlines()
    assert rc == 2, (argv, rc, lines)
    assert len(lines) == 1 and lines[0].startswith("rsclviz: error: "), (argv, lines)
    assert "Traceback" not in lines[0] and "internal error" not in lines[0], (argv, lines)
    after = snapshot(fx["root"])
    assert after == before, (argv, sorted(set(after) ^ set(before)))
    return lines[0]


# -- values -------------------------------------------------------------------------------------

def below(lo: int):
    return st.integers(max_value=lo - 1, min_value=-10**12).map(str)


def above(hi: int):
    return st.integers(min_value=hi + 1, max_value=10**12).map(str)


# not an integer at all: click refuses these as usage errors (also exit 2, one line)
not_int = st.sampled_from(["abc", "1.5", "", "nan", "1e3", "0x10", "--", "½", "1 2"])
word = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12)


def bad_int(lo: int, hi: int | None = None):
    opts = [below(lo), not_int] + ([above(hi)] if hi is not None else [])
    return st.one_of(*opts)


def bad_choice(good: tuple[str, ...]):
    return word.filter(lambda w: w not in good and w != "none")


FILE_OUTS = ("dir", "dir.npz", "fifo", "fifo.npz", "link.npz", "file/sub.npz", "/dev/null")
DIR_OUTS = ("file", "fifo", "link", "file/sub", "/dev/null")
RRD_OUTS = ("dir.rrd", "fifo.rrd", "file/x.rrd", "file", "/dev/null")


def out_path(fx, name: str) -> str:
    return name if name.startswith("/") else str(fx["bad"] / name)


# -- per subcommand: the options, each with a strategy of bad values ----------------------------

def commands(fx) -> dict[str, tuple[list[str], dict]]:
    """subcommand -> (a valid argv but for the fuzzed option, {option: strategy})."""
    d, bb, run, b, a = (str(fx[k]) for k in ("data", "bb", "run", "bundle", "root"))
    new = str(fx["root"] / "new-output")   # never created: every example fails first
    arr = fx["arrays"]
    outs_dir = st.sampled_from(DIR_OUTS).map(lambda n: out_path(fx, n))
    outs_file = st.sampled_from(FILE_OUTS).map(lambda n: out_path(fx, n))
    return {
        "bundle from-arrays": (
            ["bundle", "from-arrays", "--embeddings", str(arr["embeddings"]), "--states",
             str(arr["states"]), "--episode", str(arr["episode"]), "--out", new + ".npz"],
            {"--out": outs_file,
             "--meta": st.sampled_from(["[1]", "{bad", "1", '"x"', "null"])}),  # @file: test_fuzz_files
        "bundle info": (["bundle", "info", b], {"--bogus": st.just("1")}),
        "dataset info": (["dataset", "info", d], {"--bogus": st.just("1")}),
        "analyze": (
            ["analyze", b, "--out", new, "--no-figures"],
            {"--k-cknna": bad_int(2, 1_000_000), "--k-knn": bad_int(1, 1_000_000),
             "--phases": bad_int(1), "--n-boot": bad_int(1, 1_000_000),
             "--n-perm": bad_int(1, 1_000_000), "--seed": bad_int(0, 2**32 - 1),
             "--stride": bad_int(1), "--knn-metric": bad_choice(("euclidean", "cosine")),
             "--out": outs_dir}),
        "analyze --figures": (
            ["analyze", b, "--out", new, "--figures", "--projections", "pca"],
            {"--projections": bad_choice(("tsne", "umap", "pca")),
             "--figure-task": st.just("no such task")}),
        "extract": (
            ["extract", run, "--data", d, "--out", new + ".npz"],
            {"--batch-size": bad_int(1, 4096), "--stride": bad_int(1),
             "--pool": bad_choice(("mean", "summary", "flatten")),
             "--layer": bad_choice(("adapter", "backbone", "summary", "projector")),
             "--episodes": st.sampled_from(["x", "1-", "5", "0,9", "-3"]), "--out": outs_file}),
        "generate": (
            ["generate", "--out", new, "--episodes", "1", "--no-progress"],
            {"--image-size": st.one_of(below(16), above(1024), not_int),
             "--episodes": bad_int(1), "--workers": bad_int(1, 64), "--seed": bad_int(0, 2**32 - 1),
             "--tasks": bad_choice(("open_door", "pick_place", "reach")),
             "--families": st.sampled_from(["9", "x", "0,0", "-1"]), "--out": outs_dir}),
        "pretrain-backbone": (
            ["pretrain-backbone", "--data", d, "--out", new, "--size", "tiny"],
            {"--steps": bad_int(1, 10_000_000), "--batch-size": bad_int(2, 1024),
             "--threads": bad_int(1, 256), "--seed": bad_int(0, 2**32 - 1),
             "--size": bad_choice(("tiny", "small")), "--out": outs_dir,
             "--objective": bad_choice(("simclr", "grounding")), "--scenes": bad_int(1, 1_000_000),
             "--workers": bad_int(1, 64)}),
        "train": (
            ["train", "--data", d, "--backbone", bb, "--out", new, "--size", "tiny", "--no-progress"],
            {"--steps": bad_int(1, 10_000_000), "--batch-size": st.one_of(bad_int(1, 4096), st.just("1000")),
             "--seed": bad_int(0, 2**32 - 1), "--threads": bad_int(1, 256),
             "--size": bad_choice(("tiny", "small")), "--out": outs_dir, "--cache-dir": outs_dir}),
        "evaluate": (
            ["evaluate", "zero", "--episodes", "1", "--workers", "1"],
            {"--workers": bad_int(1, 64), "--episodes": bad_int(1, 100_000),
             "--execute": bad_int(1, 16), "--batch": bad_int(1, 256), "--seed": bad_int(0, 2**32 - 1),
             "--task": bad_choice(("open_door", "pick_place", "reach")),
             "--families": st.sampled_from(["9", "x", "-1"]), "--out": outs_dir}),
        "view": (
            ["view", b, "--save", new + ".rrd"],
            {"--projection": bad_choice(("pca", "umap", "tsne")), "--phases": bad_int(1),
             "--jpeg-quality": bad_int(1, 95), "--window": bad_int(1), "--seed": bad_int(0, 2**32 - 1),
             "--save": st.sampled_from(RRD_OUTS).map(
                 lambda n: out_path(fx, n))}),
        "demo": (
            ["demo", "--out", new],
            {"--stride": bad_int(1), "--workers": bad_int(1, 64), "--seed": bad_int(0, 2**32 - 1),
             "--preset": bad_choice(("quick", "paper")), "--out": outs_dir}),
        "pipeline": (
            ["pipeline", "--out", new, "--size", "tiny"],
            {"--size": bad_choice(("tiny", "small")), "--projections": bad_choice(("tsne", "umap", "pca")),
             "--seeds": st.sampled_from(["x", "-1", "0,0", ","]), "--steps": bad_int(1, 10_000_000),
             "--pretrain-steps": bad_int(1, 10_000_000), "--stride": bad_int(1),
             "--episodes": bad_int(1), "--image-size": st.one_of(below(16), above(1024), not_int),
             "--workers": bad_int(1, 64), "--evaluate": below(0), "--preset": bad_choice(("quick", "paper")),
             "--out": outs_dir}),
    }


COMMANDS = ("bundle from-arrays", "bundle info", "dataset info", "analyze", "analyze --figures",
            "extract", "generate", "pretrain-backbone", "train", "evaluate", "view", "demo", "pipeline")


def with_option(argv: list[str], opt: str, value: str) -> list[str]:
    """argv with `opt value` set (replacing an existing value); `--opt=value` keeps values that
    start with '-' from being read as options."""
    out, skip = [], False
    for i, a in enumerate(argv):
        if skip:
            skip = False
            continue
        if a == opt:
            skip = True
            continue
        out.append(a)
    return out + [f"{opt}={value}"]


@pytest.mark.parametrize("command", COMMANDS)
def test_bad_options_fail_in_one_line_and_leave_nothing(fx, command):
    base, options = commands(fx)[command]

    @FUZZ
    @given(data=st.data())
    def check(data):
        opt = data.draw(st.sampled_from(sorted(options)), label="option")
        value = data.draw(options[opt], label="value")
        fails_cleanly(fx, with_option(base, opt, value))

    check()


BAD_TOML = {
    "tau": ["inf", "nan", "0", "-1", '"x"'], "beta": ["0", "-inf"], "noise_s": ["0", "1.5", "-0.1"],
    "noise_beta_alpha": ["-1", "0"], "noise_beta_beta": ["0"], "dit_heads": ["-2", "0", "3", "1.5"],
    "adapter_heads": ["0", "3"], "lambda_init": ['"x"', "-1", "inf"], "seed": ["-5", "1.0", "true"],
    "horizon": ["100000", "0"], "batch_size": ["100000", "1000", "0"], "steps": ["0", "-1", '"10"'],
    "lr": ["0", "nan"], "threads": ["0", "1000"], "rscl": ['"yes"', "1"], "cutoff_ratio": ["0", "1"],
    "warmup_ratio": ["1", "-0.5"], "adam_beta1": ["1", "-0.1"], "d_model": ["0", "100000"],
    "soft_target": ['"bogus"'], "augmentation": ["1"], "extra": ["[1]"], "no_such_key": ["1"],
}


@FUZZ
@given(key=st.sampled_from(sorted(BAD_TOML)), data=st.data())
def test_bad_train_config_values_fail_before_any_work(fx, key, data):
    value = data.draw(st.sampled_from(BAD_TOML[key]), label="value")
    toml = fx["root"] / "bad.toml"
    toml.write_text(f'size = "tiny"\n{key} = {value}\n')
    try:
        line = fails_cleanly(fx, ["train", "--data", str(fx["data"]), "--backbone", str(fx["bb"]),
                                  "--out", str(fx["root"] / "new-run"), "--config", str(toml),
                                  "--no-progress"])
    finally:
        toml.unlink()
    assert key in line, line
