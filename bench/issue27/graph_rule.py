"""Turn a finished search's fit into g* under another rule, without running it again (issue 27's dev choice).

    python bench/issue27/graph_rule.py SEARCH_DIR --rule positive --out G.npy

Reads SEARCH_DIR/search_summary.json (its "effects": w, se) and writes the compact graph of the rule
("positive": 1[w > 0], the paper's; "lcb:Z": 1[w > Z se]) with a JSON sidecar, as `causal-act search` would.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from causal_act.policies.causal_act.graph_io import save_graph
from causal_act.search.intervention import parse_rule


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("search_dir", type=Path)
    p.add_argument("--rule", required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    summary = json.loads((args.search_dir / "search_summary.json").read_text())
    effects = summary.get("effects") or {}
    if effects.get("w") is None:
        raise SystemExit(f"{args.search_dir}/search_summary.json has no effects (a search of a large graph?)")
    w = np.asarray(effects["w"], dtype=np.float64)
    z = parse_rule(args.rule)
    if z is None:
        g = w > 0
    elif effects.get("se") is None:
        raise SystemExit(f"rule {args.rule!r} needs standard errors, which this search did not record")
    else:
        g = w > z * np.asarray(effects["se"], dtype=np.float64)
    save_graph(args.out, g.astype(np.uint8), meta={"rule": args.rule, "source": str(args.search_dir),
                                                  "granularity": summary["graph_granularity"]})
    print(f"{args.out}: {args.rule} keeps {g.mean():.1%} of {g.size} bits")


if __name__ == "__main__":
    main()
