"""How much of a search's return is the graph's alone, and how much the graph x seed interaction?

    python bench/issue27/search_replicates.py RUN/search_replicates [--fit RUN/search_distractors] --out OUT.json

REPLICATES is a paired search of G graphs x E episodes an iteration (`causal-act search --graphs-per-iteration 8
--episodes-per-iteration 4`): within an iteration (a block) every graph ran on the same E seeds, so each block is a
two-way table Y (G, E) of returns. With the seeds' means removed, the graph and interaction mean squares give
sigma_f^2 (what a graph does on every seed) and sigma_c^2 (what it does on one seed only):
E[MS_graph] = sigma_c^2 + E sigma_f^2, E[MS_interaction] = sigma_c^2. No function of the graph alone explains the
interaction of a single episode, so sigma_f^2 / (sigma_f^2 + sigma_c^2) bounds any graph-only surrogate's
single-episode R^2 (the issue's target is >= 0.3); a mean over E seeds has sigma_c^2 / E left.

FIT is another search of the same checkpoint (the S05 search, its own seeds and graphs): its additive model w
(from search_summary.json, nothing refitted) predicts the replicate graphs: R^2 on single episodes and on E-seed
graph means (both within block and seed), and the share of sigma_f^2 it explains (the means' R^2 with their
interaction noise, (G - 1) sigma_c^2 / E a block, removed). Intervals: 95% percentile bootstrap over blocks.
No rollouts; numpy only; seconds. Protocol: docs/journal/causal_act_image_site.md, "How much of a search's
return is the graph's alone?".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from causal_act.policies.causal_act.graph import unpack_graph
from causal_act.utils.io import read_jsonl, write_json_atomic

BOOTSTRAP = 2000


def load_blocks(search_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(graphs (K, G, d) as 0/1 floats, returns (K, G, E)) of a paired search with several episodes a graph."""
    lines = read_jsonl(search_dir / "trace.jsonl")
    header = lines[0]
    if header.get("graphs_per_iteration", 1) < 2 or header.get("episodes_per_iteration", 1) < 2:
        raise SystemExit(f"{search_dir}: not a replicate design (needs graphs_per_iteration and "
                         "episodes_per_iteration >= 2)")
    shape = tuple(header["graph_shape"])
    its = [r for r in lines if r["type"] == "iteration"]
    graphs = np.array([[unpack_graph(g, shape).ravel() for g in r["graphs"]] for r in its], float)  # (K, G, d)
    returns = np.array([r["returns"] for r in its], float)  # (K, G, E)
    return graphs, returns


def statistics(graphs: np.ndarray, returns: np.ndarray, w: np.ndarray | None) -> dict[str, float]:
    k, g, e = returns.shape
    d = returns - returns.mean(axis=1, keepdims=True)  # (K, G, E): each seed's mean over the block's graphs out
    f = d.mean(axis=2)  # (K, G): graph effects within the block (they sum to 0 over G)
    c = d - f[:, :, None]  # (K, G, E): interaction
    ms_graph = e * (f ** 2).sum() / (k * (g - 1))
    ms_int = (c ** 2).sum() / (k * (g - 1) * (e - 1))
    var_f, var_c = (ms_graph - ms_int) / e, ms_int
    out = {
        "sigma2_graph": float(var_f), "sigma2_interaction": float(var_c),
        "within_seed_variance": float(var_f + var_c),
        "ceiling_single_episode": float(var_f / (var_f + var_c)),
        "ceiling_mean_of_E": float(var_f / (var_f + var_c / e)),
    }
    if w is None:
        return out
    p = graphs @ w  # (K, G): the fitted model's prediction of each graph's return
    p = p - p.mean(axis=1, keepdims=True)  # within the block, as the seeds' means are out of d
    press_1 = ((d - p[:, :, None]) ** 2).sum()
    press_e = ((f - p) ** 2).sum()
    noise_e = k * (g - 1) * var_c / e  # E[sum of the means' squared interaction noise]
    return out | {
        "fit_r2_single_episode": float(1 - press_1 / (d ** 2).sum()),
        "fit_r2_mean_of_E": float(1 - press_e / (f ** 2).sum()),
        "fit_share_of_graph_variance": float(1 - (press_e - noise_e) / ((f ** 2).sum() - noise_e)),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("replicates", type=Path, help="the replicate search's folder (trace.jsonl)")
    p.add_argument("--fit", type=Path, default=None,
                   help="another search of the same checkpoint (its summary's w); without it, the decomposition only")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    graphs, returns = load_blocks(args.replicates)
    fit, w = None, None
    if args.fit is not None:
        fit = json.loads((args.fit / "search_summary.json").read_text())
        w = np.asarray(fit["effects"]["w"], float).ravel()  # (d,)
    if w is not None and w.shape[0] != graphs.shape[2]:
        raise SystemExit(f"{args.fit}: its graph has {w.shape[0]} bits, the replicates' {graphs.shape[2]}")
    point = statistics(graphs, returns, w)
    rng = np.random.default_rng(0)
    draws = [statistics(graphs[i], returns[i], w)
             for i in (rng.integers(0, len(returns), len(returns)) for _ in range(BOOTSTRAP))]
    out = {
        "replicates": str(args.replicates), "fit": fit and str(args.fit),
        "fit_r2_loo_own": fit and fit["diagnostics"]["r2_loo"],
        "blocks": returns.shape[0], "graphs_per_block": returns.shape[1], "seeds_per_block": returns.shape[2],
        "episodes": int(returns.size), "mean_return": float(returns.mean()),
        "estimates": {name: {"value": round(v, 4),
                             "bootstrap95": [round(float(q), 4) for q in
                                             np.percentile([dr[name] for dr in draws], [2.5, 97.5])]}
                      for name, v in point.items()},
    }
    write_json_atomic(args.out, out)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
