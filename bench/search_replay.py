"""Replay a study's graph searches from their recorded returns and say how far they got from random graphs.

    python bench/search_replay.py [results/cpu]

A search's proposals depend only on its seed and the returns so far (`TargetedInterventionSearch`), so the
returns in OUT/stages/search-*.json are enough to rebuild it. This checks that the replay gives the committed
graph bit for bit, then reports what the search did: the range of P(keep) = sigmoid(w / T) after the last
iteration, how many bits g* = 1[w > 0] keeps, and how that count varies when the same proposals get random
returns instead. With two or more searches it also reports how much their proposals, returns, w and g*
agree. Prints JSON; writes nothing. No simulator, no policy: it takes a second.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from causal_act.search.intervention import TargetedInterventionSearch


def replay(stage_file: Path) -> TargetedInterventionSearch:
    result = json.loads(stage_file.read_text())["result"]
    settings = result["settings"]
    if settings["episodes_per_iteration"] != 1:
        raise ValueError(f"{stage_file}: replay handles one episode per iteration; got "
                         f"{settings['episodes_per_iteration']}")
    search = TargetedInterventionSearch(result["graph_shape"], temperature=settings["temperature"],
                                        alpha=settings["alpha"], seed=settings["search_seed"])
    for ret in result["returns"]:
        search.record(search.propose(), ret)
    return search


def count_under_random_returns(search: TargetedInterventionSearch, draws: int = 20, seed: int = 0) -> list[int]:
    """|{i: w_i > 0}| for the same proposals refitted on random returns (the spread of g*'s size by chance)."""
    rng = np.random.default_rng(seed)
    scale = max(search.iteration_returns())
    counts = []
    for _ in range(draws):
        fit = TargetedInterventionSearch(search.graph_shape, search.temperature, search.alpha, seed=search.seed)
        for g in search.graphs():
            fit.record(g.reshape(search.graph_shape), float(rng.random() * scale))
        counts.append(int((fit.w > 0).sum()))
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="?", default="results/cpu", type=Path, help="a study's --out folder")
    args = ap.parse_args()
    files = sorted((args.out / "stages").glob("search-*.json"))
    if not files:
        raise SystemExit(f"no search stage results in {args.out / 'stages'}")
    report, searches = {}, {}
    for f in files:
        name = f.stem.removeprefix("search-")
        s = searches[name] = replay(f)
        committed = np.load(args.out / "graphs" / f"{name}.npy")
        p = s.probabilities()
        counts = count_under_random_returns(s)
        report[name] = {"replay_equals_committed_graph": bool((s.best_graph() == committed).all()),
                        "kept_bits": int(s.best_graph().sum()), "bits": s.dim,
                        "p_keep_range": [round(float(p.min()), 3), round(float(p.max()), 3)],
                        "r2_loo": s.r2_loo, "kept_bits_under_random_returns": [min(counts), max(counts)]}
    names = list(searches)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            sa, sb = searches[a], searches[b]
            ya, yb = sa.iteration_returns(), sb.iteration_returns()
            report[f"{a} vs {b}"] = {
                "same_proposal_bits": round(float((sa.graphs() == sb.graphs()).mean()), 3),
                "returns_correlation": round(float(np.corrcoef(ya, yb)[0, 1]), 3),
                "w_correlation": round(float(np.corrcoef(sa.w, sb.w)[0, 1]), 3),
                "same_g_star_bits": round(float((sa.best_graph() == sb.best_graph()).mean()), 3)}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
