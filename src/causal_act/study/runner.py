"""Run the needed stages of a study in dependency order, independent ones in parallel.

Each job runs in a spawned process (a GL context must not cross a fork) with ``cores // jobs`` torch threads;
with more than one job, OMP_WAIT_POLICY=PASSIVE (spinning OpenMP threads made a shared 2-core machine ~5x
slower), while one job alone keeps OpenMP's default (PASSIVE made a lone training 1.36x slower). With ``gpus``,
each training job gets one GPU of its own through CUDA_VISIBLE_DEVICES (in a fresh process, so CUDA sees only
that one). With ``pool="ray"`` the stages are Ray tasks instead (`ray_pool.py`): a cluster's scheduler places
them and gives each training a GPU. A failed stage is reported and skips its dependents; the tables are still
rebuilt, with its rows shown as missing. Every stage's result records its wall time.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from causal_act.policies.factory import policy_config
from causal_act.seeds import SEED_RANGES
from causal_act.study.config import StudyConfig
from causal_act.study.costs import format_duration
from causal_act.study.plan import STUDY_FILE, calibrate, format_plan, plan_stages, threads_per_stage
from causal_act.study.stage import REPORT_KINDS, WEIGHTS_KEY, Stage, dependents_of, needed_stages, stage_ready
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import git_commit, machine_info, package_versions
from causal_act.utils.workers import OMP_SHARED_ENV, worker_pool

POOLS = ("process", "thread", "inline", "ray")  # thread / inline run in this process (tests, fake stages)


def log_line(line: str) -> None:
    print(line, flush=True, file=sys.stdout)


@dataclass
class StudyRun:
    """What one invocation did."""

    ran: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)  # not rerun: their model was trained again to the same weights
    wall_seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.skipped


def execute_stage(stage: dict, threads: int, env: dict[str, str], progress: bool = False) -> dict:
    """Run one stage (in a worker process or here); returns its result with wall time. ``progress``: the
    stage's own progress bar (trainings, searches, the release's evaluation)."""
    os.environ.update(env)
    from causal_act.study.stages import EXECUTORS, WITH_PROGRESS  # in the stage's own process: it imports what it runs

    start = time.perf_counter()
    started = _now()
    run = EXECUTORS[stage["kind"]]
    if progress and stage["kind"] in WITH_PROGRESS:
        result = run(stage["params"], threads, progress=True)
    else:
        result = run(stage["params"], threads)
    return {"stage": stage["name"], "kind": stage["kind"], "params": stage["params"], "result": result,
            "wall_seconds": round(time.perf_counter() - start, 2), "started": started, "finished": _now(),
            "threads": threads, "env": env}


def run_study(cfg: StudyConfig, jobs: int = 1, pool: str = "process", gpus: tuple[str, ...] = (),
              threads: int | None = None, ray_address: str | None = None, log=log_line,
              progress: Callable[[int, int], None] | None = None) -> StudyRun:
    """Plan ``cfg``, record the study's provenance in OUT/study.json, and run what is needed.

    progress(settled, total): called whenever a stage is done, failed or skipped (e.g. to move a progress bar)."""
    stages = plan_stages(cfg)
    log(format_plan(stages, jobs=jobs, threads=threads))
    todo = needed_stages(calibrate(stages, threads or threads_per_stage(jobs))[0])  # for its ETAs
    started = _now()
    report = run_stages(todo, jobs=jobs, pool=pool, gpus=gpus, threads=threads, ray_address=ray_address, log=log,
                        progress=progress)
    write_study_json(cfg, {"started": started, "finished": _now(), "wall_seconds": report.wall_seconds,
                           "jobs": jobs, "gpus": list(gpus), "pool": pool, "stages_run": report.ran,
                           "failed": report.failed, "skipped": report.skipped})
    return report


def run_stages(todo: list[Stage], jobs: int = 1, pool: str = "process", gpus: tuple[str, ...] = (),
               threads: int | None = None, ray_address: str | None = None, log=log_line,
               progress: Callable[[int, int], None] | None = None) -> StudyRun:
    """Run ``todo`` (topologically ordered) respecting the dependencies among them.

    threads: CPU threads (and worker processes) per job; default cores // jobs (the cluster's with Ray).
    ray_address: the Ray cluster of ``pool="ray"`` (None starts a local one).
    progress(settled, total): called after each stage is done, failed or skipped."""
    if pool not in POOLS:
        raise ValueError(f"pool must be one of {POOLS}; got {pool!r}")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1; got {jobs}")
    if pool == "ray" and gpus:
        raise ValueError("with the ray pool, Ray assigns the GPUs: do not pass gpus")
    if jobs > 1:
        os.environ.update(OMP_SHARED_ENV)  # inherited by spawned workers, before they import torch
    if pool == "ray":
        from causal_act.study.ray_pool import RayPool  # ray is optional (causal-act[ray])

        executor = RayPool(ray_address, env=OMP_SHARED_ENV)  # a node runs several tasks at once
        threads = threads or max(1, executor.cluster_cpus() // jobs)
    else:
        executor = _executor(pool if jobs > 1 else "inline", jobs, bool(gpus))
        threads = threads or threads_per_stage(jobs)
    names = {s.name for s in todo}
    waiting = {s.name: s for s in todo}
    report = StudyRun()
    settled: set[str] = set()
    free_gpus = list(gpus)
    running: dict[Future, tuple[Stage, str | None, float]] = {}
    wall_start = time.perf_counter()

    # A training rerun because its checkpoint is gone (a fresh machine) may come out bit-for-bit the same (same
    # CPU kind, same data): then what measured the old model measures this one, and is kept, not rerun.
    old_weights = {s.name: s.recorded_weights() for s in todo if s.kind == "train" and s.is_done()}
    kept: set[str] = set()

    def ready(s: Stage) -> bool:
        return stage_ready(s, names, settled)

    def still_valid(s: Stage) -> bool:
        """Done, unchanged, its outputs there, and every dependency of this run a model trained to the same
        weights again (or a stage kept for that reason): its only reason to run is gone."""
        deps = [d for d in s.deps if d in names]
        return (bool(deps) and all(d in kept for d in deps) and s.kind not in REPORT_KINDS and s.is_done()
                and not s.is_changed() and s.outputs_ready())

    def settle(stage: Stage, record: dict | None, error: str | None) -> None:
        settled.add(stage.name)
        if error is not None:
            report.failed[stage.name] = error
            log(f"[{_clock()}] FAILED {stage.name}: {error.strip().splitlines()[-1]}")
            for dependent in dependents_of(stage.name, waiting.values()):
                waiting.pop(dependent.name, None)
                settled.add(dependent.name)
                report.skipped.append(dependent.name)
                log(f"[{_clock()}] skip {dependent.name} (needs {stage.name})")
            return
        write_stage_result(stage, record, jobs)
        report.ran.append(stage.name)
        if stage.kind == "train" and old_weights.get(stage.name) and \
                record["result"].get(WEIGHTS_KEY) == old_weights[stage.name]:
            kept.add(stage.name)
            log(f"[{_clock()}] {stage.name}: the same weights as its record (sha256 {old_weights[stage.name][:12]}):"
                f" what measured it stays")
        log(f"[{_clock()}] done {stage.name} in {format_duration(record['wall_seconds'])} "
            f"({len(settled)}/{len(names)})")

    def finish(stage: Stage, record: dict | None, error: str | None) -> None:
        settle(stage, record, error)
        if progress is not None:
            progress(len(settled), len(names))

    try:
        while waiting or running:
            for s in [s for s in waiting.values() if ready(s)]:
                if still_valid(s):
                    del waiting[s.name]
                    kept.add(s.name)
                    report.kept.append(s.name)
                    settled.add(s.name)
                    log(f"[{_clock()}] keep {s.name} (its model came out the same) ({len(settled)}/{len(names)})")
                    if progress is not None:
                        progress(len(settled), len(names))
                    continue
                if len(running) >= jobs:
                    break
                gpu = None
                if s.kind == "train" and gpus:
                    if not free_gpus:
                        continue
                    gpu = free_gpus.pop(0)
                env = {} if gpu is None else {"CUDA_VISIBLE_DEVICES": gpu}
                del waiting[s.name]
                log(f"[{_clock()}] start {s.name} (est. {format_duration(s.cost_s)}"
                    f"{'' if gpu is None else f', GPU {gpu}'})")
                if executor is None:  # one stage at a time: then look again, in the plan's order (RUN_ORDER: a
                    record, error = _call(s, threads, env)  # row's evaluations before the next row's training)
                    finish(s, record, error)
                    break
                running[executor.submit(execute_stage, s.to_dict(), threads, env)] = (s, gpu, time.perf_counter())
            if not running:
                if waiting and not any(ready(s) for s in waiting.values()):
                    raise RuntimeError(f"stages cannot start (missing dependencies?): {sorted(waiting)}")
                continue
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                stage, gpu, _ = running.pop(fut)
                if gpu is not None:
                    free_gpus.append(gpu)
                try:
                    finish(stage, fut.result(), None)
                except BaseException as exc:  # noqa: BLE001 - a failed stage must not stop the others
                    if isinstance(exc, KeyboardInterrupt):
                        raise
                    finish(stage, None, "".join(traceback.format_exception(exc)))
    finally:
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
    report.wall_seconds = round(time.perf_counter() - wall_start, 2)
    return report


def write_stage_result(stage: Stage, record: dict, jobs: int = 1) -> None:
    """OUT/stages/NAME.json, whose presence makes the stage done: `execute_stage`'s record with provenance."""
    write_json_atomic(stage.result, {**record, "jobs": jobs, "commit": git_commit(), "machine": machine_info()})


def write_study_json(cfg: StudyConfig, session: dict) -> dict:
    """OUT/study.json: the protocol (seeds of every purpose, preset, backbone) and one entry per session."""
    path = cfg.out / STUDY_FILE
    previous = _read_json(path).get("sessions", [])
    search_first, search_last = cfg.search_seeds()
    eval_seeds = cfg.eval_seeds()
    doc = {
        "preset": cfg.preset,
        "config": cfg.describe(),
        "seeds": {
            "train": list(cfg.train_seeds),
            "data": {"first": cfg.data_seeds()[0], "last": cfg.data_seeds()[1], "range": SEED_RANGES["data"]},
            "dev": {"range": SEED_RANGES["dev"], "used": "none in the study (choices are made before it)"},
            "search": {"first": search_first, "last": search_last, "range": SEED_RANGES["search"]},
            "eval": {"first": eval_seeds[0], "last": eval_seeds[-1], "range": SEED_RANGES["eval"]},
        },
        "backbone_init": _backbone_init(cfg),
        "commit": git_commit(),
        "machine": {**machine_info(), "gpus": _gpus()},
        "versions": package_versions(),
        "sessions": previous + [{**session, "commit": git_commit(), "machine": machine_info()}],
        "total_session_wall_seconds": round(sum(s["wall_seconds"] for s in previous) + session["wall_seconds"], 1),
    }
    write_json_atomic(path, doc)
    return doc


def _backbone_init(cfg: StudyConfig) -> str | None:
    from causal_act.policies.act.backbone import resolve_backbone  # torch: the planner does not load it

    return resolve_backbone(policy_config("act", cfg.preset, cfg.overrides)).backbone_init


def _gpus() -> list[str]:
    import torch  # the planner loads torch only to list the GPUs

    return [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]


def _executor(pool: str, jobs: int, fresh_process: bool):
    if pool == "inline":
        return None
    if pool == "thread":
        return ThreadPoolExecutor(jobs)
    # A fresh process per GPU job, so that CUDA_VISIBLE_DEVICES applies before CUDA starts.
    # Spawned; they end if this process dies.
    return worker_pool(jobs, max_tasks_per_child=1 if fresh_process else None)


def _call(stage: Stage, threads: int, env: dict) -> tuple[dict | None, str | None]:
    try:
        return execute_stage(stage.to_dict(), threads, env), None
    except Exception as exc:  # noqa: BLE001 - a failed stage must not stop the others
        return None, "".join(traceback.format_exception(exc))


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _clock() -> str:
    return datetime.now().strftime("%H:%M:%S")

