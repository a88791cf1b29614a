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
*worker* object built once by a factory (an environment, a loaded policy), and results handed back as they
finish. Each task is called with its process's worker as its first argument: no module state for a reader to
track. (A pool process keeps its worker in `_PROCESS_WORKER`, set once by `_start_worker` and read only by
`_run_task`, the two functions a pool process runs.)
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


# The worker object of this pool process (`TaskRunner`'s factory's result): set by `_start_worker` when the process
# starts, passed by `_run_task` to every task; None in a process that is no pool worker.
_PROCESS_WORKER: Any = None


def _start_worker(parent_pid: int, payload: bytes) -> None:
    global _PROCESS_WORKER
    exit_with_parent(parent_pid)
    factory, args = pickle.loads(payload)
    if factory is not None:
        _PROCESS_WORKER = factory(*args)


def _run_task(task: Callable, *args) -> Any:
    return task(_PROCESS_WORKER, *args)


class TaskRunner:
    """Runs a task function over argument tuples in this process (workers <= 1) or in a `worker_pool`.

        with TaskRunner(workers, EpisodeWorker, factory_args) as tasks:
            for result in tasks.run(EpisodeWorker.episode, [(seed,) for seed in seeds]):
                ...  # in completion order

    Each process that runs tasks first builds its worker, ``factory(*factory_args)`` (here: once, on entering;
    in a pool: once per process), which holds what every task reuses (an environment, a loaded policy); no
    factory: the worker is None. Every task is called as ``task(worker, *a)``. On leaving, a worker built here
    is closed (its ``close()``, if it has one); a pool worker's ends with its process.
    """

    def __init__(self, workers: int, factory: Callable | None = None, factory_args: tuple = ()) -> None:
        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an int >= 1; got {workers!r}")
        self.workers = workers
        self._factory, self._factory_args = factory, factory_args
        self._pool: ProcessPoolExecutor | None = None
        self._worker: Any = None  # this process's worker (workers == 1)

    def __enter__(self) -> "TaskRunner":
        if self.workers > 1:
            self._pool = worker_pool(self.workers, self._factory, self._factory_args)
        elif self._factory is not None:
            self._worker = self._factory(*self._factory_args)
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        worker, self._worker = self._worker, None
        if hasattr(worker, "close"):
            worker.close()

    def run(self, task: Callable, args: Iterable[tuple], more: Callable[[int], bool] | None = None
            ) -> Iterator[Any]:
        """``task(worker, *a)`` for each tuple ``a`` of `args`, results as they finish. ``more(in_flight)``, if
        given, is asked before each new task starts (with the number still running) and stops the run when
        False; `args` is read lazily, so it may be an endless generator when `more` ends the run (a recording
        that stops once enough episodes succeeded)."""
        args = iter(args)
        if self._pool is None:
            while more is None or more(0):
                a = next(args, None)
                if a is None:
                    return
                yield task(self._worker, *a)
            return
        pending: set = set()
        while True:
            while len(pending) < self.workers and (more is None or more(len(pending))):
                a = next(args, None)
                if a is None:
                    break
                pending.add(self._pool.submit(_run_task, task, *a))
            if not pending:
                return
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            failed = [future for future in finished if future.exception() is not None]
            for future in finished:  # the results that came back first: a failure beside them loses none
                if future not in failed:
                    yield future.result()
            if failed:
                failed[0].result()  # raises the task's exception
