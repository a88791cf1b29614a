"""Training-step cost of the cpu preset's candidates, in one run (docs/journal/cpu_preset.md, section 2).

    python bench/preset_candidates.py [--threads 1] [--steps 6]

Each candidate is the cpu-3k preset with some fields changed; each is built from the same seed and timed on a
synthetic batch of its shapes (forward, backward, fused AdamW, channels_last, fp32: what `causal-act train`
does on a CPU), after two warm-up steps; the median step is reported with the step's FLOPs. Writes
bench/results/preset_candidates.json. Run it alone: another job on the cores changes every row.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from train_speed import build, matmul_peak, step_flops, synthetic_batch

from causal_act.policies.factory import policy_config
from causal_act.training.optim import make_optimizer
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions

SMALL_TRANSFORMER = dict(hidden_dim=128, dim_feedforward=512, n_encoder_layers=2)
RESNET10_W32 = dict(backbone="resnet10", backbone_width=32)
CANDIDATES = {  # name -> changes to cpu-3k
    "cpu-3k": {},
    "resnet10-w32, hidden 128, chunk 100": {**RESNET10_W32, **SMALL_TRANSFORMER, "chunk_size": 100},
    "resnet10-w32, hidden 128, chunk 100, dropout 0": {**RESNET10_W32, **SMALL_TRANSFORMER, "dropout": 0.0},
    "resnet10-w32, hidden 128, chunk 50 (cpu)": {**RESNET10_W32, **SMALL_TRANSFORMER, "chunk_size": 50},
    "resnet10-w32, hidden 128, chunk 50, dropout 0": {**RESNET10_W32, **SMALL_TRANSFORMER, "chunk_size": 50,
                                                      "dropout": 0.0},
}


def median_step(model, batch, steps: int) -> float:
    optimizer = make_optimizer(model)
    times = []
    for i in range(steps + 2):
        start = time.perf_counter()
        loss, _ = model.compute_loss(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if i >= 2:
            times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--policy", default="act")
    ap.add_argument("--out", type=Path, default=Path("bench/results/preset_candidates.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    baseline = None
    for name, changes in CANDIDATES.items():
        cfg = policy_config(args.policy, "cpu-3k", changes)
        batch = synthetic_batch(cfg, cfg.batch_size)
        sec = median_step(build(args.policy, cfg, channels_last=True), batch, args.steps)
        baseline = baseline or sec
        model = build(args.policy, cfg, channels_last=False)
        rows.append({"candidate": name, "changes": changes, "parameters": model.num_parameters(),
                     "gflop_per_step": round(step_flops(model, batch) / 1e9, 1), "s_per_step": round(sec, 3),
                     "samples_per_s": round(cfg.batch_size / sec, 1), "speedup_vs_cpu_3k": round(baseline / sec, 2)})
        print(rows[-1], flush=True)
    print("| candidate | GFLOP / step | s / step | samples / s | vs cpu-3k |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['candidate']} | {r['gflop_per_step']} | {r['s_per_step']} | {r['samples_per_s']} | "
              f"{r['speedup_vs_cpu_3k']}x |")
    write_json_atomic(args.out, {"threads": args.threads, "policy": args.policy, "rows": rows,
                                 "fp32_matmul_gflops": round(matmul_peak(torch.float32), 1),
                                 "machine": machine_info(), "versions": package_versions()})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
