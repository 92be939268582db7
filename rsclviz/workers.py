"""Worker process pools: spawned, one thread each, gone when their parent dies.

    with spawn_pool(2) as pool:
        results = list(pool.map(fn, jobs))   # fn and jobs must be picklable (top-level functions)

- Spawned, never forked: a forked child inherits MuJoCo GL contexts and torch's thread pools in
  states they do not survive (each worker makes its own renderer on first use).
- WORKER_ENV gives every worker one OpenMP / BLAS / llvmpipe thread: the workers are what share
  the cores. A variable the user has set wins. MUJOCO_GL=egl when there is no display.
- A worker whose parent was killed exits (it would otherwise wait for jobs forever, or go on
  training a model a resumed run trains again).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import Iterator

WORKER_ENV = {"LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "MKL_NUM_THREADS": "1"}


@contextmanager
def worker_env() -> Iterator[None]:
    """Set WORKER_ENV (and MUJOCO_GL) for the processes spawned inside the block."""
    env = dict(WORKER_ENV)
    if not os.environ.get("DISPLAY"):
        env["MUJOCO_GL"] = "egl"
    old = {k: os.environ.get(k) for k in env}
    for k, v in env.items():
        os.environ.setdefault(k, v)  # an explicit user setting wins
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def exit_with_parent(parent_pid: int) -> None:
    """In each worker: leave Ctrl-C to the parent, and exit when the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


@contextmanager
def spawn_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """A ProcessPoolExecutor of `workers` spawned processes with WORKER_ENV and exit_with_parent.
    Leaving the block normally waits for the jobs; leaving it by an exception (a job's error,
    Ctrl-C) cancels the queued jobs and stops the running ones at once instead of waiting for
    them (a training job can run for an hour; what it wrote resumes from its checkpoint)."""
    with worker_env():
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                   initializer=exit_with_parent, initargs=(os.getpid(),))
        try:
            yield pool
        except BaseException:
            stop_workers(pool)
            raise
        pool.shutdown(wait=True)


def stop_workers(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued jobs and terminate the pool's processes (ProcessPoolExecutor has a public
    terminate_workers() from Python 3.14 on; before it, only its private process table)."""
    if hasattr(pool, "terminate_workers"):
        pool.terminate_workers()
        return
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=10)
