"""torch.compile of the policy's network against eager, on the same training steps (issue 28).

    python bench/compile_step.py [--policy act] [--preset cpu] [--steps 12] [--threads 1]

Two copies of one model (same seed, same synthetic batch of the preset's shapes) take the same optimizer steps,
eager and compiled, interleaved step by step (so both see the same load on the machine), each step seeded alike
with `torch.manual_seed(step)`. What is compiled is `policy.network` only: the loss's `.item()` calls stay
outside the graph (no graph break), and inductor's `fallback_random` makes dropout draw from torch's own
generator, so the compiled step draws the same dropout masks as the eager one and computes the same thing up to
floating-point reassociation. Reported: the first compiled step's time (the compilation), the median step of
each, their ratio, and the largest relative difference of the losses.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from pathlib import Path

import torch
from train_speed import build, synthetic_batch

from causal_act.cli.train import parse_override
from causal_act.policies.factory import policy_config
from causal_act.training.optim import make_optimizer
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions


def step(model, optimizer, batch, seed: int) -> tuple[float, float]:
    """One optimizer step; (seconds, loss)."""
    torch.manual_seed(seed)
    start = time.perf_counter()
    loss, metrics = model.compute_loss(batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return time.perf_counter() - start, metrics["loss"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default="act")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=12, help="timed steps of each, after two untimed ones")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", dest="overrides", type=parse_override, action="append", default=[],
                    metavar="KEY=VALUE", help="override a policy config field")
    ap.add_argument("--note", default="", help="what else ran on the machine, stored with the result")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    import torch._inductor.config as inductor_config

    inductor_config.fallback_random = True  # dropout from torch's generator: the eager step's masks
    torch.set_num_threads(args.threads)
    cfg = policy_config(args.policy, args.preset, dict(args.overrides))
    batch = synthetic_batch(cfg, cfg.batch_size)
    eager = build(args.policy, cfg, False)
    compiled = copy.deepcopy(eager)
    compiled.network = torch.compile(compiled.network, dynamic=False)
    opt_e, opt_c = make_optimizer(eager), make_optimizer(compiled)
    times_e, times_c, rel = [], [], []
    compile_s = None
    for i in range(args.steps + 2):
        tc, lc = step(compiled, opt_c, batch, i)
        te, le = step(eager, opt_e, batch, i)
        compile_s = round(tc, 1) if i == 0 else compile_s
        rel.append(abs(lc - le) / max(abs(le), 1e-12))
        if i >= 2:
            times_e.append(te)
            times_c.append(tc)
        print(f"step {i}: eager {te:.3f} s, compiled {tc:.3f} s, loss {le:.5f} / {lc:.5f}", flush=True)
    med_e, med_c = sorted(times_e)[len(times_e) // 2], sorted(times_c)[len(times_c) // 2]
    result = {"policy": args.policy, "preset": args.preset, "overrides": dict(args.overrides),
              "threads": args.threads, "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default (unset)"),
              "steps": args.steps, "compile_seconds": compile_s, "eager_s_per_step": round(med_e, 4),
              "compiled_s_per_step": round(med_c, 4), "speedup": round(med_e / med_c, 3),
              "max_relative_loss_difference": float(f"{max(rel):.2e}"), "note": args.note,
              "machine": machine_info(), "versions": package_versions()}
    print({k: v for k, v in result.items() if k not in ("machine", "versions")})
    write_json_atomic(args.out or Path(f"bench/results/compile_step_{args.policy}_{args.preset}.json"), result)


if __name__ == "__main__":
    main()
