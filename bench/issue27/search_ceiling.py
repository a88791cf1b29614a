"""How far a paired search's R^2 can go (issue 27's target, leave-one-seed-out R^2 >= 0.3): its learning curve.

    python bench/issue27/search_ceiling.py SEARCH_DIR [SEARCH_DIR ...] --out results/issue27_dev/search_ceiling.json

For each finished paired search (trace.jsonl with every iteration's graphs, episodes.jsonl with each episode's
return): the search's own diagnostic, the within-seed ridge fit's leave-one-seed-out R^2
(`search.intervention._leave_one_group_out_r2`), on the first n iterations for growing n, and the asymptote of
R^2(n) = R^2_inf - c / n fitted to that curve (how much more episodes would buy); then, at the full budget,
10-fold seed-grouped cross-validated R^2 of the same fit with the pairwise products of the top-K cells added (top
K by w on the training folds), to see whether interactions between cells (the task needs this cell *and* that one)
explain what the additive fit leaves; and the same additive R^2 for the episode's other outcomes (max staged
reward, transferred) as the signal. No rollouts; numpy only; seconds.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

from causal_act.policies.causal_act.graph import unpack_graph
from causal_act.search.intervention import _leave_one_group_out_r2
from causal_act.utils.io import read_jsonl, write_json_atomic

ALPHA = 1.0  # the search's ridge penalty (its default; the searches here used it)


def load(search_dir: Path) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """(graphs (N, d) as 0/1 floats, outcome name -> (N,), iteration of each episode (N,))."""
    lines = read_jsonl(search_dir / "trace.jsonl")
    header = next(r for r in lines if r["type"] == "header")
    if header.get("graphs_per_iteration", 1) < 2:
        raise SystemExit(f"{search_dir}: not a paired search (graphs_per_iteration < 2)")
    shape = tuple(header["graph_shape"])
    graphs = {(r["iteration"], j): unpack_graph(g, shape).ravel().astype(float)
              for r in lines if r["type"] == "iteration" for j, g in enumerate(r["graphs"])}
    episodes = read_jsonl(search_dir / "episodes.jsonl")
    x = np.stack([graphs[(e["iteration"], e["graph_index"])] for e in episodes])  # (N, d)
    outcomes = {"return": np.array([e["return"] for e in episodes], float),
                "max_reward": np.array([e["max_reward"] for e in episodes], float),
                "transferred": np.array([float(e["transferred"]) for e in episodes])}
    return x, outcomes, np.array([e["iteration"] for e in episodes])


def centred(v: np.ndarray, group: np.ndarray) -> np.ndarray:
    """v minus its group's (seed's) mean, row by row: the paired fit's fixed effect per seed."""
    _, inverse, counts = np.unique(group, return_inverse=True, return_counts=True)
    sums = np.zeros((counts.size, *v.shape[1:]))
    np.add.at(sums, inverse, v)
    return v - (sums / counts.reshape(-1, *([1] * (v.ndim - 1))))[inverse]


def logo_r2(x: np.ndarray, y: np.ndarray, group: np.ndarray) -> float:
    _, inverse, counts = np.unique(group, return_inverse=True, return_counts=True)
    return float(_leave_one_group_out_r2(centred(x, group), centred(y, group), inverse, counts.size, ALPHA))


def ridge(xc: np.ndarray, yc: np.ndarray) -> np.ndarray:
    return np.linalg.solve(xc.T @ xc + ALPHA * np.eye(xc.shape[1]), xc.T @ yc)


def with_interactions(x: np.ndarray, top: list[int]) -> np.ndarray:
    return np.hstack([x] + [(x[:, i] * x[:, j])[:, None] for i, j in itertools.combinations(top, 2)])


def grouped_cv(y: np.ndarray, group: np.ndarray, fit_predict, folds: int = 10) -> float:
    """Cross-validated within-seed R^2, whole seeds out (folds from a seeded permutation of the seeds):
    ``fit_predict(train, test)`` (boolean row masks) returns the test rows' within-seed predictions."""
    seeds = np.random.default_rng(0).permutation(np.unique(group))
    press = sst = 0.0
    for held in np.array_split(seeds, folds):
        test = np.isin(group, held)
        yc_test = centred(y[test], group[test])
        press += float(((yc_test - fit_predict(~test, test)) ** 2).sum())
        sst += float((yc_test ** 2).sum())
    return 1.0 - press / sst


def grouped_cv_r2(x: np.ndarray, y: np.ndarray, group: np.ndarray, top_k: int, folds: int = 10) -> float:
    """10-fold cross-validated within-seed R^2, whole seeds out, of the additive fit plus the top-K products."""
    def fit_predict(train: np.ndarray, test: np.ndarray) -> np.ndarray:
        yc_train = centred(y[train], group[train])
        w = ridge(centred(x[train], group[train]), yc_train)  # (d,)
        top = [int(i) for i in np.argsort(-w)[:top_k]]
        w2 = ridge(centred(with_interactions(x[train], top), group[train]), yc_train)
        return centred(with_interactions(x[test], top), group[test]) @ w2
    return grouped_cv(y, group, fit_predict, folds)


def ceiling(search_dir: Path) -> dict:
    x, outcomes, group = load(search_dir)
    y = outcomes["return"]
    iterations = int(group.max()) + 1
    steps = [round(iterations * f) for f in (1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6, 1)]
    curve = [{"episodes": int((group < n).sum()), "r2_loo": round(logo_r2(x[group < n], y[group < n],
                                                                          group[group < n]), 4)} for n in steps]
    n = np.array([c["episodes"] for c in curve], float)
    r2 = np.array([c["r2_loo"] for c in curve])
    (r2_inf, c), *_ = np.linalg.lstsq(np.stack([np.ones_like(n), -1.0 / n], axis=1), r2, rcond=None)
    needed = None if r2_inf <= 0.3 else int(np.ceil(c / (r2_inf - 0.3)))
    within = float((centred(y, group) ** 2).sum() / ((y - y.mean()) ** 2).sum())
    return {
        "search": str(search_dir), "episodes": int(y.size), "cells": int(x.shape[1]),
        "within_seed_share_of_variance": round(within, 4),
        "learning_curve": curve,
        "asymptote": {"r2_inf": round(float(r2_inf), 4), "c": round(float(c), 1),
                      "episodes_for_0.3": needed},
        "interactions_cv10": {f"top_{k}": round(grouped_cv_r2(x, y, group, k), 4) for k in (0, 8, 15, 25)},
        "signal_r2_loo": {name: round(logo_r2(x, v, group), 4) for name, v in outcomes.items()},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("search_dirs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    records = [ceiling(d) for d in args.search_dirs]
    write_json_atomic(args.out, records)
    for r in records:
        print(f"{r['search']}: R^2 at {r['episodes']} episodes {r['learning_curve'][-1]['r2_loo']:.3f}; "
              f"asymptote {r['asymptote']['r2_inf']:.3f}; with top-8 interactions "
              f"{r['interactions_cv10']['top_8']:.3f}; max-reward signal {r['signal_r2_loo']['max_reward']:.3f}")


if __name__ == "__main__":
    main()
