"""Which graph(s) a Causal-ACT evaluation runs under: ``best`` | ``full`` | ``random[:N]`` | a .npy file.

- ``best``: RUN/graph_best.npy, the g* of `causal-act search` (its sidecar must name the policy's granularity);
- ``full``: all ones (nothing masked: the policy as trained minus the graph's regularisation);
- ``random:N`` (N = 5 by default): N graphs drawn from the policy's training distribution (the paper's:
  Bernoulli(0.5) bits), graph i from seed i, so every evaluation draws the same ones. They are the baseline
  g* has to beat;
- a .npy file: a compact graph of the policy's granularity or an expanded mask (see `PolicyRunner`).

`evaluate_graphs` evaluates under each of them (one subfolder per graph when there are several) and, for
``random:N``, writes `combine_summaries` of the per-graph summaries beside them: mean and range of each rate.
The grammar of the spec itself is in `graph_spec`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from causal_act.evaluation.evaluate import evaluate
from causal_act.evaluation.graph_spec import parse_graph_spec
from causal_act.evaluation.runner import note
from causal_act.policies.causal_act.graph import pack_graph
from causal_act.policies.causal_act.graph_io import BEST_GRAPH_FILE, as_graph_array, load_graph
from causal_act.policies.loaded import LoadedPolicy
from causal_act.utils.io import write_json_atomic

RANDOM_SUMMARY_FILE = "random_summary.json"


def resolve_graphs(spec: str, policy: LoadedPolicy) -> list[tuple[str, np.ndarray]]:
    """(name, graph) pairs to evaluate for a --graph spec and a Causal-ACT policy; ``best`` is read from the
    policy's run folder (`LoadedPolicy.run_dir`).

    ValueError for a policy that takes no graph; FileNotFoundError for a missing file."""
    kind, n = parse_graph_spec(spec)
    ckpt_dir, run_dir, config = policy.ckpt_dir, policy.run_dir, policy.config
    if not policy.takes_graph:
        raise ValueError(f"--graph needs a causal_act checkpoint; {ckpt_dir} holds a {policy.model.policy_type!r} "
                         "policy, which has no causal graph")
    shape = config.graph_shape()
    if kind == "full":
        return [("full", np.ones(shape, np.float32))]
    if kind == "random":
        # Graph i from its own seeded generator: random:3 is the first three graphs of random:5. One draw of the
        # policy's training distribution (Bernoulli(graph_p) bits: the paper's 0.5; an anchor's bits kept).
        return [(f"random_{i}", policy.model.sample_graph(1, generator=torch.Generator().manual_seed(i),
                                                          sampling="per_batch").numpy())
                for i in range(n)]
    if kind == "file":
        return [(Path(spec).name, as_graph_array(spec))]
    path = run_dir / BEST_GRAPH_FILE
    if not path.is_file():
        raise FileNotFoundError(f"--graph best: {path} does not exist; run `causal-act search --ckpt {run_dir}` "
                                "first (it writes the searched graph there)")
    g, side = load_graph(path)
    if side.get("granularity") not in (None, config.graph_granularity):
        raise ValueError(f"--graph best: {path} is a {side['granularity']!r} graph but the policy in {ckpt_dir} "
                         f"uses {config.graph_granularity!r} graphs of shape {shape}")
    searched = side.get("ckpt_sha256")
    adapted = getattr(config, "graph_anchor", None) == pack_graph(g)  # trained on this very graph (round 3)
    if searched is not None and searched != policy.weights_sha and not adapted:
        note(f"warning: {path} was searched with another checkpoint ({side.get('checkpoint')}) than {ckpt_dir}")
    return [("best", g.astype(np.float32))]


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
