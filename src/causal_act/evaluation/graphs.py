"""Which graph(s) a Causal-ACT evaluation runs under: ``best`` | ``full`` | ``random[:N]`` | a .npy file.

- ``best``: RUN/graph_best.npy, the g* of `causal-act search` (its sidecar must name the policy's granularity);
- ``full``: all ones (nothing masked: the policy as trained minus the graph's regularisation);
- ``random:N`` (N = 5 by default): N graphs drawn from the policy's training distribution (the paper's:
  Bernoulli(0.5) bits), graph i from seed i, so every evaluation draws the same ones. They are the baseline
  g* has to beat;
- a .npy file: a compact graph of the policy's granularity or an expanded mask (see `PolicyRunner`).

`causal_act.evaluation.evaluate.evaluate_graphs` evaluates under each of them. The grammar of the spec itself is
in `graph_spec`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from causal_act.evaluation.graph_spec import parse_graph_spec
from causal_act.evaluation.runner import note
from causal_act.policies.causal_act.graph import pack_graph
from causal_act.policies.causal_act.graph_io import BEST_GRAPH_FILE, as_graph_array, load_graph
from causal_act.policies.loaded import LoadedPolicy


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
