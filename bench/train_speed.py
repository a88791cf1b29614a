"""Training throughput of an ACT configuration: plain fp32 eager against the fast paths, in one run.

    python bench/train_speed.py [--policy act] [--preset cpu] [--steps 12] [--threads N] [--compile] [--set KEY=VALUE]

`--set` changes config fields, e.g. the configuration LeRobot's ACT was measured at (REFERENCE.md):
`--set backbone_layer=layer4 --set n_vae_encoder_layers=4 --tag lerobot_config`.

Each variant builds the same model from the same seed and times optimizer steps (forward, backward, AdamW) on
synthetic batches of the preset's shapes, the variants interleaved step by step (medians, after two warm-up
steps). Also measured here: the FLOPs of one step (torch's FlopCounterMode) and this machine's fp32 / bf16 matmul
peak, so the share of peak is reported.
Run it alone: OMP_WAIT_POLICY=PASSIVE (right for several jobs sharing the cores) made one training 1.36x slower
here (bench/results/train_speed_cpu_omp_passive.json).
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

import torch

from causal_act.cli.train import parse_override
from causal_act.policies.factory import policy_config
from causal_act.training.speed import build_for_timing as build
from causal_act.training.speed import synthetic_batch, time_interleaved
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions


def step_flops(model, batch) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        loss, _ = model.compute_loss(batch)
        loss.backward()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops()


def matmul_peak(dtype, n: int = 1024, reps: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - start) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default="act")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (minutes of compilation)")
    ap.add_argument("--set", dest="overrides", type=parse_override, action="append", default=[],
                    metavar="KEY=VALUE", help="override a policy config field")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--tag", default=None, help="suffix of the result file name")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = policy_config(args.policy, args.preset, dict(args.overrides))
    batch = synthetic_batch(cfg, cfg.batch_size)
    peak32, peak16 = matmul_peak(torch.float32), matmul_peak(torch.bfloat16)
    reference = build(args.policy, cfg, False)
    flops = step_flops(reference, batch)
    variants = {"fp32 eager (baseline)": (build(args.policy, cfg, False), False, None),
                "fp32 + channels_last": (build(args.policy, cfg, True), False, None),
                "bf16 autocast + channels_last": (build(args.policy, cfg, True), True, None)}
    if args.compile:
        model = build(args.policy, cfg, False)
        variants["fp32 torch.compile"] = (model, False, torch.compile(model.compute_loss))
    seconds = time_interleaved(variants, batch, args.steps)
    rows = [{"variant": name, "s_per_step": round(sec, 3), "samples_per_s": round(cfg.batch_size / sec, 2),
             "share_of_peak": round(flops / sec / 1e9 / (peak16 if variants[name][1] else peak32), 3)}
            for name, sec in seconds.items()]
    base = rows[0]["samples_per_s"]
    for r in rows:
        r["speedup_vs_fp32_eager"] = round(r["samples_per_s"] / base, 2)
    result = {"preset": args.preset, "policy": args.policy, "batch_size": cfg.batch_size,
              "image_size": list(cfg.image_size), "gflop_per_step": round(flops / 1e9, 1),
              "matmul_peak_gflops": {"fp32": round(peak32, 1), "bf16": round(peak16, 1)},
              "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
              "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default (unset)"),
              "overrides": dict(args.overrides), "parameters": reference.num_parameters(),
              "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
              "rows": rows, "machine": machine_info(), "versions": package_versions()}
    tag = f"_{args.tag}" if args.tag else ""
    write_json_atomic(args.out or Path(f"bench/results/train_speed_{args.preset}{tag}.json"), result)
    print(f"GFLOP per step {result['gflop_per_step']}; matmul peak {result['matmul_peak_gflops']}")


if __name__ == "__main__":
    main()
