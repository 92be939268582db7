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
0.26).
"""

from __future__ import annotations

import errno
import ipaddress
import os
import re
import shutil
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


def _die_with_parent(parent: int) -> None:  # runs in the child between fork and exec
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass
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

    def __init__(self, proc: subprocess.Popen, tmpdir: str, log, bind: str, grpc_port: int,
                 web_port: int) -> None:
        self.proc, self.bind, self.grpc_port, self.web_port = proc, bind, grpc_port, web_port
        self._log_path = Path(tmpdir) / "rerun.log"
        addr = ipaddress.ip_address(bind)
        local = ("::1" if addr.version == 6 else LOOPBACK) if addr.is_unspecified else bind
        self.uri = f"rerun+http://{_hostport(local, grpc_port)}/proxy"
        self.url_host = socket.gethostname() if addr.is_unspecified else local
        self.url: str | None = None  # the web viewer URL, once a recording is in (serve_recording)
        self._finalizer = weakref.finalize(self, _shutdown, proc, tmpdir, log)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self) -> str:
        """The last line the rerun process wrote (ANSI colours stripped), or ''."""
        try:
            lines = [x for x in _ANSI.sub("", self._log_path.read_text(errors="replace")).splitlines()
                     if x.strip()]
        except OSError:
            return ""
        return lines[-1].strip() if lines else ""

    def _failure(self) -> str | None:
        try:
            text = _ANSI.sub("", self._log_path.read_text(errors="replace"))
        except OSError:
            return None
        for line in text.splitlines():
            if " ERROR " in line or line.startswith("Error"):
                return line.strip()
        return None

    def stop(self) -> None:
        """Stop the server (SIGTERM, then SIGKILL after 10 s) and remove its private temp dir.
        Idempotent."""
        self._finalizer()

    def wait(self) -> None:
        """Block until Ctrl-C or SIGTERM (then stop the server) or until the server exits by
        itself (RsclvizError with its last log line)."""
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGTERM, _interrupt)
        try:
            self.proc.wait()
        except KeyboardInterrupt:
            pass
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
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


def _shutdown(proc: subprocess.Popen, tmpdir: str, log) -> None:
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
        shutil.rmtree(tmpdir, ignore_errors=True)


def start_server(grpc_port: int = 9876, web_port: int = 9090, bind: str = LOOPBACK,
                 server_memory_limit: str = "1GiB", timeout: float = 60.0) -> RerunServer:
    """Start `rerun --serve-web` on `bind` (both ports) and return its handle once it listens.
    `server_memory_limit`: what the proxy buffers for late viewers (then it drops the oldest
    temporal data; static data is kept)."""
    bind = check_serve(grpc_port, web_port, bind)
    exe = rerun_cli_path()
    tmpdir = tempfile.mkdtemp(prefix="rsclviz-serve-")  # private (0700): the server's log
    log = open(Path(tmpdir) / "rerun.log", "wb")
    cmd = [exe, "--serve-web", "--bind", bind, "--port", str(grpc_port),
           "--web-viewer-port", str(web_port), "--server-memory-limit", server_memory_limit]
    kwargs: dict = dict(stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    if sys.platform == "win32":
        kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
    else:
        # own session: a terminal's Ctrl-C reaches only us, and we stop the server
        kwargs["start_new_session"] = True
        if sys.platform.startswith("linux"):
            parent = os.getpid()
            kwargs["preexec_fn"] = lambda: _die_with_parent(parent)
    try:
        proc = subprocess.Popen(cmd, **kwargs)
    except OSError as e:
        log.close()
        shutil.rmtree(tmpdir, ignore_errors=True)
        raise RsclvizError(f"cannot start the rerun CLI {exe} ({e.strerror})") from None
    server = RerunServer(proc, tmpdir, log, bind, grpc_port, web_port)
    try:
        _wait_listening(server, timeout)
    except BaseException:
        server.stop()
        raise
    return server


def _wait_listening(server: RerunServer, timeout: float) -> None:
    ports = (server.grpc_port, server.web_port)
    deadline = time.monotonic() + timeout
    while True:
        if not server.running:
            raise RsclvizError(f"the rerun server exited at start (status {server.proc.returncode})"
                               + (f": {server.log_tail()}" if server.log_tail() else ""))
        failed = server._failure()
        if failed:
            raise RsclvizError(f"the rerun server failed to start: {failed}")
        held = listening_addresses(server.pid, ports)
        if held is None:  # no /proc: both ports answering will do
            probe = server.uri.split("//")[1].rsplit(":", 1)[0].strip("[]")
            if all(_answers(probe, p) for p in ports):
                return
        elif all(server.bind in held.get(p, ()) for p in ports):
            return
        if time.monotonic() > deadline:
            raise RsclvizError(f"the rerun server did not listen on {server.bind} ports "
                               f"{server.grpc_port} and {server.web_port} within {timeout:.0f} s"
                               + (f" (last log line: {server.log_tail()})" if server.log_tail() else ""))
        time.sleep(0.05)


def _answers(host: str, port: int) -> bool:
    try:
        socket.create_connection((host, port), timeout=0.5).close()
        return True
    except OSError:
        return False
