"""The one exception type for bad input.

Library code raises `RsclvizError` with a single line that names the offending file/key and the
problem; the CLI prints that line (no traceback) and exits with status 2.
"""


class RsclvizError(ValueError):
    """Bad user input: a one-line, human-readable message."""
