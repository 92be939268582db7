"""Command-line entry point. Commands are thin: parse, call the library, print.

Bad input (`RsclvizError`) is reported as one line on stderr with exit status 2; no traceback
(set RSCLVIZ_DEBUG=1 to see one).
"""

from __future__ import annotations

import os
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


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; return the exit status (0 ok, 2 bad input or usage, 1 internal error)."""
    debug = os.environ.get("RSCLVIZ_DEBUG") == "1"
    try:
        # standalone mode: typer/click handle --help and usage errors (exit 2) themselves and
        # finish with SystemExit; our own bad-input errors come through as RsclvizError.
        app(args=argv, prog_name="rsclviz")
        return 0
    except SystemExit as e:
        code = e.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except RsclvizError as e:
        if debug:
            raise
        print(f"rsclviz: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rsclviz: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # an internal bug: still one line unless debugging
        if debug:
            raise
        print(f"rsclviz: internal error: {type(e).__name__}: {e} "
              "(set RSCLVIZ_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1
