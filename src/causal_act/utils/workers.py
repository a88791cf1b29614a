"""Pools of spawned worker processes that end when their parent does.

A ``ProcessPoolExecutor`` worker blocked on its task queue outlives a parent killed with SIGKILL (and keeps the
resource tracker alive through the pipe it inherited). Every pool of the project (evaluation, recording, search,
study stages) is made by `worker_pool`, whose workers first call `exit_with_parent`:

- on Linux, ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the worker as soon as the parent dies;
- everywhere, a daemon thread polls ``os.getppid()`` and exits the worker once it differs from the parent's pid
  (the worker has been re-parented), within `WATCHDOG_SECONDS`.

The initializer and its arguments travel pickled as bytes and are unpickled only after the signal is armed: their
imports (MuJoCo, torch) take seconds, during which a parent's death would otherwise go unnoticed.

The kernel's signal is sent when the *thread* that spawned the worker ends, so a pool must be used from the
thread that created its workers (``ProcessPoolExecutor`` spawns them in ``submit``): true of every pool here.
Spawned, never forked: a GL context must not cross a fork.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Callable

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
WATCHDOG_SECONDS = 0.5


def worker_pool(max_workers: int, initializer: Callable | None = None, initargs: tuple = (),
                **kwargs) -> ProcessPoolExecutor:
    """A spawn-context ProcessPoolExecutor whose workers end with this process (then run ``initializer``)."""
    payload = pickle.dumps((initializer, initargs))  # unpickled in the worker once it is bound to this process
    return ProcessPoolExecutor(max_workers, mp_context=mp.get_context("spawn"), initializer=_start_worker,
                               initargs=(os.getpid(), payload), **kwargs)


def exit_with_parent(parent_pid: int) -> None:
    """End this process (os._exit) when the process ``parent_pid``, its parent, is gone."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):  # no libc prctl (e.g. a static interpreter): the watchdog remains
            pass
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(target=_watch, args=(parent_pid,), name="parent-watchdog", daemon=True).start()


def _watch(parent_pid: int) -> None:
    while True:
        time.sleep(WATCHDOG_SECONDS)
        if os.getppid() != parent_pid:
            os._exit(1)


def _start_worker(parent_pid: int, payload: bytes) -> None:
    exit_with_parent(parent_pid)
    initializer, initargs = pickle.loads(payload)
    if initializer is not None:
        initializer(*initargs)
