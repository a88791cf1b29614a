"""What a paired image-site search saw (issue 27): how much the policy's success hangs on its best cells.

    python bench/issue27/search_anatomy.py SEARCH_DIR [SEARCH_DIR ...] --out results/cpu_ft/search_anatomy.json

For each search folder (trace.jsonl with the graphs of every iteration, episodes.jsonl, search_summary.json with
the fit's per-cell effects): the transfer rate of the search's episodes (training scene, random graphs of the
training distribution) when the cell of the largest t-statistic is kept and when it is dropped, then with the
second-best cell kept too; how many cells have |t| > 2. If the policy transferred about as often as ACT
whenever the cells it needs were kept, the search would be the limit; if not, the policy under masks is.
"""

from __future__ import annotations

import argparse
import base64
import json
from pathlib import Path

import numpy as np

from causal_act.utils.io import write_json_atomic


def episode_graphs(search_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(graphs (N, H, W) as 0/1, transferred (N,)) of every episode of the search."""
    lines = [json.loads(line) for line in (search_dir / "trace.jsonl").read_text().splitlines() if line.strip()]
    header = next(r for r in lines if r["type"] == "header")
    shape = tuple(header["graph_shape"])
    iterations = {r["iteration"]: r for r in lines if r["type"] == "iteration"}
    graphs, transferred = [], []
    for line in (search_dir / "episodes.jsonl").read_text().splitlines():
        e = json.loads(line)
        packed = np.frombuffer(base64.b64decode(iterations[e["iteration"]]["graphs"][e["graph_index"]]), np.uint8)
        graphs.append(np.unpackbits(packed)[: int(np.prod(shape))].reshape(shape))
        transferred.append(bool(e["transferred"]))
    return np.stack(graphs), np.asarray(transferred, dtype=float)


def anatomy(search_dir: Path) -> dict:
    graphs, y = episode_graphs(search_dir)
    summary = json.loads((search_dir / "search_summary.json").read_text())
    t = np.asarray(summary["effects"]["t"], dtype=float).reshape(graphs.shape[1:])
    order = np.argsort(t, axis=None)[::-1]
    first, second = (np.unravel_index(i, t.shape) for i in order[:2])
    k1, k2 = graphs[:, first[0], first[1]] == 1, graphs[:, second[0], second[1]] == 1
    return {
        "search_dir": str(search_dir), "episodes": len(y), "transfer": round(float(y.mean()), 3),
        "best_cell": [int(v) for v in first], "best_cell_t": round(float(t[first]), 1),
        "transfer_best_cell_kept": round(float(y[k1].mean()), 3),
        "transfer_best_cell_dropped": round(float(y[~k1].mean()), 3),
        "second_cell": [int(v) for v in second], "second_cell_t": round(float(t[second]), 1),
        "transfer_both_kept": round(float(y[k1 & k2].mean()), 3), "episodes_both_kept": int((k1 & k2).sum()),
        "cells_abs_t_above_2": int((np.abs(t) > 2).sum()), "cells": int(t.size),
        "r2_loo": summary["diagnostics"]["r2_loo"],
        "g_star_kept_fraction": summary["diagnostics"]["best_graph_kept_fraction"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("search_dirs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    records = [anatomy(d) for d in args.search_dirs]
    for r in records:
        print(r)
    write_json_atomic(args.out, {"searches": records})


if __name__ == "__main__":
    main()
