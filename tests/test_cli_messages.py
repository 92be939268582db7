"""The library names its parameters in messages; the CLI shows the flags that set them."""

from rsclviz.cli import command_options, flag_names


def test_command_options_follow_the_invoked_subcommand():
    ev = command_options(["evaluate", "zero", "--task", "reach"])
    assert ev["held_out"] == ("--held-out-scenes", "--no-held-out-scenes", True)
    assert ev["batch"] == ("--batch", None, False)
    assert command_options(["view", "b.npz"])["n_phases"][0] == "--phases"
    assert "name" in command_options(["bundle", "from-arrays"])   # nested group
    assert command_options([]) == {}


def test_leading_parameter_becomes_the_flag_only_when_the_user_gave_it():
    argv = ["view", "b.npz", "--phases", "0"]
    assert flag_names("n_phases must be >= 1, got 0", argv) == "--phases must be >= 1, got 0"
    assert flag_names("train config: seed must be >= 0, got -1", ["train", "d", "--seed", "-1"]) \
        == "--seed must be >= 0, got -1"
    # the value came from a config file: the config's key stays
    assert flag_names("train config: seed must be >= 0, got -1", ["train", "d", "--config", "c.toml"]) \
        == "train config: seed must be >= 0, got -1"
    assert flag_names("tasks: unknown task 'x'", ["generate", "--tasks", "x"]) == "--tasks: unknown task 'x'"


def test_quoted_references_become_flags_as_typed():
    assert flag_names("/r: a run already exists there (pass `resume=True` to continue it)", ["train", "d"]) \
        == "/r: a run already exists there (pass --resume to continue it)"
    assert flag_names("`pool='summary'` applies to `layer='adapter'` (the summary token)",
                      ["extract", "r", "--pool", "summary"]) == "--pool summary applies to --layer adapter (the summary token)"
    assert flag_names("install it or pass `figures=False`", ["analyze", "b.npz"]) \
        == "install it or pass --no-figures"
    assert flag_names("try `workers=1`", ["evaluate", "zero"]) == "try --workers 1"


def test_unknown_names_and_other_quotes_are_left_alone():
    # not an option of this command (pipeline has no --figures), prose in backticks, no command
    assert flag_names("pass `figures=False`", ["pipeline"]) == "pass `figures=False`"
    assert flag_names("needs a dataset made by `rsclviz generate`", ["evaluate", "zero"]) \
        == "needs a dataset made by `rsclviz generate`"
    assert flag_names("stride must be >= 1, got 0", []) == "stride must be >= 1, got 0"
