"""Command-line entry point. Commands are thin: parse, call the library, print.

Each command imports the library inside its function (lazy on purpose, like the imports of
optional extras elsewhere): `rsclviz --help` and the light commands start without loading torch,
MuJoCo, matplotlib or rerun-sdk.

Bad input (`RsclvizError`) is reported as one line on stderr with exit status 2; no traceback
(set RSCLVIZ_DEBUG=1 to see one).
"""

from __future__ import annotations

import os
import re
import sys

from rsclviz.cli.app import app
from rsclviz.errors import RsclvizError

# Importing the command modules registers their commands on `app`.
from rsclviz.cli import data as _data  # noqa: F401,E402
from rsclviz.cli import demo as _demo  # noqa: F401,E402
from rsclviz.cli import evaluate as _evaluate  # noqa: F401,E402
from rsclviz.cli import extract as _extract  # noqa: F401,E402
from rsclviz.cli import generate as _generate  # noqa: F401,E402
from rsclviz.cli import measures as _measures  # noqa: F401,E402
from rsclviz.cli import pipeline as _pipeline  # noqa: F401,E402
from rsclviz.cli import train as _train  # noqa: F401,E402
from rsclviz.cli import view as _view  # noqa: F401,E402


def one_line(text: object) -> str:
    """A message as one line: embedded newlines and runs of blanks become single spaces."""
    return " ".join(str(text).split())


def command_options(argv: list[str]) -> dict[str, tuple[str, str | None, bool]]:
    """The options of the subcommand `argv` invokes: parameter name -> (flag, negative flag or
    None, is a boolean flag), e.g. {"record_rrd": ("--record-rrd", "--no-record-rrd", True)}."""
    import typer.main

    cmd = typer.main.get_command(app)
    for tok in argv:
        subs = getattr(cmd, "commands", None)
        if subs is None:
            break
        if tok in subs:
            cmd = subs[tok]
    return {p.name: (p.opts[0], (p.secondary_opts or [None])[0], bool(getattr(p, "is_flag", False)))
            for p in getattr(cmd, "params", []) if p.name and p.opts and p.opts[0].startswith("--")}


_REFERENCE = re.compile(r"`([a-z][a-z0-9_]*)(?:=([^`]*))?`")


def flag_names(msg: str, argv: list[str] | None) -> str:
    """Library messages name parameters; the CLI user sees the flags that set them.

    Two forms are rewritten, both only for options the invoked subcommand has:
    - a message that starts with a parameter (`batch_size must be >= 1`, `tasks: unknown ...`,
      after an optional `... config: ` prefix) names the flag when the user gave that flag
      (otherwise the value came from elsewhere, e.g. a config file, and the name stays);
    - a parameter quoted in backticks anywhere (`` `resume=True` ``, `` `layer='adapter'` ``,
      `` `out` ``) becomes the flag as typed: `--resume`, `--layer adapter`, `--out`
      (`name=False` of a boolean flag gives its negative form, `--no-figures`)."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        options = command_options(argv)
    except Exception:   # never let the error path itself fail
        return msg
    given = {a.split("=", 1)[0] for a in argv if a.startswith("--")}

    def reference(m: re.Match) -> str:
        name, value = m.group(1), m.group(2)
        if name not in options:
            return m.group(0)
        flag, negative, is_flag = options[name]
        if value is None:
            return flag
        value = value.strip("'\"")
        if is_flag:
            return (negative or flag) if value == "False" else flag
        return f"{flag} {value}"

    msg = _REFERENCE.sub(reference, msg)
    m = re.match(r"((?:[a-z ]*config: )?)([a-z][a-z0-9_]*)( must| is not|:)", msg)
    if m and m.group(2) in options and options[m.group(2)][0] in given:
        return options[m.group(2)][0] + msg[m.end(2):]   # "config: seed must ..." -> "--seed must ..."
    return msg


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; return the exit status (0 ok, 2 bad input or usage, 1 internal error).

    Everything it prints on stderr for a failure is one line: usage errors (click's boxed
    message), bad input (`RsclvizError`, newlines folded) and internal errors. Python warnings
    raised while a command runs are held back and printed as one `rsclviz: warning:` line each
    when it succeeds (a failure prints only its error)."""
    import warnings

    debug = os.environ.get("RSCLVIZ_DEBUG") == "1"
    with warnings.catch_warnings(record=True) as caught:   # the filters in force stay as they are
        rc = _run(argv, debug)
    if rc == 0:
        seen: set[str] = set()
        for w in caught:
            line = one_line(f"{w.category.__name__}: {w.message}")
            if line not in seen:
                seen.add(line)
                print(f"rsclviz: warning: {line}", file=sys.stderr)
    return rc


def _click_exceptions():
    """click's exception module(s): typer >= 0.2x vendors click as typer._click, older typer
    uses click itself."""
    mods = []
    try:
        from typer._click import exceptions as vendored
        mods.append(vendored)
    except ImportError:
        pass
    try:
        from click import exceptions as plain
        mods.append(plain)
    except ImportError:
        pass
    pick = lambda name: tuple(getattr(m, name) for m in mods if hasattr(m, name))  # noqa: E731
    return pick("NoArgsIsHelpError"), pick("UsageError"), pick("ClickException"), pick("Abort")


def _run(argv, debug: bool) -> int:
    no_args, usage, click_error, abort = _click_exceptions()
    try:
        # not standalone: usage errors come back as exceptions and are printed in one line here
        rc = app(args=argv, prog_name="rsclviz", standalone_mode=False)
        return rc if isinstance(rc, int) else 0
    except SystemExit as e:
        code = e.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except no_args as e:
        print(e.format_message())
        return 2
    except usage as e:
        if debug:
            raise
        cmd = e.ctx.command_path if e.ctx is not None else "rsclviz"
        print(f"rsclviz: error: {one_line(e.format_message())} (see '{cmd} --help')", file=sys.stderr)
        return 2
    except click_error as e:   # e.g. a bad file argument
        if debug:
            raise
        print(f"rsclviz: error: {one_line(e.format_message())}", file=sys.stderr)
        return 2
    except abort:
        print("rsclviz: aborted", file=sys.stderr)
        return 1
    except RsclvizError as e:
        if debug:
            raise
        print(f"rsclviz: error: {flag_names(one_line(e), argv)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rsclviz: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # an internal bug: still one line unless debugging
        if debug:
            raise
        print(f"rsclviz: internal error: {type(e).__name__}: {one_line(e)} "
              "(set RSCLVIZ_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1
