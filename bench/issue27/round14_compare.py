"""Round 14 (issue 27): a paired search at keep 0.5 against the same search at keep 0.8, seed by seed.

    python bench/issue27/round14_compare.py S05_DIR [S08_DIR] --out compare.json

For each design: the episodes, the mean return and its within-seed variance (what the fit has to explain), the
search's own leave-one-seed-out R^2 (its additive fit, as `causal-act search` reports it), the share of the
variance the search seeds themselves explain, and g* (`lcb:1.5`, the graph the search wrote); then the overlap of
the two g*. The protocol's test: S08's R^2 >= 0.3 and above S05's. Numpy on the recorded episodes; seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from causal_act.utils.io import write_json_atomic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from search_ceiling import centred, load, logo_r2  # noqa: E402  (the same reading of a paired search, the same fit)


def describe(search_dir: Path) -> tuple[dict, np.ndarray]:
    x, outcomes, group = load(search_dir)  # (N, d), {name: (N,)}, (N,)
    y = outcomes["return"]
    summary = json.loads((search_dir / "search_summary.json").read_text())
    g_star = np.load(summary["best_graph"]).ravel().astype(bool)  # (d,)
    within = centred(y, group)
    return {
        "search": str(search_dir),
        "keep_probability": summary["settings"]["keep_probability"],
        "episodes": int(y.size),
        "mean_kept_cells": round(float(x.sum(axis=1).mean()), 2),
        "mean_return": round(float(y.mean()), 2),
        "transferred": round(float(outcomes["transferred"].mean()), 4),
        "within_seed_variance": round(float((within ** 2).mean()), 1),
        "seed_share_of_variance": round(1.0 - float((within ** 2).sum() / ((y - y.mean()) ** 2).sum()), 4),
        "r2_loo": round(logo_r2(x, y, group), 4),
        "r2_loo_reported": round(float(summary["diagnostics"]["r2_loo"]), 4),
        "g_star_cells": int(g_star.sum()),
        "g_star": [int(i) for i in np.flatnonzero(g_star)],
    }, g_star


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("s05", type=Path)
    ap.add_argument("s08", type=Path, nargs="?", help="without it: S05's description alone")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    (s05, g05) = describe(args.s05)
    if args.s08 is None:
        print(json.dumps({k: v for k, v in s05.items() if k != "g_star"}, indent=1))
        if args.out:
            write_json_atomic(args.out, {"S05": s05})
        return
    s08, g08 = describe(args.s08)
    both, either = int((g05 & g08).sum()), int((g05 | g08).sum())
    result = {
        "S05": s05, "S08": s08,
        "g_star_overlap": {"both": both, "either": either, "jaccard": round(both / max(either, 1), 4)},
        "test": {"S08_r2_at_least_0.3": s08["r2_loo"] >= 0.3, "S08_r2_above_S05": s08["r2_loo"] > s05["r2_loo"]},
    }
    print(json.dumps({k: v for k, v in result.items() if k not in ("S05", "S08")} |
                     {d: {k: v for k, v in result[d].items() if k != "g_star"} for d in ("S05", "S08")}, indent=1))
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
