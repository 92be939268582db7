"""Atomic file output: every output is written to a temporary sibling and renamed when complete,
so a crash or a bad input never leaves a half-written file behind."""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


def umask_mode(directory: bool = False) -> int:
    """The mode a plain open()/mkdir() would give: 0o666 / 0o777 minus the process umask.

    tempfile.mkstemp/mkdtemp create private (0600/0700) entries; outputs renamed from them
    must get the usual permissions back.
    """
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def check_output_file(path: str | os.PathLike) -> None:
    """Refuse an output path that exists and is not a regular file (a directory, a symlink, a
    device, a FIFO): outputs replace only regular files. Raises RsclvizError."""
    from rsclviz.errors import RsclvizError

    p = Path(path)
    if p.is_symlink() or (p.exists() and not p.is_file()):
        kind = "a symlink" if p.is_symlink() else "a directory" if p.is_dir() else "not a regular file"
        raise RsclvizError(f"{p}: the output exists and is {kind}; refusing to replace it")


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is renamed to `path`.

    On any exception the temporary file is removed and `path` is left untouched.
    `suffix` is appended to the temporary name (some writers insist on an extension).
    """
    path = Path(path)
    check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, umask_mode())
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextmanager
def staged_outputs(out_dir: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty staging directory inside `out_dir` (created if needed); on success every
    file written into it is moved to the same relative path in `out_dir` (renames within one
    directory tree: one filesystem). Every target is checked before anything moves: an existing
    target or parent that is not a regular file / directory is refused (RsclvizError). On any
    exception nothing reaches `out_dir`, and an `out_dir` this call created is removed again."""
    import shutil

    from rsclviz.errors import RsclvizError

    out = Path(out_dir)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise RsclvizError(f"{out}: the output directory exists and is not a directory")
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=".rsclviz-staging-", dir=out))
    except OSError as e:
        raise RsclvizError(f"{out}: cannot create the output directory ({e.strerror})") from None
    try:
        yield stage
        files = sorted(p for p in stage.rglob("*") if p.is_file())
        for f in files:
            rel = f.relative_to(stage)
            for parent in list(rel.parents)[:-1]:   # the target's folders inside out
                q = out / parent
                if q.is_symlink() or (q.exists() and not q.is_dir()):
                    raise RsclvizError(f"{q}: exists and is not a directory; refusing to write into it")
            check_output_file(out / rel)
        for f in files:
            target = out / f.relative_to(stage)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.chmod(f, umask_mode())
            os.replace(f, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    shutil.rmtree(stage, ignore_errors=True)


def load_array_file(path: str | os.PathLike, kind: str, hint: str = ""):
    """np.load without pickles; a missing, pickled or unreadable file raises RsclvizError.

    Returns the ndarray (.npy) or NpzFile (.npz); the caller checks which one it expected.
    `kind` names the format in messages (".npy", ".npz"), `hint` is appended (e.g. " (--states)").
    """
    import numpy as np

    from rsclviz.errors import RsclvizError

    path = Path(path)
    if not path.exists():
        raise RsclvizError(f"{path}: no such file{hint}")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as e:
        raise RsclvizError(f"{path}: cannot read without unpickling ({e}); plain arrays only{hint}") from None
    except (OSError, EOFError) as e:
        raise RsclvizError(f"{path}: not a readable {kind} file ({e}){hint}") from None


def write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write a text file."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomically write `obj` as indented JSON (NaN written as null-safe strings is the caller's job)."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")
