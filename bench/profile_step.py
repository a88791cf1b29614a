"""Where a training step's time goes (issue 28's first lever): torch.profiler over a few cpu-preset steps.

    python bench/profile_step.py [--policy act] [--preset cpu] [--threads 1] [--steps 8]

Times forward + backward + AdamW on synthetic batches of the preset's shapes (bench/train_speed.py's), after two
warm-up steps, and groups the profiler's self CPU time by operator kind (convolution, normalization, matmul and
attention, element-wise, optimizer, other). Writes bench/results/profile_step_<policy>_<threads>t.json. Run it
on a quiet machine: any other job's share of the cores shows up as slower kernels.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile
from train_speed import build, synthetic_batch  # noqa: E402  (bench/ is the script's folder)

from causal_act.policies.factory import policy_config
from causal_act.training.optim import make_optimizer
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions

KINDS = (  # first match wins: (kind, substrings of the aten operator's name)
    ("convolution", ("conv", "mkldnn_convolution")),
    ("normalization", ("group_norm", "native_group_norm", "layer_norm", "batch_norm")),
    ("matmul / attention", ("addmm", "mm", "bmm", "matmul", "linear", "attention", "softmax", "baddbmm")),
    ("optimizer", ("_foreach", "adam", "lerp", "addcdiv", "addcmul")),
    ("dropout / random", ("dropout", "bernoulli", "rand", "normal")),
    ("element-wise", ("add", "mul", "relu", "gelu", "div", "sub", "exp", "abs", "sum", "mean", "clamp", "where",
                      "copy_", "fill_", "zero_", "threshold", "neg", "pow", "sqrt", "rsqrt")),
)


def kind_of(name: str) -> str:
    name = name.lower()
    for kind, keys in KINDS:
        if any(k in name for k in keys):
            return kind
    return "other"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="act")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = policy_config(args.policy, args.preset)
    batch = synthetic_batch(cfg, cfg.batch_size)
    model = build(args.policy, cfg, channels_last=True)  # the trainer's CPU default
    opt = make_optimizer(model)

    def step() -> None:
        loss, _ = model.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(2):
        step()
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.steps):
            step()
    wall = (time.perf_counter() - start) / args.steps
    by_kind: dict[str, float] = defaultdict(float)
    top = []
    for event in prof.key_averages():
        if not event.key.startswith("aten::"):
            continue
        by_kind[kind_of(event.key)] += event.self_cpu_time_total
        top.append((event.self_cpu_time_total, event.key, event.count))
    total = sum(by_kind.values())
    top.sort(reverse=True)
    result = {
        "policy": args.policy, "preset": args.preset, "threads": args.threads, "steps": args.steps,
        "s_per_step_profiled": round(wall, 4),
        "share_of_self_cpu_time": {k: round(v / total, 3) for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])},
        "ms_per_step": {k: round(v / 1e3 / args.steps, 1) for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])},
        "top_ops": [{"op": key, "ms_per_step": round(t / 1e3 / args.steps, 2), "calls_per_step": n // args.steps}
                    for t, key, n in top[:15]],
        "machine": machine_info(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "versions": package_versions(),
    }
    out = args.out or Path(__file__).parent / "results" / f"profile_step_{args.policy}_{args.threads}t.json"
    write_json_atomic(out, result)
    print(f"{wall:.3f} s a step (profiled); self CPU time by kind:")
    for k, share in result["share_of_self_cpu_time"].items():
        print(f"  {k:>20}: {share:.1%} ({result['ms_per_step'][k]} ms)")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
