"""Issue 27 round 17's diagnosis: do a model's development failures come from cubes that g* does not see whole?

    python bench/issue27/failures_by_cube_cells.py --graph G.npy --eval DIR [DIR ...] [--out FILE.json]

For each evaluation folder (its episodes.jsonl), each episode's seed is reset in `clean` and the target cube's red
pixels in the top camera's first frame are mapped to the cells of g*'s grid; episodes are split by whether the cube
lies wholly inside g*, partly, or outside, and their transfer counted. A diagnosis only: the simulator's cube is
read here, never by a policy or a search.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from causal_act.sim import constants as C
from causal_act.sim.env import TransferCubeEnv
from causal_act.utils.io import read_jsonl, write_json_atomic


def cube_cells(env: TransferCubeEnv, seed: int, grid: tuple[int, int]) -> set[tuple[int, int]]:
    """The cells of `grid` that hold at least one of the cube's red pixels at the seed's reset."""
    env.reset(seed=seed)
    img = env.render_camera(C.TOP_CAMERA).astype(int)  # (H, W, 3)
    red = (img[..., 0] > 120) & (img[..., 1] < 80) & (img[..., 2] < 80)
    h, w = red.shape
    return {(int(y) * grid[0] // h, int(x) * grid[1] // w) for y, x in np.argwhere(red)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graph", type=Path, required=True, help="g* (R, C) .npy")
    ap.add_argument("--eval", type=Path, nargs="+", required=True, help="evaluation folders under that g*")
    ap.add_argument("--image-size", type=int, nargs=2, default=(120, 160))
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    g = np.load(args.graph).astype(bool)
    env = TransferCubeEnv("clean", image_size=tuple(args.image_size))
    record = {"graph": str(args.graph), "graph_cells": np.argwhere(g).tolist(), "evaluations": {}}
    cache: dict[int, set] = {}
    for folder in args.eval:
        table = {k: {"episodes": 0, "transferred": 0} for k in ("inside", "partly", "outside")}
        for r in read_jsonl(folder / "episodes.jsonl"):
            cells = cache.setdefault(r["seed"], cube_cells(env, r["seed"], g.shape))
            kept = sum(g[c] for c in cells)
            key = "inside" if kept == len(cells) else ("outside" if kept == 0 else "partly")
            table[key]["episodes"] += 1
            table[key]["transferred"] += int(bool(r["transferred"]))
        record["evaluations"][str(folder)] = table
        print(folder, {k: f"{v['transferred']}/{v['episodes']}" for k, v in table.items()})
    env.close()
    if args.out:
        write_json_atomic(args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
