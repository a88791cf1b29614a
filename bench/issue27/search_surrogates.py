"""Which surrogate of the graph explains a paired search's returns (issue 27: leave-one-seed-out R^2 >= 0.3)?

    python bench/issue27/search_surrogates.py RUN/search_distractors [--ckpt RUN] --out OUT.json

The search's additive fit (one effect per cell, the same on every seed) levels off at R^2 0.19-0.31 (session 21,
search_ceiling.json), though 79-93% of the within-seed variance repeats (search_noise.json). One reason it
cannot: a cell matters on the seeds where something the task needs lies in it (the cube moves from seed to seed)
and not on the others. Each surrogate below is a ridge fit within seeds (the search's design: the seed's mean
subtracted), cross-validated by leaving out one seed at a time (`search.intervention._leave_one_group_out_r2`),
on features that only a real robot's data give: the graph and the camera image at the episode's reset (the
search seed's first frame, rendered here through the checkpoint's pipeline; no segmentation, no object list):

- additive: g (80 cells), the search's own fit;
- moving: g and g * m_s, where m_s (80,) is how much each cell of seed s's first frame differs from the per-pixel
  median of all the search's first frames (what moves between episodes, the cube among it), scaled to [0, 1];
- kept: g and the number of kept cells, and its square (an effect of how much of the image is blanked);
- moving+kept: both.

No rollouts; rendering the first frames takes about a minute.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import closing
from pathlib import Path

import numpy as np

from causal_act.utils.io import write_json_atomic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from search_ceiling import ALPHA, load, logo_r2  # noqa: E402  (the same reading of a paired search, the same fit)


def first_frames(ckpt: Path, seeds: list[int]) -> np.ndarray:
    """(N, H, W, 3) uint8: each search seed's top-camera frame at reset, as the policy's pipeline makes it."""
    from causal_act.evaluation.episode import make_env
    from causal_act.policies.loaded import load_policy
    from causal_act.search.run import training_scene
    from causal_act.sim import constants as C

    policy = load_policy(ckpt)
    scene, pipeline = training_scene(policy.extra), policy.image_pipeline()
    frames = []
    with closing(make_env(scene, pipeline)) as env:
        for s in seeds:
            env.reset(seed=s)
            frames.append(env.render_camera(C.TOP_CAMERA))
    return np.stack(frames)


def cell_motion(frames: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """(N, R * C) in [0, 1]: mean absolute difference of each frame from the per-pixel median frame, per cell."""
    median = np.median(frames, axis=0)  # (H, W, 3)
    diff = np.abs(frames.astype(np.float32) - median).mean(axis=-1)  # (N, H, W)
    n, h, w = diff.shape
    r, c = grid
    cells = diff[:, : h // r * r, : w // c * c].reshape(n, r, h // r, c, w // c).mean(axis=(2, 4))  # (N, R, C)
    cells = cells.reshape(n, r * c)
    return cells / max(float(cells.max()), 1e-9)


def search_data(search_dir: Path, ckpt: Path | None = None):
    """(graphs (N, d), outcomes {name: (N,)}, seed group (N,), motion (N, d)): a paired search's episodes (as
    search_ceiling.py reads them) and each episode's seed's first-frame motion map (`cell_motion`)."""
    x, outcomes, iteration = load(search_dir)
    config = json.loads((search_dir / "search_config.json").read_text())
    shape = tuple(json.loads((search_dir / "trace.jsonl").read_text().splitlines()[0])["graph_shape"])
    seeds = sorted(set(iteration.tolist()))  # one search seed an iteration (episodes_per_iteration = 1)
    frames = first_frames(ckpt or search_dir.parent, [config["seed_start"] + k for k in seeds])
    return x, outcomes, iteration, cell_motion(frames, shape)[np.searchsorted(seeds, iteration)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("search_dir", type=Path)
    ap.add_argument("--ckpt", type=Path, default=None, help="the searched run (default: the search folder's parent)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    x, outcomes, iteration, motion = search_data(args.search_dir, args.ckpt)  # (N, d), {name: (N,)}, (N,), (N, d)
    seeds = set(iteration.tolist())
    kept = x.sum(axis=1, keepdims=True)  # (N, 1)
    kept_features = np.hstack([(kept - kept.mean()) / 10, ((kept - kept.mean()) / 10) ** 2])
    surrogates = {
        "additive": x,
        "moving": np.hstack([x, x * motion]),
        "kept": np.hstack([x, kept_features]),
        "moving+kept": np.hstack([x, x * motion, kept_features]),
    }
    result = {"search_dir": str(args.search_dir), "episodes": int(x.shape[0]), "seeds": len(seeds),
              "alpha": ALPHA, "r2_loo": {}}
    for signal, y in outcomes.items():
        result["r2_loo"][signal] = {name: round(logo_r2(f, y, iteration), 4) for name, f in surrogates.items()}
    print(json.dumps(result["r2_loo"], indent=1))
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
