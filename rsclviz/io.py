"""File helpers shared by every module that reads or writes files.

Atomic output: every output (file or directory) is written to a temporary sibling and renamed
when complete, so a crash or a bad input never leaves a half-written output behind. Also: plain
array files without pickles, file digests, and weights as safetensors (never pickles)."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import stat
import struct
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from rsclviz.errors import RsclvizError


def umask_mode(directory: bool = False) -> int:
    """The mode a plain open()/mkdir() would give: 0o666 / 0o777 minus the process umask.

    tempfile.mkstemp/mkdtemp create private (0600/0700) entries; outputs renamed from them
    must get the usual permissions back.
    """
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def _kind(p: Path) -> str:
    return "a symlink" if p.is_symlink() else "a directory" if p.is_dir() else "not a regular file"


def _check_parent(p: Path) -> None:
    """The nearest existing ancestor of `p` must be a writable directory (folders below it are
    created by the writer)."""
    q = p.parent
    while not q.exists() and not q.is_symlink() and q != q.parent:
        q = q.parent
    if q.exists() and not q.is_dir():
        raise RsclvizError(f"{p}: cannot write there, {q} is not a directory")
    if q.is_dir() and not os.access(q, os.W_OK | os.X_OK):
        raise RsclvizError(f"{p}: cannot write there, {q} is not writable")


def check_output_file(path: str | os.PathLike) -> None:
    """Refuse an output path that exists and is not a regular file (a directory, a symlink, a
    device, a FIFO): outputs replace only regular files; a new path must lie in (or below) a
    writable directory. Raises RsclvizError."""
    p = Path(path)
    if p.is_symlink() or (p.exists() and not p.is_file()):
        raise RsclvizError(f"{p}: the output exists and is {_kind(p)}; refusing to replace it")
    _check_parent(p)


def check_output_dir(path: str | os.PathLike) -> None:
    """Refuse an output directory that exists and is not a directory (a file, a symlink, a device)
    or that cannot be created (under a file, in an unwritable place). Raises RsclvizError."""
    p = Path(path)
    if p.is_symlink() or (p.exists() and not p.is_dir()):
        raise RsclvizError(f"{p}: the output directory exists and is {'a symlink' if p.is_symlink() else 'not a directory'}")
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            raise RsclvizError(f"{p}: the output directory is not writable")
        return
    _check_parent(p)


def _first_missing(p: Path) -> Path:
    """The highest folder of `p`'s path that does not exist yet (`p` itself when its parent
    exists): what creating `p` with parents=True adds."""
    top = p
    while not top.parent.exists() and top.parent != top.parent.parent:
        top = top.parent
    return top


def _safe_replace(src: Path, dst: Path) -> None:
    """os.replace that refuses, at the moment of the rename, a target that is not a regular
    file (it may have appeared after the first check)."""
    try:
        st = os.lstat(dst)
    except FileNotFoundError:
        pass
    else:
        if not stat.S_ISREG(st.st_mode):
            raise RsclvizError(f"{dst}: the output exists and is {_kind(dst)}; refusing to replace it")
    os.replace(src, dst)


# Temporary names carry the writer's process id (and a host tag): a writer killed with SIGKILL
# cannot clean up, so the next writer of the same output removes the temporaries of dead ones.
_HOST = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:6]


def temp_prefix(name: str) -> str:
    """The prefix of this process's temporaries for the output `name`: `.NAME.PID-HOST.`"""
    return f".{name}.{os.getpid()}-{_HOST}."


def clean_stale_temps(directory: str | os.PathLike, name: str) -> list[Path]:
    """Remove `.NAME.PID-HOST.*` temporaries in `directory` whose writer (this host, PID) is no
    longer alive; returns what was removed. Temporaries of live processes (or another host)
    and names of any other shape are left alone."""
    d = Path(directory)
    removed: list[Path] = []
    if not d.is_dir():
        return removed
    pat = re.compile(re.escape(f".{name}.") + r"(\d+)-" + re.escape(_HOST) + r"\.[^/]+$")
    try:
        entries = list(d.iterdir())
    except OSError:
        return removed
    for e in entries:
        m = pat.match(e.name)
        if not m or not _dead(int(m.group(1))):
            continue
        if e.is_dir() and not e.is_symlink():
            shutil.rmtree(e, ignore_errors=True)
        else:
            e.unlink(missing_ok=True)
        removed.append(e)
    return removed


def _dead(pid: int) -> bool:
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, ValueError):
        return False
    return False


def make_temp_dir(parent: str | os.PathLike, name: str, suffix: str = ".tmp") -> Path:
    """A new private temporary directory `PARENT/.NAME.PID-HOST.XXXX.tmp` (stale ones of dead
    writers are removed first)."""
    clean_stale_temps(parent, name)
    return Path(tempfile.mkdtemp(prefix=temp_prefix(name), suffix=suffix, dir=parent))


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is renamed to `path`.

    On any exception the temporary file is removed and `path` is left untouched.
    `suffix` is appended to the temporary name (some writers insist on an extension).
    """
    path = Path(path)
    check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path.name), suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, umask_mode())
    try:
        yield tmp_path
        _safe_replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextmanager
def removed_on_failure(out_dir: str | os.PathLike, keep: tuple[type[BaseException], ...] = (KeyboardInterrupt,)) -> Iterator[Path]:
    """Check `out_dir` as an output directory (`check_output_dir`), then run the body; if it
    raises, every entry the body added to `out_dir` is removed again (and `out_dir` itself when
    the body created it), so the corrected rerun starts clean. Exceptions in `keep` (an
    interruption, whose partial work a rerun resumes) leave everything in place."""
    out = Path(out_dir)
    check_output_dir(out)
    existed = out.is_dir()
    before = {e.name for e in out.iterdir()} if existed else set()
    top = _first_missing(out)
    try:
        yield out
    except keep:
        raise
    except BaseException:
        if not existed:
            shutil.rmtree(top, ignore_errors=True)   # with the folders made above `out`
        elif out.is_dir() and not out.is_symlink():
            for e in out.iterdir():
                if e.name not in before:
                    if e.is_dir() and not e.is_symlink():
                        shutil.rmtree(e, ignore_errors=True)
                    else:
                        e.unlink(missing_ok=True)
        raise


@contextmanager
def staged_outputs(out_dir: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty staging directory inside `out_dir` (created if needed); on success every
    file written into it is moved to the same relative path in `out_dir` (renames within one
    directory tree: one filesystem). Every target is checked before anything moves: an existing
    target or parent that is not a regular file / directory is refused (RsclvizError). On any
    exception nothing reaches `out_dir`, and an `out_dir` this call created is removed again."""
    out = Path(out_dir)
    check_output_dir(out)
    created = not out.exists()
    top = _first_missing(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        stage = make_temp_dir(out, "rsclviz-staging")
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
            _safe_replace(f, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        if created:
            shutil.rmtree(top, ignore_errors=True)
        raise
    shutil.rmtree(stage, ignore_errors=True)


NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # a zip with members / an empty zip
MAX_DEFLATE_RATIO = 1032  # deflate cannot expand data by more than this (RFC 1951 limit)


def array_bytes_limit() -> int:
    """The most array data one .npy/.npz file may declare: RSCLVIZ_MAX_ARRAY_BYTES if set, else
    this machine's physical memory (a file declaring more could never be loaded)."""
    env = os.environ.get("RSCLVIZ_MAX_ARRAY_BYTES")
    if env and env.strip().isdigit():
        return int(env)
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 64 << 30


def _size(n: int) -> str:
    for unit, k in (("TiB", 40), ("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if n >= 1 << k:
            return f"{n / (1 << k):.1f} {unit}"
    return f"{n} bytes"


def _npy_header(f, where: str) -> tuple[tuple[int, ...], Any, int]:
    """(shape, dtype, data bytes) of the .npy stream `f`, which is left at the data.

    Raises RsclvizError for a malformed header or an object dtype (readable only by unpickling)."""
    import numpy as np
    from numpy.lib import format as npf

    try:
        version = npf.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = npf.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = npf.read_array_header_2_0(f)
        elif version == (3, 0):  # 2.0 with a UTF-8 header (non-latin-1 field names)
            shape, dtype = _npy_header_3_0(f)
        else:
            raise ValueError(f"unsupported .npy format version {version}")
    except (ValueError, SyntaxError, TypeError, EOFError, OSError, UnicodeDecodeError, KeyError,
            IndexError, RecursionError) as e:
        raise RsclvizError(f"{where}: not a readable .npy array ({one_line(e)})") from None
    if dtype.hasobject:
        raise RsclvizError(f"{where}: holds Python objects (dtype {dtype}), which only unpickling "
                           "could read; store plain numeric or string arrays")
    nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize if shape else dtype.itemsize
    return tuple(shape), dtype, nbytes


NPY_MAX_HEADER_SIZE = 10000  # numpy's own limit on what it hands to ast.literal_eval


def _npy_header_3_0(f) -> tuple[tuple[int, ...], Any]:
    """(shape, dtype) of a format 3.0 header (numpy's public readers stop at 2.0; numpy's own
    `read_array` reads 3.0). Raises ValueError / EOFError for a malformed header."""
    import ast
    import struct

    from numpy.lib import format as npf

    raw = f.read(4)
    if len(raw) != 4:
        raise EOFError("the .npy header length is cut off")
    (length,) = struct.unpack("<I", raw)
    if length > NPY_MAX_HEADER_SIZE:
        raise ValueError(f"header of {length} bytes, more than {NPY_MAX_HEADER_SIZE}")
    text = f.read(length)
    if len(text) != length:
        raise EOFError("the .npy header is cut off")
    header = ast.literal_eval(text.decode("utf-8"))
    if (not isinstance(header, dict) or sorted(header) != ["descr", "fortran_order", "shape"]
            or not isinstance(header["shape"], tuple)
            or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in header["shape"])
            or not isinstance(header["fortran_order"], bool)):
        raise ValueError(f"malformed header {header!r:.200}")
    return header["shape"], npf.descr_to_dtype(header["descr"])


def _check_declared(where: str, shape, dtype, nbytes: int, available: int | None) -> None:
    if available is not None and nbytes > available:
        raise RsclvizError(f"{where}: truncated or corrupt: its header declares shape {shape} "
                           f"{dtype} ({_size(nbytes)}) but only {_size(max(available, 0))} of "
                           "data follow")
    limit = array_bytes_limit()
    if nbytes > limit:
        raise RsclvizError(f"{where}: declares shape {shape} {dtype} ({_size(nbytes)}), more than "
                           f"the limit of {_size(limit)} of array data per file (this machine's "
                           "memory, or RSCLVIZ_MAX_ARRAY_BYTES)")


def _file_kind(path: Path, head: bytes) -> str:
    if head.startswith(NPY_MAGIC):
        return "npy"
    if head.startswith(ZIP_MAGICS):
        return "npz"
    return "other"


def _not_an_array_file(path: Path, head: bytes, hint: str) -> "Exception":
    if not head:
        return RsclvizError(f"{path}: empty file, not an .npy or .npz array file{hint}")
    if head[:1] == b"\x80":
        return RsclvizError(f"{path}: a Python pickle, which rsclviz never loads; save plain "
                            f"arrays with numpy.save / numpy.savez{hint}")
    return RsclvizError(f"{path}: not an .npy or .npz array file (it starts with {head[:8]!r}){hint}")


def read_npy(path: str | os.PathLike, hint: str = ""):
    """One .npy array, without pickles; the declared shape is checked against the file size (and
    `array_bytes_limit()`) before anything is allocated. Any problem raises RsclvizError naming
    the file; `hint` is appended to messages (e.g. " (--states)")."""
    import numpy as np

    path = Path(path)
    head = _open_head(path, hint)
    if _file_kind(path, head) != "npy":
        if _file_kind(path, head) == "npz":
            raise RsclvizError(f"{path}: an .npz archive, expected a single .npy array{hint}")
        raise _not_an_array_file(path, head, hint)
    try:
        with open(path, "rb") as f:
            shape, dtype, nbytes = _npy_header(f, f"{path}{hint}")
            _check_declared(f"{path}{hint}", shape, dtype, nbytes, os.fstat(f.fileno()).st_size - f.tell())
            f.seek(0)
            return np.lib.format.read_array(f, allow_pickle=False)
    except OSError as e:
        raise RsclvizError(f"{path}: cannot read ({e.strerror or one_line(e)}){hint}") from None
    except ValueError as e:
        if isinstance(e, RsclvizError):
            raise
        raise RsclvizError(f"{path}: not a readable .npy array ({one_line(e)}){hint}") from None


def read_npz(path: str | os.PathLike, hint: str = "") -> dict[str, Any]:
    """All arrays of an .npz archive by key (member name without ".npy"), without pickles.

    Before anything is allocated, each member's declared shape x dtype is checked against the
    bytes the archive holds for it (and the total against `array_bytes_limit()`); a truncated
    or CRC-damaged archive, a member that is not an .npy array or holds objects raises
    RsclvizError naming the file and the member."""
    import zipfile
    import zlib

    import numpy as np

    path = Path(path)
    head = _open_head(path, hint)
    kind = _file_kind(path, head)
    if kind == "npy":
        raise RsclvizError(f"{path}: a single .npy array, expected an .npz archive{hint}")
    if kind != "npz":
        raise _not_an_array_file(path, head, hint)
    size = path.stat().st_size
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, NotImplementedError) as e:
        raise RsclvizError(f"{path}: not a valid .npz (zip) archive, truncated or corrupt "
                           f"({one_line(e)}){hint}") from None
    out: dict[str, Any] = {}
    with zf:
        infos = zf.infolist()
        total = 0
        for info in infos:
            where = f"{path}: member {info.filename!r}"
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise RsclvizError(f"{where}: unsupported compression method {info.compress_type}{hint}")
            if info.header_offset + info.compress_size > size:
                raise RsclvizError(f"{where}: truncated (the archive ends before the member does){hint}")
            bound = (info.compress_size if info.compress_type == zipfile.ZIP_STORED
                     else MAX_DEFLATE_RATIO * info.compress_size + 1024)
            if info.file_size > bound:
                raise RsclvizError(f"{where}: corrupt (declares {_size(info.file_size)} from "
                                   f"{_size(info.compress_size)} of stored data){hint}")
            try:
                with zf.open(info) as f:
                    shape, dtype, nbytes = _npy_header(f, where)
                    _check_declared(where, shape, dtype, nbytes, info.file_size - f.tell())
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as e:
                raise RsclvizError(f"{where}: damaged ({one_line(e)}){hint}") from None
            total += nbytes
        limit = array_bytes_limit()
        if total > limit:
            raise RsclvizError(f"{path}: its members declare {_size(total)} of array data, more "
                               f"than the limit of {_size(limit)} per file (this machine's memory, "
                               f"or RSCLVIZ_MAX_ARRAY_BYTES){hint}")
        for info in infos:
            where = f"{path}: member {info.filename!r}"
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            try:
                with zf.open(info) as f:
                    arr = np.lib.format.read_array(f, allow_pickle=False)
                    if f.read(1):
                        raise ValueError("trailing bytes after the array data")
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError,
                    NotImplementedError) as e:
                raise RsclvizError(f"{where}: damaged ({one_line(e)}){hint}") from None
            out[key] = arr
    return out


def _open_head(path: Path, hint: str) -> bytes:
    if not path.exists():
        raise RsclvizError(f"{path}: no such file{hint}")
    if not path.is_file():
        raise RsclvizError(f"{path}: not a regular file{hint}")
    try:
        with open(path, "rb") as f:
            return f.read(16)
    except OSError as e:
        raise RsclvizError(f"{path}: cannot read ({e.strerror or one_line(e)}){hint}") from None


def one_line(e: BaseException | str) -> str:
    """An exception's message (or a text) on one line: whitespace runs, newlines included, become
    one space (third-party messages, e.g. pyarrow's, span several lines)."""
    return " ".join(str(e).split())


def parse_json_object(text: str, where: str) -> dict:
    """JSON text that must hold an object; any problem is one RsclvizError starting with `where`."""
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise RsclvizError(f"{where}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except RecursionError:
        raise RsclvizError(f"{where}: JSON nested too deeply") from None
    if not isinstance(obj, dict):
        raise RsclvizError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    return obj


def read_json(path: str | os.PathLike, expect: type | None = None) -> Any:
    """A JSON file (optionally of type `expect`); any problem is one RsclvizError naming it."""
    path = Path(path)
    if not path.is_file():
        raise RsclvizError(f"{path}: missing" if not path.exists() else f"{path}: not a regular file")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise RsclvizError(f"{path}: cannot read ({e.strerror or one_line(e)})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RsclvizError(f"{path}: invalid JSON ({one_line(e)})") from None
    except RecursionError:
        raise RsclvizError(f"{path}: invalid JSON (nested too deeply)") from None
    if expect is not None and not isinstance(obj, expect):
        raise RsclvizError(f"{path}: expected a JSON {'object' if expect is dict else expect.__name__}, "
                           f"got {type(obj).__name__}")
    return obj


def write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write a text file."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomically write `obj` as indented JSON (NaN written as null-safe strings is the caller's job)."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


@contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary directory next to `path`; on success it becomes `path`.

    The directory gets the usual permissions (mkdtemp's are 0700) and a `make_temp_dir` name
    (stale ones of killed writers go first). An existing `path` is moved aside and removed only
    once the new directory is in place; on any exception the temporary directory is removed and
    `path` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = make_temp_dir(path.parent, path.name)
    try:
        os.chmod(tmp, umask_mode(directory=True))
        yield tmp
        if not path.exists():
            os.replace(tmp, path)
        else:
            old = make_temp_dir(path.parent, path.name, suffix=".old")
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def update_hash(h: "hashlib._Hash", path: str | os.PathLike) -> None:
    """Feed a file's bytes to the running hash `h` (digests over several files)."""
    with open(path, "rb") as f:
        hashlib.file_digest(f, lambda: h)


# -- weights: safetensors only, never pickles ------------------------------------------------

PICKLE_SUFFIXES = (".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".bin", ".joblib")


def refuse_pickle(path: str | os.PathLike) -> None:
    """Raise RsclvizError for pickle-based files (or directories holding only such weights)."""
    p = Path(path)
    if p.suffix.lower() in PICKLE_SUFFIXES:
        raise RsclvizError(f"{p}: refusing to load a pickle-based file ({p.suffix}); rsclviz only "
                           "loads safetensors + JSON (convert it with safetensors.torch.save_file)")
    if p.is_dir():
        files = [q for q in p.iterdir() if q.is_file()]
        if any(q.suffix.lower() in PICKLE_SUFFIXES for q in files) and \
                not any(q.suffix == ".safetensors" for q in files):
            bad = next(q for q in files if q.suffix.lower() in PICKLE_SUFFIXES)
            raise RsclvizError(f"{bad}: refusing to load a pickle-based file ({bad.suffix}); "
                               "rsclviz only loads safetensors + JSON")


def save_tensors(tensors: dict, path: str | os.PathLike) -> None:
    """Write torch tensors to a safetensors file (copies: shared or strided storage is fine)."""
    # safetensors.torch imports torch: lazy, so that the bundle / report / dataset code that
    # uses this module starts without it
    from safetensors.torch import save_file

    save_file({k: v.detach().contiguous().clone() for k, v in tensors.items()}, os.fspath(path))


def load_tensors(path: str | os.PathLike) -> dict:
    """The tensors of a safetensors file; a pickle, a missing, corrupt (`check_safetensors`) or
    unreadable file raises RsclvizError."""
    from safetensors.torch import load_file  # lazy: see save_tensors

    path = Path(path)
    refuse_pickle(path)
    if not path.is_file():
        raise RsclvizError(f"{path}: missing")
    check_safetensors(path)
    try:
        return load_file(os.fspath(path))
    except Exception as e:  # noqa: BLE001 - safetensors raises several types for bad files
        raise RsclvizError(f"{path}: not a readable safetensors file ({one_line(e)})") from None


def check_safetensors(path: Path) -> None:
    """Refuse a .safetensors file whose header is not what the format allows, before the
    library reads it: an 8-byte little-endian header size within the file and at most
    MAX_SAFETENSORS_HEADER, a JSON object header, and every tensor's byte range inside the file
    and consistent with its dtype and shape. Raises RsclvizError naming the file."""
    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise RsclvizError(f"{path}: not a safetensors file ({size} bytes, shorter than its "
                                   "8-byte header size)")
            (n,) = struct.unpack("<Q", head)
            if n > MAX_SAFETENSORS_HEADER:
                raise RsclvizError(f"{path}: corrupt safetensors header: declares {n} header bytes, "
                                   f"more than the limit of {MAX_SAFETENSORS_HEADER}")
            if 8 + n > size:
                raise RsclvizError(f"{path}: truncated safetensors file: the header declares {n} "
                                   f"bytes but the file has {size - 8} after the size field")
            raw = f.read(n)
    except OSError as e:
        raise RsclvizError(f"{path}: cannot read ({e.strerror or one_line(e)})") from None
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise RsclvizError(f"{path}: corrupt safetensors header (not JSON: {one_line(e)})") from None
    if not isinstance(header, dict):
        raise RsclvizError(f"{path}: corrupt safetensors header (not a JSON object)")
    data = size - 8 - n
    for name, t in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (lo, hi) = t["dtype"], list(t["shape"]), t["data_offsets"]
            count = 1
            for d in shape:
                if isinstance(d, bool) or not isinstance(d, int) or d < 0:
                    raise ValueError
                count *= d
            lo, hi = int(lo), int(hi)
        except (TypeError, KeyError, ValueError):
            raise RsclvizError(f"{path}: corrupt safetensors header (tensor {name!r} has no valid "
                               "dtype, shape and data_offsets)") from None
        width = _ST_BYTES.get(dtype)
        if not 0 <= lo <= hi <= data or (width is not None and (hi - lo) != count * width):
            raise RsclvizError(f"{path}: truncated or corrupt: tensor {name!r} {dtype} {shape} "
                               f"declares bytes {lo}..{hi} of the {data} data bytes the file holds")


MAX_SAFETENSORS_HEADER = 100 << 20  # the safetensors library's own limit (100 MB)
_ST_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1,
             "U64": 8, "U32": 4, "U16": 2, "U8": 1, "BOOL": 1}
