"""rsclviz.workers: spawned pools whose workers leave with their parent, one thread each."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from rsclviz.workers import WORKER_ENV, spawn_pool, worker_env


def _env_of_worker(name: str) -> str | None:
    return os.environ.get(name)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its new parent) counts as gone
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][:1] != "Z"
    except OSError:
        return False


def test_workers_get_one_thread_a_user_setting_wins_and_the_parent_env_is_restored(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    with spawn_pool(1) as pool:
        got = dict(zip(WORKER_ENV, pool.map(_env_of_worker, list(WORKER_ENV))))
    assert got["OMP_NUM_THREADS"] == "1" and got["MKL_NUM_THREADS"] == "3"
    assert "OMP_NUM_THREADS" not in os.environ and os.environ["MKL_NUM_THREADS"] == "3"
    with worker_env():
        assert os.environ["OMP_NUM_THREADS"] == "1"
    assert "OMP_NUM_THREADS" not in os.environ


def test_a_worker_exits_when_its_parent_is_killed(tmp_path):
    pid_file = tmp_path / "worker.pid"
    script = textwrap.dedent(f"""
        import os, time
        from rsclviz.workers import spawn_pool

        def job(path):
            open(path + ".tmp", "w").write(str(os.getpid()))
            os.replace(path + ".tmp", path)
            time.sleep(120)   # a long job: a training run, say

        if __name__ == "__main__":
            with spawn_pool(1) as pool:
                pool.submit(job, {str(pid_file)!r}).result()
    """)
    (tmp_path / "parent.py").write_text(script)
    parent = subprocess.Popen([sys.executable, str(tmp_path / "parent.py")], cwd=tmp_path)
    t0 = time.time()
    while not pid_file.exists() and time.time() - t0 < 120:
        time.sleep(0.1)
    worker = int(pid_file.read_text())
    assert _alive(worker)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    t0 = time.time()
    while _alive(worker) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert not _alive(worker), "the orphaned worker is still running"


def _sleep_and_report(path: str) -> None:
    with open(path + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(path + ".tmp", path)
    time.sleep(120)


def test_an_error_in_the_block_stops_the_running_jobs_instead_of_waiting_for_them(tmp_path):
    pid_file = tmp_path / "w.pid"
    t0 = time.time()
    try:
        with spawn_pool(1) as pool:
            pool.submit(_sleep_and_report, str(pid_file))
            while not pid_file.exists() and time.time() - t0 < 120:
                time.sleep(0.1)
            t0 = time.time()   # measured from the interrupt: a worker's start-up is not the point
            raise KeyboardInterrupt   # Ctrl-C while a long job runs
    except KeyboardInterrupt:
        pass
    assert time.time() - t0 < 30
    assert not _alive(int(pid_file.read_text()))
