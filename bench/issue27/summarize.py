"""The development table of issue 27 (docs/journal/causal_act_image_site.md) from results/issue27_dev.

    python bench/issue27/summarize.py            # prints a markdown table, one row per (variant, graph)

Each cell: transfer rate [95% Wilson interval] (touched / lifted) over the 200 development episodes; the search
columns come from each variant's search_summary.json.
"""

from __future__ import annotations

import json
from pathlib import Path

DEV = Path(__file__).resolve().parents[2] / "results" / "issue27_dev"
SCENES = ("distractors", "distractors-front")
GRAPHS = ("lcb2", "positive", "full")


def cell(path: Path) -> str:
    if not path.is_file():
        return ""
    s = json.loads(path.read_text())
    t = s["transferred"]
    lo, hi = t["wilson95"]
    return f"{t['rate']:.3f} [{lo:.2f}, {hi:.2f}] ({s['touched']['rate']:.2f} / {s['lifted']['rate']:.2f}; n={t['n']})"


def main() -> None:
    print("| variant | graph | g* keeps | search LOO R^2 (within seeds) | `distractors` dev transfer | "
          "`distractors-front` dev transfer | min |")
    print("|---|---|---|---|---|---|---|")
    for run in sorted(p for p in DEV.iterdir() if p.is_dir()):
        summary = json.loads((run / "search_summary.json").read_text()) if (run / "search_summary.json").is_file() \
            else {}
        r2 = (summary.get("diagnostics") or {}).get("r2_loo")
        for graph in GRAPHS:
            side = {"lcb2": run / "graph_best.json", "positive": run / "graph_positive.json"}.get(graph)
            kept = json.loads(side.read_text())["kept_fraction"] if side and side.is_file() else (1.0 if graph == "full"
                                                                                                  else None)
            cells = [cell(run / f"{scene}_{graph}.json") for scene in SCENES]
            rates = [float(c.split()[0]) for c in cells if c]
            low = f"{min(rates):.3f}" if len(rates) == 2 else ""
            print(f"| {run.name} | {graph} | {'' if kept is None else f'{kept:.0%}'} | "
                  f"{'' if r2 is None or graph != 'lcb2' else f'{r2:.2f}'} | {cells[0]} | {cells[1]} | {low} |")


if __name__ == "__main__":
    main()
