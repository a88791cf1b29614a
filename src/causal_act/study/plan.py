"""The study's job graph: every stage the paper's two tables need, and which of them must run now.

A stage is *done* when its small result JSON exists under OUT/stages/ (committed with the results) and was
made with the parameters the stage has now. A training's parameters include the fully resolved policy
config and schedule, so changing a preset makes its trainings *changed*, and with them every stage downstream
(searches, evaluations): they rerun, and the superseded run folders are moved aside, never deleted. Planning
is make-like and goes backwards from the tables: a stage is needed when a needed stage depends on it and it is
not done, or is done but its outputs are gone (a fresh clone has OUT but not the datasets and checkpoints
under WORK). So a finished evaluation never retrains its model, and a missing one retrains only what it reads;
a model trained again is a new model (bit-exact only on the same kind of CPU), so everything that measured the
old one (its search, its evaluations) reruns with it.
"""

from __future__ import annotations

import json
import os
import statistics
from dataclasses import replace
from pathlib import Path

from causal_act.policies.factory import canonical_policy, policy_config
from causal_act.seeds import OOD_SCENE
from causal_act.sim.scene import scene_tag
from causal_act.sim.suite import SHIFT_NAMES, scene_name
from causal_act.study.config import DEFAULT_EPISODES, DEFAULT_EVAL_EPISODES, StudyConfig, study_precision
from causal_act.study.costs import (
    EPISODE_SECONDS,
    GRAPH_SECONDS,
    POLICY_STEP_FACTOR,
    RECORD_SECONDS_PER_EPISODE,
    TABLES_SECONDS,
    TRAIN_SECONDS_PER_STEP,
    format_duration,
)
from causal_act.study.methods import (
    ALL_METHODS,
    MODELS,
    RUN_ORDER,
    MethodSpec,
    ModelSpec,
    method_by_name,
    search_model,
)
from causal_act.study.stage import STAGES_DIR, TO_RUN, Stage, plan_status, stage_ready, trained_config
from causal_act.utils.provenance import machine_info
from causal_act.utils.workers import OMP_SHARED_ENV

GRAPHS_DIR = "graphs"
EVALS_DIR = "evals"
OOD_LOG_FILE = "ood_log.jsonl"
STUDY_FILE = "study.json"


def build_plan(preset: str, train_seeds, out, work, episodes: int = DEFAULT_EPISODES,
               eval_episodes: int = DEFAULT_EVAL_EPISODES, **options) -> list[Stage]:
    """Every stage the tables need for the selected methods, in dependency order (options: StudyConfig's)."""
    return plan_stages(StudyConfig(preset=preset, train_seeds=tuple(train_seeds), out=out, work=work,
                                   episodes=episodes, eval_episodes=eval_episodes, **options))


def model_name(model: str, seed: int) -> str:
    return f"{model}_s{seed}"


def method_seeds(method: MethodSpec, train_seeds) -> list[int]:
    """The study's training seeds a row is evaluated on (an extra row may ask for fewer)."""
    return [s for s in train_seeds if method.seeds is None or s in method.seeds]


def eval_file(out: Path, method: MethodSpec, seed: int, split: str) -> Path:
    return out / EVALS_DIR / f"{method.alias}_s{seed}_{split}.json"


def plan_stages(cfg: StudyConfig) -> list[Stage]:
    """The full job graph of ``cfg`` (records, trainings, searches, evaluations, tables)."""
    out, work, preset = cfg.out, cfg.work, cfg.preset
    methods = sorted((method_by_name(m) for m in cfg.methods), key=lambda m: RUN_ORDER.index(m.alias))
    pipeline = cfg.image_pipeline()
    episode_s = EPISODE_SECONDS[preset]
    stages: dict[str, Stage] = {}

    def add(name: str, kind: str, params: dict, deps=(), cost=0.0, outputs=()) -> str:
        if name not in stages:
            stages[name] = Stage(name, kind, params, tuple(deps), round(float(cost), 1), tuple(str(p) for p in outputs),
                                 str(out / STAGES_DIR / f"{name}.json"))
        return name

    def record(scene: str) -> str:
        data = work / "data" / scene_tag(scene)
        return add(f"record-{scene_tag(scene)}", "record",
                   {"scene": scene, "episodes": cfg.episodes, "data": str(data), "seed_start": cfg.data_seeds()[0],
                    **pipeline},
                   cost=RECORD_SECONDS_PER_EPISODE * cfg.episodes, outputs=[data])

    def train(model: ModelSpec, seed: int) -> str:
        if model.run_of is not None:  # another model's run, searched with this spec's options
            return train(MODELS[model.run_of], seed)
        name = model_name(model.key, seed)
        run = work / "runs" / name
        steps = cfg.train_steps()
        overrides = {**cfg.overrides, **dict(model.overrides)}
        params = {"model": name, "policy": model.policy, "preset": preset, "seed": seed, "steps": cfg.steps,
                  "precision": study_precision(preset),
                  "data": str(work / "data" / scene_tag(model.scene)), "run": str(run),
                  "overrides": overrides, **trained_config(model.policy, preset, overrides)}
        deps = [record(model.scene)]
        if model.init_from is not None:  # fine-tuned from another model of the same seed (`train --init-from`)
            source = MODELS[model.init_from]
            deps.append(train(source, seed))
            steps = max(1, round(steps * model.steps_fraction))
            params.update(steps=steps, init_from=str(work / "runs" / model_name(source.key, seed) / "best"))
        if model.anchor is not None:  # trained on a fixed graph of its own (a random one, the demonstrations')
            deps.append(fixed_graph(model, seed))
            params["anchor_graph"] = str(anchor_file(model, seed))
        elif model.anchor_from is not None:  # its training graphs keep that model's searched g*
            deps.append(search(MODELS[model.anchor_from], seed))
            params["anchor_graph"] = str(out / GRAPHS_DIR / f"{model_name(model.anchor_from, seed)}.npy")
        return add(f"train-{name}", "train", params, deps=deps, cost=builtin_step_seconds(params) * steps,
                   outputs=[run / "best" / "config.json", run / "summary.json"])

    def anchor_file(model: ModelSpec, seed: int) -> Path:
        return out / GRAPHS_DIR / f"{model_name(model.key, seed)}_anchor.npy"

    def fixed_graph(model: ModelSpec, seed: int) -> str:
        """The stage that makes a model's fixed graph (`ModelSpec.anchor`) from its seed, g* or demonstrations."""
        name = model_name(model.key, seed)
        params = {"model": name, "anchor": model.anchor, "train_seed": seed, "policy": model.policy,
                  "preset": preset, "overrides": {**cfg.overrides, **dict(model.overrides)},
                  "data": str(work / "data" / scene_tag(model.scene)), "graph": str(anchor_file(model, seed))}
        deps = [record(model.scene)]
        if model.anchor.startswith("random:gstar"):  # as many cells as the seed's g* keeps
            deps.append(search(MODELS[model.anchor_from], seed))
            params["graph_file"] = str(out / GRAPHS_DIR / f"{model_name(model.anchor_from, seed)}.npy")
        return add(f"graph-{name}", "graph", params, deps=deps, cost=GRAPH_SECONDS, outputs=[anchor_file(model, seed)])

    def search(model: ModelSpec, seed: int) -> str:
        name = model_name(model.key, seed)
        graph = out / GRAPHS_DIR / f"{name}.npy"
        options = dict(model.search)
        scale = options.pop("iterations_scale", 1)
        iterations = options.pop("iterations", cfg.search_iterations * scale)  # a fixed budget, or the study's
        params = {"model": name, "run": str(work / "runs" / model_name(model.run_of or model.key, seed)),
                  "iterations": iterations,
                  "seed_start": cfg.search_seeds()[0], "search_dir": str(work / "search" / name),
                  "graph": str(graph), "ood_log": str(out / OOD_LOG_FILE)}
        if options:  # only then: the paper's searches keep their parameters (and so their results)
            params["search_options"] = options
        episodes = iterations * options.get("graphs_per_iteration", 1)
        return add(f"search-{name}", "search", params, deps=[train(model, seed)], cost=episode_s * episodes,
                   outputs=[graph])

    rows, suite_rows = [], []
    suite = [(f"shift-{shift}", scene_name("final", shift)) for shift in SHIFT_NAMES] if cfg.suite else []
    for method in methods:
        model = MODELS[method.model]
        for seed in method_seeds(method, cfg.train_seeds):
            splits = (("id", model.scene), ("ood", OOD_SCENE)) if method.with_id else (("ood", OOD_SCENE),)
            for split, scene in (*splits, *suite):
                episodes = cfg.eval_episodes if split in ("id", "ood") else cfg.suite_episodes
                deps = [train(model, seed)]
                params = {"method": method.name, "train_seed": seed, "split": split, "scene": scene,
                          "run": str(work / "runs" / model_name(model.key, seed)), "graph_spec": method.graph,
                          "seeds": [cfg.eval_seeds()[0], cfg.eval_seeds()[episodes - 1]],
                          "eval_dir": str(work / "evals" / f"{method.alias}_s{seed}_{split}"),
                          "file": str(eval_file(out, method, seed, split)), "ood_log": str(out / OOD_LOG_FILE),
                          "why": f"study {preset}: final {split.upper()} row {method.name!r}, train seed {seed}"}
                graphs = 1
                if method.graph == "best" and model.anchor is not None:  # the fixed graph it was adapted to
                    deps.append(fixed_graph(model, seed))
                    params["graph_file"] = str(anchor_file(model, seed))
                elif method.graph == "best":  # its own g*, or, adapted to another model's, that one
                    searched = MODELS[search_model(model.key)]
                    deps.append(search(searched, seed))
                    params["graph_file"] = str(out / GRAPHS_DIR / f"{model_name(searched.key, seed)}.npy")
                elif method.graph == "random":
                    params["graph_spec"] = f"random:{cfg.random_graphs}"
                    graphs = cfg.random_graphs
                name = add(f"eval-{method.alias}_s{seed}-{split}", "eval", params, deps=deps,
                           cost=episode_s * episodes * graphs, outputs=[params["file"]])
                (rows if split in ("id", "ood") else suite_rows).append(name)
    all_rows = [{"method": m.name, "train_seed": s, "split": split, "file": str(eval_file(out, m, s, split))}
                for m in ALL_METHODS for s in method_seeds(m, cfg.train_seeds)
                for split in (("id", "ood") if m.with_id else ("ood",))]
    add("tables", "tables", {"out": str(out), "rows": all_rows, "preset": preset,
                             "train_seeds": list(cfg.train_seeds)},
        deps=rows, cost=TABLES_SECONDS, outputs=[out / "table1.md", out / "table2.md"])
    if cfg.suite:  # suite.json: every suite row on the ID scene, clean and each final shift
        cells = [{k: stages[n].params[k] for k in ("method", "train_seed", "split", "scene", "file")}
                 for n in rows + suite_rows if stages[n].params["method"] in {m.name for m in methods}]
        add("suite", "suite", {"out": str(out), "cells": cells, "preset": preset,
                               "train_seeds": list(cfg.train_seeds)},
            deps=rows + suite_rows, cost=TABLES_SECONDS, outputs=[out / "suite.json", out / "suite.md"])
    return _topological(list(stages.values()))


def _topological(stages: list[Stage]) -> list[Stage]:
    by_name = {s.name: s for s in stages}
    order: list[Stage] = []
    seen: set[str] = set()

    def visit(s: Stage) -> None:
        if s.name in seen:
            return
        seen.add(s.name)
        for d in s.deps:
            visit(by_name[d])
        order.append(s)

    for s in stages:
        visit(s)
    return order


def _cost_key(stage: Stage) -> tuple:
    return (stage.kind, stage.params.get("policy"))  # a training's cost depends on its policy


def calibrate(stages: list[Stage], threads: int, cpu: str | None = None,
              skip_kinds: tuple[str, ...] = ()) -> tuple[list[Stage], int]:
    """The stages with their estimated costs scaled by what the study's finished stages of the same kind (and
    policy) took on this CPU at this many threads a job: the median of measured over estimated cost. Returns
    the stages and how many measurements were used (0: the built-in costs stand). A resumed training's record
    times only its last piece, so it is left out. Stages of ``skip_kinds`` keep their costs (already timed
    here: `measure_training_costs`)."""
    cpu = cpu or machine_info()["cpu"]
    ratios: dict[tuple, list[float]] = {}
    for s in stages:
        if not s.is_done() or s.cost_s <= 0 or s.kind in skip_kinds:
            continue
        try:
            record = json.loads(Path(s.result).read_text())
        except (OSError, ValueError):
            continue
        same_host = (record.get("machine") or {}).get("cpu") == cpu and record.get("threads") == threads
        if same_host and not (record.get("result") or {}).get("resumed") and record.get("wall_seconds"):
            ratios.setdefault(_cost_key(s), []).append(record["wall_seconds"] / s.cost_s)
    factor = {key: statistics.median(r) for key, r in ratios.items()}
    scaled = [replace(s, cost_s=round(s.cost_s * factor.get(_cost_key(s), 1.0), 1)) for s in stages]
    return scaled, sum(map(len, ratios.values()))


def builtin_step_seconds(params: dict) -> float:
    """A training stage's step cost from the preset's record (`costs`), before anything is measured."""
    return TRAIN_SECONDS_PER_STEP[params["preset"]] * POLICY_STEP_FACTOR.get(canonical_policy(params["policy"]), 1.0)


# A training's wall time over its steps' as the step probe times them: the trainer's validation every 500 steps,
# checkpoints every 250, data and logging (runs of the cpu preset, 2-core AMD EPYC: 3,399 s for 12,000 steps of
# 0.251 s, bench/results/train_speed_cpu_act_epyc.json; docs/journal/benchmarks.md).
TRAIN_WALL_OVER_STEPS = 1.13


def measure_training_costs(stages: list[Stage], jobs: int, threads: int, steps: int = 4,
                           log=print, only: set[str] | None = None) -> list[Stage]:
    """The stages with every training still to run costed by this machine's own step time: each distinct
    trained configuration's step is timed (`training.speed.step_seconds_side_by_side`: ``jobs`` processes of
    ``threads`` threads at once, as the runner would share the cores, with its OpenMP setting), times the
    stage's steps and `TRAIN_WALL_OVER_STEPS`. Finished stages and other kinds keep their costs. ``only``: the
    stages to cost (default: those the plan must run, `plan_status`)."""
    from causal_act.training.speed import step_seconds_side_by_side
    from causal_act.training.trainer import resolve_precision

    if only is None:
        status = plan_status(stages)
        only = {s.name for s in stages if status[s.name] in TO_RUN}
    todo = [s for s in stages if s.kind == "train" and s.name in only]
    configs: dict[str, tuple] = {}  # key: the resolved policy config (and precision), as JSON
    for s in todo:
        p = s.params
        bf16 = resolve_precision(p.get("precision", "fp32"))[0] == "bf16"
        configs.setdefault(_config_key(p, bf16),
                           (p["policy"], policy_config(p["policy"], p["preset"], p.get("overrides") or {}), bf16))
    if not configs:
        return stages
    log(f"timing {len(configs)} training configuration(s) on this machine: {jobs} process(es) of {threads} "
        f"thread(s) at once, {steps} steps each ...")
    seconds = dict(zip(configs, step_seconds_side_by_side(list(configs.values()), jobs, threads, steps,
                                                          env=OMP_SHARED_ENV if jobs > 1 else None)))
    for key, (policy, cfg, bf16) in configs.items():
        m = seconds[key]
        log(f"  {policy} ({_describe(cfg)}{', bf16' if bf16 else ''}): {m['seconds']:.3f} s a step on {m['device']}"
            f"{', channels_last' if m['channels_last'] else ''}")
    costed = {}
    for s in todo:
        step_s = seconds[_config_key(s.params, resolve_precision(s.params.get("precision", "fp32"))[0] == "bf16")]
        n_steps = s.cost_s / builtin_step_seconds(s.params)  # plan_stages's cost is that times the steps
        costed[s.name] = round(step_s["seconds"] * n_steps * TRAIN_WALL_OVER_STEPS, 1)
    return [replace(s, cost_s=costed.get(s.name, s.cost_s)) for s in stages]


def _config_key(params: dict, bf16: bool) -> str:
    return json.dumps([params["policy"], params.get("policy_config"), bf16], sort_keys=True)


def _describe(cfg) -> str:
    graph = getattr(cfg, "graph_site", None)
    extra = f", graph {graph} {cfg.graph_granularity} {cfg.graph_encoding}" if graph is not None else ""
    return f"{cfg.image_size[0]}x{cfg.image_size[1]}{extra}"


def simulated_wall_seconds(stages: list[Stage], jobs: int) -> float:
    """How long the stages still to run take at ``jobs`` side by side, by the runner's own rule (`run_stages`:
    in plan order, a stage starts when a job is free and its inputs are done) on their estimated costs."""
    status = plan_status(stages)
    waiting = [s for s in stages if status[s.name] in TO_RUN]
    names = {s.name for s in waiting}
    settled: set[str] = set()
    running: list[tuple[float, str]] = []  # (end time, name)
    now = 0.0
    while waiting or running:
        for s in [s for s in waiting if stage_ready(s, names, settled)]:
            if len(running) >= jobs:
                break
            waiting.remove(s)
            running.append((now + s.cost_s, s.name))
        if not running:  # nothing can start: the runner raises; a plan from plan_stages never gets here
            break
        running.sort()
        now, name = running.pop(0)
        settled.add(name)
    return now


def threads_per_stage(jobs: int) -> int:
    """A local stage's CPU threads when ``jobs`` stages share this machine's cores."""
    return max(1, (os.cpu_count() or 1) // jobs)


def format_plan(stages: list[Stage], jobs: int = 1, threads: int | None = None, timed: bool = False) -> str:
    """The --dry-run table: every stage, its status and estimated cost, the total still to run and, at several
    jobs, the elapsed time by the runner's rule (`simulated_wall_seconds`). The costs are calibrated on the
    finished stages measured on this CPU at the same threads a job (`calibrate`); with ``timed``, the trainings
    were costed by `measure_training_costs` and keep their costs."""
    threads = threads or threads_per_stage(jobs)
    stages, measured = calibrate(stages, threads, skip_kinds=("train",) if timed else ())
    status = plan_status(stages)
    width = max(len(s.name) for s in stages)
    lines = [f"{'stage':<{width}}  {'est. cost':>10}  status"]
    todo = 0.0
    for s in stages:
        st = status[s.name]
        if st in TO_RUN:
            todo += s.cost_s
        lines.append(f"{s.name:<{width}}  {format_duration(s.cost_s):>10}  {st}")
    n = sum(1 for s in stages if status[s.name] in TO_RUN)
    basis = (f"scaled by {measured} stages measured on this CPU at {threads} thread(s) a job" if measured
             else "estimated from the benchmarks of the 2-core CPU machine")
    if timed:
        basis = f"trainings timed on this machine now; other stages {basis}"
    side_by_side = (f"; {jobs} jobs side by side: about {format_duration(simulated_wall_seconds(stages, jobs))} "
                    f"elapsed" if jobs > 1 else "")
    lines.append(f"{n} of {len(stages)} stages to run, about {format_duration(todo)} of stage time at {threads} "
                 f"thread(s) a stage ({basis}){side_by_side}")
    return "\n".join(lines)
