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

`TaskRunner` is the one loop every rollout job (an evaluation, a graph search, a recording) runs its episodes
with: the same task function over argument tuples, here (one worker) or in such a pool, with a per-process
state built once by an initializer, and results handed back as they finish.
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
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Iterator

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
# For processes that share the cores (the study's parallel jobs, their timing): OpenMP threads that spin while
# waiting made a shared 2-core machine ~5x slower; one job alone keeps OpenMP's default (PASSIVE made it 1.36x slower).
OMP_SHARED_ENV = {"OMP_WAIT_POLICY": "PASSIVE"}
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


class TaskRunner:
    """Runs a task function over argument tuples in this process (workers <= 1) or in a `worker_pool`.

        with TaskRunner(workers, init_worker, initargs, close=close_worker) as tasks:
            for result in tasks.run(worker_episode, [(seed,) for seed in seeds]):
                ...  # in completion order

    Each process that runs tasks first runs ``initializer(*initargs)`` (here: once, on entering; in a pool:
    once per worker), which builds what every task reuses (an environment, a loaded policy) in a module-level
    state. ``close`` (here only) releases that state on leaving: a worker's ends with its process.
    """

    def __init__(self, workers: int, initializer: Callable | None = None, initargs: tuple = (),
                 close: Callable[[], None] | None = None) -> None:
        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an int >= 1; got {workers!r}")
        self.workers = workers
        self._initializer, self._initargs, self._close = initializer, initargs, close
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> "TaskRunner":
        if self.workers > 1:
            self._pool = worker_pool(self.workers, self._initializer, self._initargs)
        elif self._initializer is not None:
            self._initializer(*self._initargs)
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        elif self._close is not None:
            self._close()

    def run(self, task: Callable, args: Iterable[tuple], more: Callable[[int], bool] | None = None
            ) -> Iterator[Any]:
        """``task(*a)`` for each tuple ``a`` of `args`, results as they finish. ``more(in_flight)``, if given, is
        asked before each new task starts (with the number still running) and stops the run when False; `args`
        is read lazily, so it may be an endless generator when `more` ends the run (a recording that stops
        once enough episodes succeeded)."""
        args = iter(args)
        if self._pool is None:
            while more is None or more(0):
                a = next(args, None)
                if a is None:
                    return
                yield task(*a)
            return
        pending: set = set()
        while True:
            while len(pending) < self.workers and (more is None or more(len(pending))):
                a = next(args, None)
                if a is None:
                    break
                pending.add(self._pool.submit(task, *a))
            if not pending:
                return
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            failed = [future for future in finished if future.exception() is not None]
            for future in finished:  # the results that came back first: a failure beside them loses none
                if future not in failed:
                    yield future.result()
            if failed:
                failed[0].result()  # raises the task's exception
