"""Stages as Ray tasks, so one study spreads over the GPUs and machines of a Ray cluster.

The local runner's job graph and make-like planning stay the same; only the place where a stage runs changes.
Ray's scheduler puts each task where its resources are free: a training asks for one GPU when the cluster has
any (Ray sets CUDA_VISIBLE_DEVICES for it) and runs in a fresh worker process, so its GPU memory is freed
when it ends; recordings, searches and evaluations ask for CPUs only.

Every node must see the repository checkout and the study's --out / --work folders at the same paths (a
shared file system): stages read and write files there, and each task starts in the driver's directory.
"""

from __future__ import annotations

import os
from concurrent.futures import Future
from typing import Callable


def _execute_in(cwd: str, fn: Callable, stage: dict, threads: int, env: dict) -> dict:
    os.chdir(cwd)  # stage paths are relative to the driver's directory
    return fn(stage, threads, env)


class RayPool:
    """The ``submit`` / ``shutdown`` part of a concurrent.futures executor, backed by Ray tasks.

    address: a running cluster ("auto", "ray://host:10001") or None for a local one started here.
    """

    def __init__(self, address: str | None = None, env: dict[str, str] | None = None):
        try:
            import ray  # optional: causal-act[ray]
        except ImportError:
            raise RuntimeError("--backend ray needs Ray: pip install 'causal-act[ray]'") from None
        self._ray = ray
        self._owns_cluster = not ray.is_initialized()
        if self._owns_cluster:
            # OMP settings must reach the workers before they import torch.
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": dict(env or {})})
        self._task = ray.remote(_execute_in)
        self._fresh_task = ray.remote(max_calls=1)(_execute_in)  # a fresh worker: its GPU memory is freed after
        self._cwd = os.getcwd()

    def cluster_cpus(self) -> int:
        return int(self._ray.cluster_resources().get("CPU", 1))

    def cluster_gpus(self) -> int:
        return int(self._ray.cluster_resources().get("GPU", 0))

    def submit(self, fn: Callable, stage: dict, threads: int, env: dict) -> Future:
        """``fn(stage, threads, env)`` as a Ray task, with the stage's resources."""
        training = stage["kind"] == "train"
        task = self._fresh_task if training else self._task
        options = {"num_cpus": threads, "num_gpus": 1 if training and self.cluster_gpus() else 0}
        return task.options(**options).remote(self._cwd, fn, stage, threads, env).future()

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        if self._owns_cluster:
            self._ray.shutdown()
