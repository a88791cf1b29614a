"""Scripted-expert success rate per scene over many seeds (images off: they do not change the physics).

    python bench/expert_success.py [--seeds 100] [--scenes clean distractors randomized:0] [--workers 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from causal_act.evaluation.stats import wilson_interval
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions


def run_seed(scene: str, seed: int) -> tuple[int, int]:
    from causal_act.expert.scripted import ScriptedExpert
    from causal_act.sim import TransferCubeEnv

    global _CACHE
    if _CACHE.get("scene") != scene:
        _CACHE = {"scene": scene, "env": TransferCubeEnv(scene, cameras=()), "expert": ScriptedExpert()}
    env, expert = _CACHE["env"], _CACHE["expert"]
    _, info = env.reset(seed=seed)
    expert.reset(info["cube_pose"])
    for t in range(400):
        _, r, _, _, info = env.step(expert.select_action(t, env.cube_pose))
    return info["max_reward"], int(r)


_CACHE: dict = {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--scenes", nargs="+", default=["clean", "distractors", "randomized:0", "randomized:3",
                                                      "randomized:6", "randomized:inf"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("bench/results/expert_success.json"))
    args = ap.parse_args()
    rows = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for scene in args.scenes:
            start = time.perf_counter()
            seeds = range(args.seed_start, args.seed_start + args.seeds)
            results = pool.starmap(run_seed, [(scene, s) for s in seeds], chunksize=5)
            max_r = np.array([m for m, _ in results])
            final = np.array([f for _, f in results])
            k = int(np.sum(max_r == 4))
            lo, hi = wilson_interval(k, len(max_r))
            rows.append({
                "scene": scene, "seeds": [seeds.start, seeds.stop - 1], "success": k, "n": len(max_r),
                "rate": k / len(max_r), "wilson95": [round(lo, 3), round(hi, 3)],
                "holding_at_end": int(np.sum(final == 4)),
                "failed_seeds": [int(s) for s, m in zip(seeds, max_r) if m < 4],
                "seconds": round(time.perf_counter() - start, 1),
            })
            print(f"{scene:16s} reward 4 on {k}/{len(max_r)} seeds (95% CI {lo:.2f}-{hi:.2f}); "
                  f"still holding at the end {rows[-1]['holding_at_end']}; {rows[-1]['seconds']} s", flush=True)
    write_json_atomic(args.out, {"rows": rows, "machine": machine_info(), "versions": package_versions()})


if __name__ == "__main__":
    main()
