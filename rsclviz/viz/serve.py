"""Serving a recording to web viewers, on loopback unless asked otherwise.

    server = start_server(grpc_port=9876, web_port=9090)   # bind="127.0.0.1" by default
    ...stream into server.uri (rerun+http://127.0.0.1:9876/proxy)...
    server.wait()                                          # until Ctrl-C / SIGTERM; then stops it

rerun-sdk's `serve_grpc` and `serve_web_viewer` take no bind address (0.24 .. 0.41: both listen on
0.0.0.0, so the gRPC proxy, which holds the whole recording, answers every interface). Its bundled
CLI does: `rerun --serve-web --bind ADDR --port G --web-viewer-port W` listens on ADDR for both
(measured on 0.24.1, 0.26.2, 0.41.0). So the server is that CLI process, owned by the handle
(`stop()`, context manager; SIGTERM to it on stop, at interpreter exit, and, on Linux, when this
process dies). The SDK streams the recording into it; the proxy replays it to each viewer.

Ports and the bind address are checked (`check_serve`) before any work; the server counts as up
only once its own process holds both listening sockets (Linux: /proc; elsewhere: both ports
answer), because a rerun whose gRPC port is taken keeps running with only its web viewer (0.24,
0.26). The process's output goes to an unnamed temporary file (read back for error messages;
nothing on disk outlives it, however this process ends).

The native viewer (`view --spawn`) is the same CLI (`start_viewer`): `RecordingStream.spawn`
starts `rerun --port N`, whose gRPC server listens on the CLI's default 0.0.0.0; started here
with `--bind 127.0.0.1`, detached, and left open once the recording is in (`release()`).
"""

from __future__ import annotations

import contextlib
import errno
import functools
import ipaddress
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from pathlib import Path

from rsclviz.errors import RsclvizError

LOOPBACK = "127.0.0.1"
WHAT_IS_SERVED = "the whole recording: embeddings, states, camera frames"
LOG_READ_LIMIT = 1 << 20  # what log_tail / _failure read of the rerun process's output


def check_serve(grpc_port: int, web_port: int, bind: str = LOOPBACK) -> str:
    """Check the ports (1-65535, distinct, free on `bind`) and `bind` (an IP address of this
    machine); return `bind` normalised (e.g. "::1"). One-line RsclvizError otherwise."""
    for name, port in (("grpc_port", grpc_port), ("web_port", web_port)):
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise RsclvizError(f"{name}: {port!r} is not a TCP port (1-65535)")
    if grpc_port == web_port:
        raise RsclvizError(f"grpc_port, web_port: both are {grpc_port}; they must differ")
    try:
        addr = ipaddress.ip_address(str(bind).strip("[]"))
    except ValueError:
        raise RsclvizError(f"bind: {bind!r} is not an IP address (e.g. 127.0.0.1, or 0.0.0.0 for "
                           "every interface)") from None
    host = str(addr)
    for name, port in (("grpc_port", grpc_port), ("web_port", web_port)):
        fam = socket.AF_INET6 if addr.version == 6 else socket.AF_INET
        with socket.socket(fam, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as rerun's listener does
            try:
                s.bind((host, port))
                s.listen(1)
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    raise RsclvizError(f"{name}: port {port} is in use on {host}") from None
                if e.errno == errno.EADDRNOTAVAIL:
                    raise RsclvizError(f"bind: {host} is not an address of this machine") from None
                raise RsclvizError(f"{name}: cannot listen on {_hostport(host, port)} "
                                   f"({e.strerror})") from None
    return host


def is_loopback(bind: str) -> bool:
    return ipaddress.ip_address(bind).is_loopback


def exposure_warning(bind: str, grpc_port: int, web_port: int) -> str | None:
    """The one-line warning for a non-loopback `bind` (None on loopback)."""
    if is_loopback(bind):
        return None
    where = "every interface" if ipaddress.ip_address(bind).is_unspecified else bind
    return (f"serving on {where}: any machine that can reach this one can open the web viewer "
            f"(port {web_port}) and read the gRPC server (port {grpc_port}: {WHAT_IS_SERVED})")


def tunnel_hint(bind: str, grpc_port: int, web_port: int) -> str | None:
    """The SSH tunnel line that makes a loopback server open from another machine."""
    if not is_loopback(bind):
        return None
    h = f"[{bind}]" if ":" in bind else bind
    try:
        import getpass

        user = getpass.getuser() + "@"
    except Exception:  # no user name (e.g. a uid without a passwd entry)
        user = ""
    return (f"ssh -N -L {web_port}:{h}:{web_port} -L {grpc_port}:{h}:{grpc_port} "
            f"{user}{socket.gethostname()}")


def _hostport(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def rerun_cli_path() -> str:
    """The `rerun` binary bundled with rerun-sdk (`rerun_cli/rerun`), or $RERUN_CLI_PATH (as the
    `rerun` console script honours it)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli
    except ImportError:
        raise RsclvizError("serving needs the rerun CLI bundled with rerun-sdk (module rerun_cli), "
                           "which is missing: pip install -U rerun-sdk") from None
    exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
    if not exe.is_file():
        raise RsclvizError(f"serving needs the rerun CLI, not found at {exe}: "
                           "pip install --force-reinstall rerun-sdk")
    return str(exe)


@functools.lru_cache(maxsize=1)
def _prctl():
    """libc's prctl, resolved in the parent (None where there is none): the child between fork
    and exec of a multithreaded parent may only call it, not import or dlopen anything."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        fn = ctypes.CDLL(None, use_errno=True).prctl
        fn.argtypes, fn.restype = [ctypes.c_int, ctypes.c_ulong], ctypes.c_int
        return fn
    except (OSError, AttributeError):
        return None


PR_SET_PDEATHSIG = 1
_SIGTERM = int(signal.SIGTERM)


def _die_with_parent(parent: int, prctl) -> None:  # runs in the child between fork and exec
    if prctl is not None:
        prctl(PR_SET_PDEATHSIG, _SIGTERM)
    if os.getppid() != parent:  # the parent died before prctl
        os._exit(1)


def _socket_inodes(pid: int) -> set[str]:
    out = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return out
    for fd in fds:
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            out.add(link[8:-1])
    return out


def _proc_ip(hexaddr: str) -> str:
    b = bytes.fromhex(hexaddr)  # /proc/net/tcp*: 32-bit words in host (little-endian) order
    b = b"".join(b[i:i + 4][::-1] for i in range(0, len(b), 4))
    return socket.inet_ntop(socket.AF_INET if len(b) == 4 else socket.AF_INET6, b)


def listening_addresses(pid: int, ports: tuple[int, ...]) -> dict[int, set[str]] | None:
    """{port: addresses} of the TCP sockets in LISTEN state that process `pid` holds on `ports`
    (Linux /proc; None where there is no /proc/net/tcp)."""
    if not os.path.exists("/proc/net/tcp"):
        return None
    inodes = _socket_inodes(pid)
    out: dict[int, set[str]] = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            c = line.split()
            if len(c) < 10 or c[3] != "0A" or c[9] not in inodes:  # 0A = LISTEN
                continue
            host, port = c[1].rsplit(":", 1)
            if int(port, 16) in ports:
                out.setdefault(int(port, 16), set()).add(_proc_ip(host))
    return out


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class RerunServer:
    """A running `rerun --serve-web` process: `uri` (gRPC proxy, for this machine's SDK),
    `url_host` (how a browser names this machine), `stop()`, `wait()`; a context manager.

    On Linux the process also gets SIGTERM when the thread that started it ends (PDEATHSIG):
    start it from a thread that outlives its use (the main thread, as the CLI does)."""

    def __init__(self, proc: subprocess.Popen, log, bind: str, grpc_port: int,
                 web_port: int | None) -> None:
        self.proc, self.bind, self.grpc_port, self.web_port = proc, bind, grpc_port, web_port
        self._log = log  # an unnamed temporary file (nothing on disk to leak)
        addr = ipaddress.ip_address(bind)
        local = ("::1" if addr.version == 6 else LOOPBACK) if addr.is_unspecified else bind
        self.uri = f"rerun+http://{_hostport(local, grpc_port)}/proxy"
        self.url_host = socket.gethostname() if addr.is_unspecified else local
        self.url: str | None = None  # the web viewer URL, once a recording is in (serve_recording)
        self._finalizer = weakref.finalize(self, _shutdown, proc, log)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    @property
    def ports(self) -> tuple[int, ...]:
        return (self.grpc_port,) if self.web_port is None else (self.grpc_port, self.web_port)

    def _log_text(self, limit: int = LOG_READ_LIMIT, tail: bool = False) -> str:
        """The first (or, with `tail`, the last) `limit` bytes the rerun process wrote, ANSI
        colours stripped; '' once the log is closed."""
        try:
            data = _read_log(self._log, limit, tail)
        except (OSError, ValueError):  # ValueError: closed
            return ""
        return _ANSI.sub("", data.decode("utf-8", errors="replace"))

    def log_tail(self) -> str:
        """The last line the rerun process wrote (ANSI colours stripped), or ''."""
        lines = [x for x in self._log_text(tail=True).splitlines() if x.strip()]
        return lines[-1].strip() if lines else ""

    def _failure(self) -> str | None:
        for line in self._log_text().splitlines():
            if " ERROR " in line or line.startswith("Error"):
                return line.strip()
        return None

    def stop(self) -> None:
        """Stop the server (SIGTERM, then SIGKILL after 10 s) and close its log. Idempotent."""
        self._finalizer()

    def check_alive(self, what: str = "the rerun server") -> None:
        """RsclvizError (with its log's error line) if the process exited or logged an error."""
        if not self.running:
            tail = self._failure() or self.log_tail()
            raise RsclvizError(f"{what} exited at start (status {self.proc.returncode})"
                               + (f": {tail}" if tail else ""))
        failed = self._failure()
        if failed:
            raise RsclvizError(f"{what} failed to start: {failed}")

    def release(self) -> None:
        """Leave the process running on its own (a native viewer the user closes): it is no
        longer stopped with this handle or at interpreter exit; its log is closed here."""
        if self._finalizer.detach() is not None:
            self._log.close()

    def wait(self) -> None:
        """Block until Ctrl-C or SIGTERM (then stop the server) or until the server exits by
        itself (RsclvizError with its last log line)."""
        try:
            with sigterm_as_interrupt():
                self.proc.wait()
        except KeyboardInterrupt:
            pass
        finally:
            rc, tail = self.proc.poll(), self.log_tail()
            self.stop()
        if rc is not None:
            raise RsclvizError(f"the rerun server exited with status {rc}" + (f": {tail}" if tail else ""))

    def __enter__(self) -> "RerunServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _interrupt(signum, frame):
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Inside, SIGTERM raises KeyboardInterrupt (in the main thread; elsewhere signals cannot be
    handled and this does nothing), so a terminated server command stops its server and exits
    normally; the previous handler is restored on leaving."""
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _shutdown(proc: subprocess.Popen, log) -> None:
    try:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    finally:
        log.close()


def _read_log(log, limit: int, tail: bool) -> bytes:
    """Bytes of the child's log file without moving the file offset it shares with the child
    (os.pread; elsewhere seek and read, then back to the end where the child appends)."""
    size = os.fstat(log.fileno()).st_size
    start = max(size - limit, 0) if tail else 0
    n = min(limit, size - start)
    if hasattr(os, "pread"):
        return os.pread(log.fileno(), n, start)
    log.seek(start)
    try:
        return log.read(n)
    finally:
        log.seek(0, os.SEEK_END)


def _popen_rerun(args: list[str], die_with_parent: bool) -> tuple[subprocess.Popen, object]:
    """Start the bundled rerun CLI with `args`, its output in an unnamed temporary file (gone
    with the last descriptor: nothing is left on disk whatever ends this process), in its own
    session (a terminal's Ctrl-C reaches only us). `die_with_parent` (Linux): SIGTERM to it when
    the thread that started it ends."""
    exe = rerun_cli_path()
    log = tempfile.TemporaryFile()
    kwargs: dict = dict(stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    if sys.platform == "win32":
        kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
    else:
        kwargs["start_new_session"] = True
        if die_with_parent and sys.platform.startswith("linux"):
            kwargs["preexec_fn"] = functools.partial(_die_with_parent, os.getpid(), _prctl())
    try:
        return subprocess.Popen([exe, *args], **kwargs), log
    except OSError as e:
        log.close()
        raise RsclvizError(f"cannot start the rerun CLI {exe} ({e.strerror})") from None


def start_server(grpc_port: int = 9876, web_port: int = 9090, bind: str = LOOPBACK,
                 server_memory_limit: str = "1GiB", timeout: float = 60.0) -> RerunServer:
    """Start `rerun --serve-web` on `bind` (both ports) and return its handle once it listens.
    `server_memory_limit`: what the proxy buffers for late viewers (then it drops the oldest
    temporal data; static data is kept)."""
    bind = check_serve(grpc_port, web_port, bind)
    proc, log = _popen_rerun(["--serve-web", "--bind", bind, "--port", str(grpc_port),
                              "--web-viewer-port", str(web_port), "--server-memory-limit",
                              server_memory_limit], die_with_parent=True)
    server = RerunServer(proc, log, bind, grpc_port, web_port)
    try:
        _wait_listening(server, timeout)
    except BaseException:
        server.stop()
        raise
    return server


def check_port(port: int, bind: str = LOOPBACK) -> None:
    """`port` is a TCP port free on `bind` (one-line RsclvizError naming `port` otherwise)."""
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise RsclvizError(f"port: {port!r} is not a TCP port (1-65535)")
    fam = socket.AF_INET6 if ipaddress.ip_address(bind).version == 6 else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind, port))
            s.listen(1)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise RsclvizError(f"port: {port} is in use on {bind} (another Rerun viewer?); "
                                   "close it or pick another port") from None
            raise RsclvizError(f"port: cannot listen on {_hostport(bind, port)} ({e.strerror})") from None


def viewer_command(port: int, bind: str = LOOPBACK, memory_limit: str = "75%",
                   server_memory_limit: str = "1GiB") -> list[str]:
    """The rerun CLI arguments of a native viewer whose gRPC server listens on `bind`:`port`
    only (the CLI's default bind is 0.0.0.0, which `RecordingStream.spawn` keeps), told that
    a recording streams in at once (as `spawn` tells it)."""
    return ["--bind", bind, "--port", str(port), "--memory-limit", memory_limit,
            "--server-memory-limit", server_memory_limit, "--expect-data-soon"]


def start_viewer(port: int = 9876, bind: str = LOOPBACK, timeout: float = 60.0,
                 grace: float = 0.5) -> RerunServer:
    """Start the native Rerun viewer (`viewer_command`) and return its handle once its gRPC
    server listens on `bind` and it has not failed within `grace` seconds (no usable display:
    it listens, then exits). The viewer is detached: `release()` the handle once the recording
    is in, and it stays open after this process ends; `stop()` closes it."""
    check_port(port, bind)
    proc, log = _popen_rerun(viewer_command(port, bind), die_with_parent=False)
    viewer = RerunServer(proc, log, bind, port, None)
    try:
        _wait_listening(viewer, timeout, what="the Rerun viewer")
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            viewer.check_alive("the Rerun viewer")
            time.sleep(0.05)
    except BaseException:
        viewer.stop()
        raise
    return viewer


def _wait_listening(server: RerunServer, timeout: float, what: str = "the rerun server") -> None:
    ports = server.ports
    deadline = time.monotonic() + timeout
    while True:
        server.check_alive(what)
        held = listening_addresses(server.pid, ports)
        if held is None:  # no /proc: every port answering will do
            probe = server.uri.split("//")[1].rsplit(":", 1)[0].strip("[]")
            if all(_answers(probe, p) for p in ports):
                return
        elif all(server.bind in held.get(p, ()) for p in ports):
            return
        if time.monotonic() > deadline:
            tail = server.log_tail()
            raise RsclvizError(f"{what} did not listen on {server.bind} port"
                               f"{'s' if len(ports) > 1 else ''} {' and '.join(map(str, ports))} "
                               f"within {timeout:.0f} s" + (f" (last log line: {tail})" if tail else ""))
        time.sleep(0.05)


def _answers(host: str, port: int) -> bool:
    try:
        socket.create_connection((host, port), timeout=0.5).close()
        return True
    except OSError:
        return False
