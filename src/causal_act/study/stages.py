"""What each kind of stage does: thin calls of the project's own recorder, trainer, search and evaluation.

Each executor takes the stage's parameters and a CPU thread budget and returns its small result (the runner
adds wall time and provenance and writes it to OUT/stages/); those that have one show their own progress bar
with ``progress=True`` (`causal-act robust`, which also gives a budget of 0: what the machine gives, chosen by
the trainer and `allowed_workers`). Big outputs go under WORK; the small ones a
table or a later session needs (graphs, evaluation summaries, the OOD log) go under OUT.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from causal_act.evaluation.evaluate import evaluate_graphs, supersede_evaluation_of_another_checkpoint
from causal_act.evaluation.graphs import resolve_graphs
from causal_act.policies.causal_act.graph import pack_graph
from causal_act.policies.causal_act.graph_io import BEST_GRAPH_FILE, load_graph, save_graph
from causal_act.policies.checkpoint import MODEL_FILE
from causal_act.policies.factory import policy_config
from causal_act.policies.loaded import LoadedPolicy, load_policy
from causal_act.search.run import CONFIG_FILE as SEARCH_CONFIG_FILE
from causal_act.search.run import FIT_FILE, SUMMARY_FILE, VIEW_FILE, run_search
from causal_act.study.stage import WEIGHTS_KEY, run_trained_config, with_new_field_defaults
from causal_act.study.suite_report import write_suite
from causal_act.study.tables import write_tables
from causal_act.training import trainer  # the module: a test replaces trainer.train
from causal_act.training.resume import ResumeMismatch
from causal_act.utils.cpu_share import allowed_workers
from causal_act.utils.io import atomic_path, file_sha256, recover_dir, supersede, write_json_atomic

RATES = ("touched", "lifted", "transferred")


def run_record(p: dict, threads: int) -> dict:
    from causal_act.data.record import RecordConfig, record_dataset  # MuJoCo: only a recording stage loads it

    summary = record_dataset(RecordConfig(
        scene=p["scene"], episodes=p["episodes"], out=Path(p["data"]), seed_start=p["seed_start"],
        image_size=tuple(p["image_size"]), render_size=tuple(p["render_size"]), quality=p["quality"],
        workers=max(1, threads)), progress=False)
    if summary.episodes < p["episodes"]:
        raise RuntimeError(f"{p['data']}: only {summary.episodes} of {p['episodes']} episodes recorded")
    return asdict(summary)


def run_train(p: dict, threads: int, progress: bool = False) -> dict:
    run = Path(p["run"])
    overrides, planned = dict(p["overrides"]), p.get("policy_config")
    if p.get("anchor_graph"):  # known only now: the g* its search found
        overrides["graph_anchor"] = pack_graph(load_graph(p["anchor_graph"])[0])
        planned = planned and {**planned, "graph_anchor": overrides["graph_anchor"]}
    if planned is not None and _trained_other_config(run, p["policy"], planned):
        supersede(run)  # the preset (or the anchor) changed: train anew, keep the old run beside
    recover_dir(run / "last")  # a kill while RUN/last was being replaced: the previous set comes back
    resume = (run / "last" / "config.json").exists()  # a killed (or finished) run continues from RUN/last
    cfg = trainer.TrainConfig(data=Path(p["data"]), out=run, policy=p["policy"], preset=p["preset"], seed=p["seed"],
                              overrides=overrides, steps=p["steps"], precision=p.get("precision", "auto"),
                              threads=threads or None, resume=resume, init_from=p.get("init_from"))
    try:
        summary = trainer.train(cfg, progress=progress)
    except ResumeMismatch:  # RUN trained on other data (the study's --episodes changed): train anew, keep it beside
        supersede(run)
        resume = False
        summary = trainer.train(replace(cfg, resume=False), progress=progress)
    # What the dependents read, by content: a model trained again on a fresh machine that comes out the same
    # (same CPU kind, same data) keeps what measured it (the runner compares this with the old record's).
    weights = file_sha256(run / "best" / MODEL_FILE)
    return {**summary, "resumed": resume, "run": str(run), WEIGHTS_KEY: weights}


def run_search_stage(p: dict, threads: int, progress: bool = False) -> dict:
    _set_threads(threads)
    policy = load_policy(p["run"])
    _supersede_search_of_another_model(Path(p["search_dir"]), policy)
    summary = run_search(policy, iterations=p["iterations"], seed_start=p["seed_start"], out_dir=p["search_dir"],
                         ood_log=p["ood_log"], why="study graph search (training scene)", progress=progress,
                         workers=threads or allowed_workers(), **p.get("search_options", {}))
    graph = Path(p["graph"])  # the committed copy under OUT/graphs, which evaluations read
    _copy_graph(Path(summary["best_graph"]), graph)
    # The pictures, committed too: what g* looks like, and (searches that have them) the fit and the policy's view.
    for picture in ("heatmap", "fit", "view") if p.get("search_options") else ("heatmap",):
        if picture in summary["files"]:
            with atomic_path(graph.with_name(f"{graph.stem}_{picture}.png")) as tmp:
                shutil.copyfile(summary["files"][picture], tmp)
    keep = ("ckpt_sha256", "graph_granularity", "graph_shape", "settings", "diagnostics", "returns",
            "search_episodes")
    return {k: summary[k] for k in keep} | {"graph": p["graph"]}


def run_eval(p: dict, threads: int) -> dict:
    """One table cell source: the rates of one model in one scene (for random:N, pooled over the N graphs)."""
    _set_threads(threads)
    run = Path(p["run"])
    if p.get("graph_file"):  # the committed copy of the searched graph: evals rerun without the search
        _copy_graph(Path(p["graph_file"]), run / BEST_GRAPH_FILE)
    policy = load_policy(run)  # read once for the graphs and every evaluation
    graphs = resolve_graphs(p["graph_spec"], policy) if p["graph_spec"] else [(None, None)]
    first, last = p["seeds"]
    out = Path(p["eval_dir"])
    supersede_evaluation_of_another_checkpoint(out, policy.identity)
    summaries, _ = evaluate_graphs(policy, p["scene"], range(first, last + 1), out, graphs, workers=max(1, threads),
                                   videos=0, ood_log=p["ood_log"], why=p["why"], progress=False)
    first_summary = summaries[0]
    record = {
        "method": p["method"], "train_seed": p["train_seed"], "split": p["split"], "scene": p["scene"],
        "graph": p["graph_spec"], "graphs": len(graphs), "episodes": first_summary["n"],
        "seeds": {k: first_summary["seeds"][k] for k in ("first", "last", "count")},
        **{k: _pooled([s[k] for s in summaries]) for k in RATES},
        "per_graph": [{"name": n, **{k: s[k]["rate"] for k in RATES}} for (n, _), s in zip(graphs, summaries)]
        if len(graphs) > 1 else None,
        "ckpt_sha256": first_summary["ckpt_sha256"], "backbone_init": first_summary["backbone_init"],
        "train_step": first_summary["train_step"], "query": first_summary["query"],
        "image_pipeline": first_summary["image_pipeline"],
        "eval_wall_seconds": round(sum(s["eval_wall_seconds"] for s in summaries), 2),
        "commit": first_summary["commit"], "machine": first_summary["machine"],
        "versions": first_summary["versions"],
    }
    write_json_atomic(p["file"], record)
    return {"file": p["file"], **{k: record[k]["rate"] for k in RATES}}


def run_graph_stage(p: dict, threads: int) -> dict:
    """A model's fixed graph (`ModelSpec.anchor`), in the policy's compact shape, with its sidecar:
    ``random:<density>:<i>``: round(density x cells) cells drawn uniformly, from a generator of (training seed, i,
    density), density ``gstar`` the seed's g* kept fraction (same cell count); ``demo``: the cells where the
    training demonstrations' frames change (`demonstration_cells`)."""
    config = policy_config(p["policy"], p["preset"], p["overrides"])
    shape = tuple(config.graph_shape())
    anchor = p["anchor"]
    if anchor == "demo":
        from causal_act.data.static_objects import demonstration_cells
        from causal_act.data.training_set import load_demonstrations, split_episodes

        demos = load_demonstrations(p["data"], in_memory=False)
        graph = demonstration_cells(demos, split_episodes(len(demos))[0], shape).astype(np.uint8)
        source = f"the cells where the training demonstrations' frames change ({p['data']})"
    else:
        _, density, index = anchor.split(":")
        fraction = float(load_graph(p["graph_file"])[0].mean()) if density == "gstar" else float(density)
        kept = int(round(fraction * int(np.prod(shape))))
        code = 0 if density == "gstar" else int(round(float(density) * 1000))
        rng = np.random.default_rng([44, p["train_seed"], int(index), code])
        graph = np.zeros(int(np.prod(shape)), np.uint8)
        graph[rng.choice(graph.size, size=kept, replace=False)] = 1
        graph = graph.reshape(shape)
        source = f"random graph {index}: {kept} cells drawn uniformly ({density} density)"
    save_graph(p["graph"], graph, meta={"granularity": config.graph_granularity, "source": source,
                                        "anchor": anchor})
    return {"graph": p["graph"], "kept": int(graph.sum()), "cells": int(graph.size)}


def run_tables_stage(p: dict, threads: int) -> dict:
    return write_tables(Path(p["out"]), p["rows"], preset=p["preset"])


def run_suite_stage(p: dict, threads: int) -> dict:
    return write_suite(Path(p["out"]), p["cells"])


def run_release_stage(p: dict, threads: int, progress: bool = False) -> dict:
    """A trained model as a normal checkpoint folder (`causal-act robust`'s OUT/policy): RUN/best's files, its
    graph as graph_best.npy with its sidecar (a searched g* with the search's summary and pictures); evaluated
    under it on development seeds of the training scene (never a test scene; the evaluation resumes), with its
    model card (README.md, named after the folder OUT/policy is in) and rates.json (`evaluation.model_card`)."""
    from causal_act.evaluation.model_card import README_FILE, model_card, write_rates

    _set_threads(threads or 1)
    run, dest = Path(p["run"]), Path(p["out"])
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("config.json", MODEL_FILE):
        _copy_file(run / "best" / name, dest / name)
    _copy_graph(Path(p["graph_file"]), dest / BEST_GRAPH_FILE)
    for name in (SUMMARY_FILE, FIT_FILE, VIEW_FILE) if p.get("search_dir") else ():  # a searched graph's
        if (Path(p["search_dir"]) / name).is_file():
            _copy_file(Path(p["search_dir"]) / name, dest / name)
    policy = load_policy(dest)
    supersede_evaluation_of_another_checkpoint(Path(p["eval_dir"]), policy.identity)
    first, last = p["seeds"]
    summaries, _ = evaluate_graphs(policy, p["scene"], range(first, last + 1), p["eval_dir"],
                                   resolve_graphs("best", policy), workers=threads or allowed_workers(), videos=0,
                                   ood_log=p["ood_log"], why="model card (development seeds)", progress=progress)
    results = [(p["label"], summaries[0])]
    write_rates(dest, results)  # first: the card's file table lists it
    card = model_card(dest.resolve().parent.name, run, dest, results, graph=True, notes=p.get("notes", ()),
                      location=str(dest))
    with atomic_path(dest / README_FILE) as tmp:
        tmp.write_text(card)
    return {"policy": str(dest), **{k: summaries[0][k]["rate"] for k in RATES}, "episodes": summaries[0]["n"]}


EXECUTORS: dict[str, Callable[..., dict]] = {  # (params, threads[, progress=...]) -> result
    "record": run_record, "train": run_train, "search": run_search_stage, "eval": run_eval,
    "tables": run_tables_stage, "graph": run_graph_stage, "suite": run_suite_stage, "release": run_release_stage,
}
WITH_PROGRESS = frozenset({"train", "search", "release"})  # the kinds that take progress=True (a bar of their own)


def _trained_other_config(run: Path, policy: str, policy_config: dict) -> bool:
    """Whether RUN trained another config than `policy_config` (fields it predates count at their defaults)."""
    trained = run_trained_config(run)
    if trained is None:
        return False
    old = with_new_field_defaults({"policy_config": trained["policy_config"]},
                                  {"policy": policy, "policy_config": policy_config})
    return old["policy_config"] != policy_config


def _supersede_search_of_another_model(search_dir: Path, policy: LoadedPolicy) -> None:
    """A search folder left by a model since retrained (another checkpoint) is moved aside."""
    try:
        searched = json.loads((search_dir / SEARCH_CONFIG_FILE).read_text())["ckpt_sha256"]
    except (OSError, ValueError, KeyError):
        return
    if searched != policy.weights_sha:
        supersede(search_dir)


def _pooled(rates: list[dict]) -> dict:
    """Successes and episodes summed over graphs; the rate is then the mean over graphs (equal episodes)."""
    k, n = sum(r["successes"] for r in rates), sum(r["n"] for r in rates)
    return {"rate": k / n, "successes": k, "n": n}


def _copy_graph(src: Path, dst: Path) -> None:
    """A saved graph with its .json sidecar (skipped when already identical)."""
    for a, b in ((src, dst), (src.with_suffix(".json"), dst.with_suffix(".json"))):
        if not a.exists():
            if a.suffix == ".npy":
                raise FileNotFoundError(f"searched graph {a} does not exist")
            continue
        if b.exists() and b.read_bytes() == a.read_bytes():
            continue
        with atomic_path(b) as tmp:
            shutil.copyfile(a, tmp)


def _copy_file(src: Path, dst: Path) -> None:
    """A file copied atomically (skipped when already identical)."""
    if dst.exists() and dst.read_bytes() == src.read_bytes():
        return
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _set_threads(threads: int) -> None:
    torch.set_num_threads(max(1, threads))
