"""How much of a search's within-seed variation no graph model can explain (issue 27's R^2 >= 0.3 target).

    python bench/issue27/search_noise.py SEARCH_DIR [SEARCH_DIR ...] --out results/issue27_dev/search_noise.json
        [--graphs 2] [--episodes 100] [--seed-start 201000] [--workers 2]

A rollout is deterministic given its seed and graph, so what the search's fit leaves unexplained is either the
graph's effect in a form the additive fit cannot take (cells that matter only together with others) or a knife
edge (a grasp that flips with any tiny change of the policy's input). This tells them apart. For each search (its
stage-1 checkpoint, `search_summary.json`'s "ckpt", and its fit's effects), a few random graphs of the search's
proposal distribution (Bernoulli(0.5), seeded) are each rolled out twice on the same seeds: as drawn, and with the
kept cell of the smallest |w| (the fit's least-effect cell) switched off. The fit predicts almost no difference;
the observed mean of (r - r')^2 / 2 bounds from above the variance of a return that comes from no cell's effect
(a near-null change makes it, interactions included). Against the search's within-seed variance of returns (the
four graphs of an iteration on one seed), 1 - that / within is roughly the most R^2 a model of the graph could
reach. Seeds are from the search range (200,000+) above what the searches used (200,000-200,749); the training
scene; never `clean`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from search_ceiling import centred, load  # this folder's: the paired search's episodes and its fixed effects

from causal_act.evaluation.evaluate import evaluate
from causal_act.policies.loaded import load_policy
from causal_act.utils.io import read_jsonl, write_json_atomic


def within_seed_variance(search_dir: Path) -> float:
    """Unbiased within-(iteration) variance of the search's episode returns."""
    _, outcomes, group = load(search_dir)
    return float((centred(outcomes["return"], group) ** 2).sum()) / (group.size - np.unique(group).size)


def returns(folder: Path) -> dict[int, float]:
    return {r["seed"]: float(r["return"]) for r in read_jsonl(folder / "episodes.jsonl")}


def noise(search_dir: Path, out: Path, graphs: int, episodes: int, seed_start: int, workers: int) -> dict:
    summary = json.loads((search_dir / "search_summary.json").read_text())
    shape = tuple(summary["graph_shape"])
    w = np.asarray(summary["effects"]["w"], float).reshape(shape)
    seeds = list(range(seed_start, seed_start + episodes))
    rng = np.random.default_rng(12345)
    pairs = []
    for k in range(graphs):
        g = (rng.random(shape) < 0.5).astype(np.uint8)
        kept = np.argwhere(g == 1)
        cell = tuple(int(i) for i in kept[np.argmin(np.abs(w[tuple(kept.T)]))])
        g_off = g.copy()
        g_off[cell] = 0
        folders = []
        for name, graph in (("drawn", g), ("cell_off", g_off)):
            folder = out / f"{search_dir.name}_g{k}_{name}"
            evaluate(load_policy(summary["ckpt"]), "distractors", seeds, folder, workers=workers, videos=0, graph=graph,
                     graph_name=f"random {k} {name}", ood_log=None, why="issue 27 search noise")
            folders.append(folder)
        a, b = returns(folders[0]), returns(folders[1])
        diffs = np.array([a[s] - b[s] for s in seeds])
        pairs.append({"graph": k, "cell": list(cell), "w_of_cell": round(float(w[cell]), 3),
                      "kept": int(g.sum()), "seeds_that_changed": int((diffs != 0).sum()),
                      "half_mean_square_difference": round(float((diffs ** 2).mean() / 2), 1),
                      "mean_difference": round(float(diffs.mean()), 1)})
    noise_var = float(np.mean([p["half_mean_square_difference"] for p in pairs]))
    within = within_seed_variance(search_dir)
    return {"search": str(search_dir), "ckpt": summary["ckpt"], "episodes_per_graph": episodes,
            "seeds": [seeds[0], seeds[-1]], "pairs": pairs, "null_change_variance": round(noise_var, 1),
            "search_within_seed_variance": round(within, 1),
            "r2_ceiling_estimate": round(1.0 - noise_var / within, 3),
            "search_r2_loo": summary["diagnostics"]["r2_loo"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("search_dirs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--work", type=Path, default=Path("outputs/search_noise"), help="evaluation folders (resumable)")
    p.add_argument("--graphs", type=int, default=2)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed-start", type=int, default=201_000)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    records = [noise(d, args.work, args.graphs, args.episodes, args.seed_start, args.workers) for d in args.search_dirs]
    write_json_atomic(args.out, records)
    for r in records:
        print(f"{r['search']}: null-change variance {r['null_change_variance']} of the search's within-seed "
              f"{r['search_within_seed_variance']}: R^2 ceiling about {r['r2_ceiling_estimate']} "
              f"(the search's {r['search_r2_loo']})")


if __name__ == "__main__":
    main()
