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
    """A ProcessPoolExecutor of `workers` spawned processes with WORKER_ENV and exit_with_parent."""
    with worker_env(), ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                           initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        yield pool
