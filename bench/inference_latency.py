"""Latency of one policy query (observation -> action chunk) per preset, through the evaluation's PolicyRunner.

    OMP_WAIT_POLICY=PASSIVE python bench/inference_latency.py [--presets cpu paper] [--queries 20] [--threads 1]

Real time at 50 Hz needs the amortized cost per control step under 20 ms: with chunk playback one query
serves `chunk_size` steps; with temporal ensembling the policy is queried every step. The models are freshly
initialized (latency does not depend on the weights); images are random uint8 frames of the preset's size.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from causal_act.evaluation.policy_runner import PolicyRunner
from causal_act.policies import keys as K
from causal_act.policies.factory import make_policy, policy_config
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions

CONTROL_PERIOD_MS = 20.0  # 50 Hz


def query_latency(policy: str, preset: str, queries: int) -> dict:
    cfg = policy_config(policy, preset)
    torch.manual_seed(0)
    model = make_policy(policy, cfg)
    model.set_normalization({k: {"mean": [0.0] * 14, "std": [1.0] * 14} for k in (K.OBS_QPOS, K.ACTION)})
    model.eval()
    graph = model.full_graph().numpy() if hasattr(model, "full_graph") else None
    runner = PolicyRunner(model, query_every=1, graph=graph)  # a query at every step: each call is timed
    rng = np.random.default_rng(0)
    h, w = cfg.image_size
    frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    times = []
    for t in range(queries + 2):
        qpos = rng.normal(size=14).astype(np.float32)
        start = time.perf_counter()
        runner.select_action(t, qpos, image_fn=lambda: frame)
        if t >= 2:  # two warm-up queries
            times.append(time.perf_counter() - start)
    ms = 1e3 * float(np.median(times))
    return {"policy": policy, "preset": preset, "image_size": list(cfg.image_size), "chunk_size": cfg.chunk_size,
            "parameters": model.num_parameters(), "ms_per_query": round(ms, 2),
            "ms_per_step_chunk_playback": round(ms / cfg.chunk_size, 3),
            "ms_per_step_temporal_ensembling": round(ms, 2),
            "real_time_chunk_playback": ms / cfg.chunk_size < CONTROL_PERIOD_MS,
            "real_time_temporal_ensembling": ms < CONTROL_PERIOD_MS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--policies", nargs="+", default=["act", "causal-act"])
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (evaluation workers use 1 each)")
    ap.add_argument("--out", type=Path, default=Path("bench/results/inference_latency.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for preset in args.presets:
        for policy in args.policies:
            rows.append(query_latency(policy, preset, args.queries))
            print(rows[-1], flush=True)
    write_json_atomic(args.out, {"threads": args.threads, "rows": rows, "machine": machine_info(),
                                 "versions": package_versions()})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
