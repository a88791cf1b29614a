"""Issue 27 round 17: g* united with the cells that vary at the search's resets (protocol: the journal, "Round 17").

    python bench/issue27/varying_graph.py --ckpt STAGE1 [--search STAGE1/search_distractors] --out DIR

Reads the paired search's episodes (its seeds) and its g* (search_summary.json's best_graph), renders each search
seed's top-camera frame at reset in the training scene through the checkpoint's pipeline (what the robot's camera
shows before it moves; no rollout, no segmentation), finds the cells of g*'s grid in which those frames differ
from their per-pixel median (`data.static_objects.varying_cells`), and writes DIR/graph_best.npy = g* OR those
cells (what stage 3 trains on and eval runs under), DIR/varying_graph.json and DIR/graph_view.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from causal_act.data.static_objects import varying_cells
from causal_act.utils.io import write_json_atomic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from search_surrogates import first_frames  # noqa: E402  (the search seeds' reset frames, the policy's pipeline)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", type=Path, required=True, help="the stage-1 run the search searched")
    ap.add_argument("--search", type=Path, help="its search folder (default: CKPT/search_distractors)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    search = args.search or args.ckpt / "search_distractors"
    summary = json.loads((search / "search_summary.json").read_text())
    g_star = np.load(summary["best_graph"]).astype(bool)  # (R, C)
    seeds = sorted({json.loads(line)["seed"] for line in (search / "episodes.jsonl").read_text().splitlines()})
    frames = first_frames(args.ckpt, seeds)  # (N, H, W, 3) uint8
    varying = varying_cells(frames, g_star.shape)  # (R, C)
    united = g_star | varying
    args.out.mkdir(parents=True, exist_ok=True)
    np.save(args.out / "graph_best.npy", united.astype(np.uint8))

    def cells(m):
        return [list(map(int, c)) for c in np.argwhere(m)]

    record = {"search": str(search), "search_seeds": len(seeds), "g_star_cells": cells(g_star),
              "varying_cells": cells(varying), "added_cells": cells(varying & ~g_star),
              "graph_cells": int(united.sum()), "graph": str(args.out / "graph_best.npy")}
    write_json_atomic(args.out / "varying_graph.json", record)
    from causal_act.visualize.graphs import graph_view  # matplotlib

    graph_view(args.out / "graph_view.png", [frames[0]], united.astype(np.float64), ["distractors"],
               suptitle=f"g* ({int(g_star.sum())} cells) + what varies at reset ({len(record['added_cells'])} more)")
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
