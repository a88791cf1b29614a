"""Evaluate a loaded policy in the simulator: success rates with intervals, resumable, in parallel.

    policy = load_policy("runs/act")
    summary = evaluate(policy, scene="clean", seeds=range(300_000, 300_050), out_dir="runs/act/eval/clean")

What it guarantees:
- The environment makes images exactly as the checkpoint's training data did (its image pipeline); a
  different pipeline asked for by the user is an error naming both.
- No evaluation seed is one the checkpoint was trained on (unless allowed), and seeds outside the final-eval
  range are flagged.
- out_dir/episodes.jsonl gets one line per finished episode; a rerun skips the seeds already there for the same
  settings (checkpoint file, scene, graph, query mode, image pipeline), so a killed evaluation resumes (the
  episodes are the `RolloutRunner`'s, `causal_act.evaluation.runner`).
- out_dir/summary.json (written atomically) has the rates of touched / lifted / transferred with 95% Wilson
  intervals and everything needed to know what was measured (checkpoint, scene, seeds, versions, machine).
  A folder that holds the evaluation of another checkpoint, or of other settings, is refused.
- `evaluate_graphs` evaluates under each graph of a --graph spec (`causal_act.evaluation.graphs.resolve_graphs`):
  one subfolder per graph when there are several, and for ``random:N`` their `combine_summaries` beside them
  (mean and range of each rate).
- Every evaluation in the `clean` scene, the out-of-distribution test scene, is logged with a reason to an
  OOD log, so that how often the test scene was looked at is on record.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from causal_act.evaluation.ledger import (
    DEFAULT_OOD_LOG,
    SUMMARY_FILE,
    check_out_dir,
    evaluation_of_another_checkpoint,
    held_out_scene,
    log_ood,
)
from causal_act.evaluation.runner import RolloutRunner, note
from causal_act.evaluation.stats import rate_with_interval
from causal_act.policies.causal_act.graph_io import as_graph_array, describe_graph
from causal_act.policies.loaded import LoadedPolicy
from causal_act.seeds import SEED_RANGES, purpose_of
from causal_act.utils.io import supersede, write_json_atomic
from causal_act.utils.provenance import provenance

RANDOM_SUMMARY_FILE = "random_summary.json"  # beside the per-graph folders of random:N


# ----------------------------------------------------------------------------------------------------------
# The seeds, checked before any episode runs; a folder of another checkpoint's evaluation, moved aside.
# ----------------------------------------------------------------------------------------------------------
def check_seeds(seeds: list[int], extra: dict, allow_seed_overlap: bool) -> None:
    """Refuse seeds the checkpoint's demonstrations used; flag seeds outside the final-eval range."""
    if len(set(seeds)) != len(seeds):
        raise ValueError("the evaluation seeds contain duplicates")
    train_seeds = (extra.get("dataset") or {}).get("seeds")
    if train_seeds is None:
        note("warning: the checkpoint does not list its training seeds (extra['dataset']['seeds']); "
             "train/eval seed overlap not checked")
    else:
        overlap = sorted(set(seeds) & {int(s) for s in train_seeds})
        if overlap and not allow_seed_overlap:
            raise ValueError(
                f"{len(overlap)} evaluation seed(s) were used by the checkpoint's training data "
                f"(e.g. {overlap[:5]}); use the eval range {SEED_RANGES['eval'][0]}..{SEED_RANGES['eval'][1] - 1} "
                "or pass allow_seed_overlap / --allow-seed-overlap"
            )
        if overlap:
            note(f"warning: {len(overlap)} evaluation seed(s) are training seeds (allowed by the caller)")
    outside = {}
    for s in seeds:
        if purpose_of(s) != "eval":
            outside[purpose_of(s)] = outside.get(purpose_of(s), 0) + 1
    if outside:
        lo, hi = SEED_RANGES["eval"]
        note(f"warning: {sum(outside.values())} seed(s) lie outside the final-eval range {lo}..{hi - 1} "
             f"(by purpose: {outside}); fine for development, not for reported results")


def supersede_evaluation_of_another_checkpoint(eval_dir: str | Path, identity: tuple[str, str]) -> Path | None:
    """An evaluation folder (or one of its random:N subfolders) of another checkpoint than the one of `identity`
    (`LoadedPolicy.identity`, or `checkpoint_identity` of a checkpoint not loaded here) is moved aside
    (`utils.io.supersede`): one since retrained, or a shipped model since replaced. Its new name, or None."""
    eval_dir = Path(eval_dir)
    folders = [eval_dir, *(d for d in eval_dir.iterdir() if d.is_dir())] if eval_dir.is_dir() else []
    if any(evaluation_of_another_checkpoint(folder, *identity) for folder in folders):
        return supersede(eval_dir)
    return None


# ----------------------------------------------------------------------------------------------------------
# The evaluation.
# ----------------------------------------------------------------------------------------------------------
def evaluate(
    policy: LoadedPolicy,
    scene,
    seeds,
    out_dir: str | Path,
    workers: int = 1,
    query_every: int | None = None,
    temporal_ensemble: bool = False,
    videos: int = 3,
    graph=None,
    graph_name: str | None = None,
    image_pipeline=None,
    allow_seed_overlap: bool = False,
    ood_log: str | Path | None = DEFAULT_OOD_LOG,
    why: str = "unspecified",
    progress: bool = True,
) -> dict:
    """Run (or resume) an evaluation and return its summary (also written to out_dir/summary.json).

    Args:
        policy: the `LoadedPolicy` (`causal_act.policies.loaded.load_policy`).
        scene: a scene name (clean, distractors, randomized:K), a JSON file or a Scene.
        seeds: the episode seeds (one episode each).
        out_dir: where episodes.jsonl, summary.json and videos/ go.
        workers: parallel worker processes (spawned; 1 = run here).
        query_every / temporal_ensemble: the inference mode (see PolicyRunner).
        videos: MP4s of the first this-many seeds.
        graph: an optional feature mask (array or .npy path): for a Causal-ACT policy a compact graph of its
            granularity (`policy.graph_shape()`), or any mask broadcastable to (1, D, H', W'); graph_name
            describes it in the results. A Causal-ACT policy needs one (e.g. the searched g* or all ones).
        image_pipeline: the pipeline the caller expects (ImagePipeline or a dict of some of its fields); it must
            match the checkpoint's.
        allow_seed_overlap: allow seeds the checkpoint's training data used.
        ood_log: JSONL file that records every evaluation in the clean (OOD) scene; None = do not record.
        why: the reason for an OOD evaluation, written to ood_log.
    """
    from causal_act.sim import constants as C  # MuJoCo: imported only when needed
    from causal_act.sim.env import SimulationUnstable

    wall_start = time.perf_counter()
    # 1. What runs, checked before any episode: the seeds, the graph, the image pipeline, the query mode.
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("no evaluation seeds given")
    check_seeds(seeds, policy.extra, allow_seed_overlap)
    graph = as_graph_array(graph)
    if graph is None and policy.takes_graph:
        raise ValueError(
            f"a causal_act policy needs a graph: its compact graph has shape {tuple(policy.model.graph_shape())} "
            f"({policy.config.graph_granularity!r} granularity); pass the searched g* or an all-ones graph"
        )
    rollouts = RolloutRunner(scene, policy.image_pipeline(image_pipeline), workers, out_dir, query_every,
                             temporal_ensemble, videos, progress)
    scene, out_dir, pipeline = rollouts.scene, rollouts.out_dir, rollouts.pipeline.to_dict()
    query = rollouts.query(policy, graph, graph_name)
    graph_info = describe_graph(graph, graph_name)
    if graph_info is not None and policy.takes_graph and tuple(graph.shape) == tuple(policy.model.graph_shape()):
        graph_info["granularity"] = policy.config.graph_granularity  # a compact graph; absent for an expanded mask

    # 2. The folder and the OOD log: a folder of another evaluation is refused, a test scene without a reason noted.
    check_out_dir(out_dir, policy, scene, graph_info, query, pipeline)
    if (held := held_out_scene(scene)) is not None and why == "unspecified":
        note(f"note: evaluating in {held!r}, a test scene, without a reason; "
             "say why (--why) so that the OOD log stays meaningful")
    ood = {"ckpt": str(policy.ckpt_dir), "ckpt_sha256": policy.weights_sha, "scene": scene.name}

    # 3. The episodes: those out_dir/episodes.jsonl lacks for these settings run now, the others resumed.
    todo = rollouts.pending(policy, seeds, graph)
    run_start = time.perf_counter()
    try:
        records = rollouts.run(policy, seeds, graph)
    except SimulationUnstable as exc:  # a failure, not a result: no summary; the finished episodes stay
        finished = len(seeds) - len(rollouts.pending(policy, seeds, graph))
        log_ood(ood_log, scene, {
            "time": datetime.now(timezone.utc).isoformat(timespec="seconds"), **ood,
            "seeds": {"first": min(seeds), "last": max(seeds), "count": len(seeds)},
            "why": why, "failed": str(exc), "episodes_finished": finished, "out_dir": str(out_dir),
        })  # the episodes run before the failure were looked at
        raise SimulationUnstable(
            f"{exc}; {policy.ckpt_dir} was not evaluated: no {SUMMARY_FILE} written ({finished} of {len(seeds)} "
            f"episodes finished, in {rollouts.episodes_path})") from None

    # 4. The summary of every requested seed's record, whether run now or resumed.
    config, extra, n = policy.config, policy.extra, len(records)
    summary = {
        "ckpt": str(policy.ckpt_dir),
        "ckpt_sha256": policy.weights_sha,
        "ckpt_config_sha256": policy.config_sha,
        "policy_type": policy.model.policy_type,
        "input_mode": config.input_mode,
        "backbone_init": getattr(config, "backbone_init", None),
        "train_step": extra.get("step"),
        "train_seed": extra.get("train_seed"),
        "train_data": {k: v for k, v in (extra.get("dataset") or {}).items() if k != "seeds"} or None,
        "scene": scene.to_dict(),
        "n": n,
        "touched": rate_with_interval(sum(r["touched"] for r in records), n),
        "lifted": rate_with_interval(sum(r["lifted"] for r in records), n),
        "transferred": rate_with_interval(sum(r["transferred"] for r in records), n),
        "mean_max_reward": float(np.mean([r["max_reward"] for r in records])),
        "mean_return": float(np.mean([r["return"] for r in records])),
        "seeds": {"first": min(seeds), "last": max(seeds), "count": n,
                  "purposes": sorted({purpose_of(s) for s in seeds}), "list": seeds},
        "query": query,
        "graph": graph_info,
        "image_pipeline": pipeline,
        "settings_key": records[0]["settings_key"],
        "workers": workers,
        "episodes_run_now": len(todo),
        "episodes_resumed": len(seeds) - len(todo),
        "eval_wall_seconds": round(time.perf_counter() - wall_start, 2),
        "wall_seconds_per_new_episode": round((time.perf_counter() - run_start) / len(todo), 3) if todo else None,
        "seconds_per_episode": round(float(np.mean([r["seconds"] for r in records])), 3),
        "episode_steps": C.EPISODE_STEPS,
        "videos": sorted(r["video"] for r in records if r.get("video")),
        "out_dir": str(out_dir),
        **provenance(),
    }
    write_json_atomic(out_dir / SUMMARY_FILE, summary)
    log_ood(ood_log, scene, {
        "time": summary["created"], **ood, "seeds": {"first": min(seeds), "last": max(seeds), "count": n},
        "why": why, "transferred": summary["transferred"]["rate"], "episodes_run_now": len(todo),
        "out_dir": str(out_dir),
    })
    if progress:
        print(markdown_table([summary]))
    return summary


def evaluate_graphs(
    policy: LoadedPolicy,
    scene: Any,
    seeds: Iterable[int],
    out: str | Path,
    graphs: list[tuple[str | None, Any]],
    report: Callable[[Path, dict], None] | None = None,
    **options: Any,
) -> tuple[list[dict], dict | None]:
    """`evaluate` under each (name, graph) of `graphs` (from `resolve_graphs`, or [(None, None)] for none).

    One graph writes to `out`; several (random:N) to out/<name> each, with their `combine_summaries` written to
    out/RANDOM_SUMMARY_FILE. report(folder, summary) is called after each graph. `options` go to `evaluate`.
    Returns (the per-graph summaries, the combined summary or None)."""
    out = Path(out)
    seeds = list(seeds)
    several = len(graphs) > 1  # random:N: one subfolder per graph, the combined summary beside them
    summaries = []
    for name, graph in graphs:
        folder = out / name if several else out
        summaries.append(evaluate(policy, scene, seeds, folder, graph=graph, graph_name=name, **options))
        if report is not None:
            report(folder, summaries[-1])
    if not several:
        return summaries, None
    combined = combine_summaries(summaries, [name for name, _ in graphs])
    write_json_atomic(out / RANDOM_SUMMARY_FILE, combined)
    return summaries, combined


def combine_summaries(summaries: list[dict], names: list[str]) -> dict:
    """One summary for several graphs on the same seeds: each rate's mean and range (min, max) over graphs."""
    if not summaries:
        raise ValueError("combine_summaries: no summaries")
    first = summaries[0]
    if any(s["seeds"]["list"] != first["seeds"]["list"] for s in summaries):
        raise ValueError("combine_summaries: the graphs were evaluated on different seeds")

    def spread(values: list[float]) -> dict:
        return {"mean": float(np.mean(values)), "min": float(np.min(values)), "max": float(np.max(values)),
                "values": [float(v) for v in values]}

    out = {
        "ckpt": first["ckpt"], "ckpt_sha256": first["ckpt_sha256"], "policy_type": first["policy_type"],
        "scene": first["scene"], "graphs": len(summaries), "episodes_per_graph": first["n"],
        "seeds": {k: v for k, v in first["seeds"].items() if k != "list"}, "query": first["query"],
    }
    for key in ("touched", "lifted", "transferred"):
        out[key] = spread([s[key]["rate"] for s in summaries])
    out["mean_return"] = spread([s["mean_return"] for s in summaries])
    out["per_graph"] = [
        {"name": name, "kept_fraction": s["graph"]["kept_fraction"], "sha256": s["graph"]["sha256"],
         "out_dir": s["out_dir"], **{k: s[k]["rate"] for k in ("touched", "lifted", "transferred")},
         "mean_return": s["mean_return"]}
        for name, s in zip(names, summaries)
    ]
    out["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return out


def _rate_cell(entry: dict) -> str:
    lo, hi = entry["wilson95"]
    return f"{entry['rate']:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown_table(summaries: list[dict]) -> str:
    """Rates with 95% Wilson intervals, one row per summary."""
    lines = ["| ckpt | scene | query | graph | n | touched | lifted | transferred |",
             "|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        q = s["query"]
        mode = "ensemble" if q["mode"] == "temporal_ensemble" else f"every {q['query_every']}"
        graph = "-" if s["graph"] is None else s["graph"]["name"]
        lines.append(f"| {s['ckpt']} | {s['scene']['name']} | {mode} | {graph} | {s['n']} | "
                     f"{_rate_cell(s['touched'])} | {_rate_cell(s['lifted'])} | {_rate_cell(s['transferred'])} |")
    return "\n".join(lines)
