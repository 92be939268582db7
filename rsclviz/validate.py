"""Type and range checks for parameters and config values, with one-line `RsclvizError`s that
name the parameter (library names, not CLI flags: the CLI maps them).

    check_int("batch_size", v, 1, MAX_BATCH)        # an int (not a bool) in [1, MAX_BATCH]
    check_number("tau", v, 0, open_lo=True)         # a finite int/float > 0
"""

from __future__ import annotations

import math
from typing import Any

from rsclviz.errors import RsclvizError

# Upper bounds that keep one process inside an ordinary machine (say them in messages).
MAX_THREADS = 256
MAX_WORKERS = 64
MAX_SEED = 2**32 - 1   # what every seeded library here accepts (UMAP, scikit-learn, numpy legacy)


def check_int(name: str, v: Any, lo: int | None = None, hi: int | None = None,
              where: str = "") -> int:
    """`v` must be an int (bools and floats are refused) with lo <= v <= hi; returns it."""
    pre = f"{where}: " if where else ""
    if isinstance(v, bool) or not isinstance(v, int):
        raise RsclvizError(f"{pre}{name} must be an integer, got {v!r}")
    if lo is not None and v < lo:
        raise RsclvizError(f"{pre}{name} must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise RsclvizError(f"{pre}{name} must be <= {hi} (the limit), got {v}")
    return v


def check_number(name: str, v: Any, lo: float | None = None, hi: float | None = None,
                 open_lo: bool = False, open_hi: bool = False, where: str = "") -> float:
    """`v` must be a finite int or float (not a bool) in the range [lo, hi] (open ends with
    `open_lo` / `open_hi`); returns it as a float."""
    pre = f"{where}: " if where else ""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RsclvizError(f"{pre}{name} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise RsclvizError(f"{pre}{name} must be finite, got {v!r}")
    if lo is not None and (v <= lo if open_lo else v < lo):
        raise RsclvizError(f"{pre}{name} must be {'>' if open_lo else '>='} {lo}, got {v!r}")
    if hi is not None and (v >= hi if open_hi else v > hi):
        raise RsclvizError(f"{pre}{name} must be {'<' if open_hi else '<='} {hi}, got {v!r}")
    return float(v)


def check_choice(name: str, v: Any, choices: tuple, where: str = "") -> Any:
    pre = f"{where}: " if where else ""
    if not isinstance(v, str) or v not in choices:
        raise RsclvizError(f"{pre}{name} must be one of {', '.join(map(str, choices))}, got {v!r}")
    return v


def check_bool(name: str, v: Any, where: str = "") -> bool:
    pre = f"{where}: " if where else ""
    if not isinstance(v, bool):
        raise RsclvizError(f"{pre}{name} must be true or false, got {v!r}")
    return v
