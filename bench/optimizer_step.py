"""AdamW's per-tensor loop (torch's CPU default) against its foreach path on the cpu preset's parameters (issue 28).

    python bench/optimizer_step.py [--policy act] [--preset cpu] [--steps 12] [--threads 1]

Two copies of one model (same seed, same synthetic batch) take the same training steps, each with its own AdamW:
torch's default loop and `foreach=True`, interleaved step by step; only `optimizer.step()` is timed (medians
after two warm-up steps). Also checked: the two copies' weights after the last step, which must be equal bit for
bit for foreach to be the same computation (the trainer's choice rests on that; fused AdamW is not: other
arithmetic). Writes bench/results/optimizer_step_<policy>_<preset>.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from train_speed import build, synthetic_batch

from causal_act.policies.factory import policy_config
from causal_act.training.optim import optim_param_groups
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions


def adamw(model, foreach: bool | None) -> torch.optim.AdamW:
    c = model.config
    return torch.optim.AdamW(optim_param_groups(model), lr=c.lr, betas=c.betas, weight_decay=c.weight_decay,
                             foreach=foreach)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default="act")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = policy_config(args.policy, args.preset, {})
    batch = synthetic_batch(cfg, cfg.batch_size)
    variants = {"loop (torch's CPU default)": None, "foreach": True}
    models = {name: build(args.policy, cfg, False) for name in variants}
    optimizers = {name: adamw(models[name], foreach) for name, foreach in variants.items()}
    times = {name: [] for name in variants}
    for i in range(args.steps + 2):
        for name in variants:
            model, optimizer = models[name], optimizers[name]
            torch.manual_seed(i)
            loss, _ = model.compute_loss(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            start = time.perf_counter()
            optimizer.step()
            if i >= 2:
                times[name].append(time.perf_counter() - start)
    a, b = (dict(models[name].named_parameters()) for name in variants)
    median = {name: sorted(t)[len(t) // 2] for name, t in times.items()}
    loop_ms, foreach_ms = (round(median[name] * 1e3, 2) for name in variants)
    result = {"policy": args.policy, "preset": args.preset, "threads": args.threads, "steps": args.steps,
              "parameter_tensors": len(a), "ms_per_optimizer_step": {"loop": loop_ms, "foreach": foreach_ms},
              "speedup": round(loop_ms / foreach_ms, 2),
              "bit_identical_weights": all(torch.equal(a[k], b[k]) for k in a),
              "machine": machine_info(), "versions": package_versions()}
    print({k: v for k, v in result.items() if k not in ("machine", "versions")})
    write_json_atomic(args.out or Path(f"bench/results/optimizer_step_{args.policy}_{args.preset}.json"), result)


if __name__ == "__main__":
    main()
