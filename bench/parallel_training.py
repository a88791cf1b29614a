"""Two one-thread trainings at once against one two-thread training: which gets more samples/s out of the cores?

    python bench/parallel_training.py [--preset cpu] [--steps 10]

Each layout runs real optimizer steps of the preset's model (bf16 autocast + channels_last where the CPU has
AVX-512, fp32 otherwise, as `--precision auto` picks) on synthetic batches (`train_speed.py`'s), in fresh
processes: one process with all cores' threads, or one process per core with one thread each, under OpenMP's
default wait policy and under OMP_WAIT_POLICY=PASSIVE (what the study runner sets for parallel jobs). After
warm-up the processes wait at a barrier, so they time the same stretch. Reported: aggregate samples/s and
each process's. Writes bench/results/parallel_training_<preset>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def worker(args) -> None:
    import torch

    sys.path.insert(0, str(HERE))
    from train_speed import build, synthetic_batch  # noqa: E402

    from causal_act.policies.factory import policy_config
    from causal_act.study.config import study_precision
    from causal_act.training.optim import make_optimizer
    from causal_act.training.trainer import resolve_precision

    torch.set_num_threads(args.threads)
    cfg = policy_config("act", args.preset, {})
    # What the study trains at (fp32 for the cpu presets): auto's matmul probe alone would say bf16 on AMX, where
    # the cpu preset's step is slower in bf16 (bench/results/train_speed_cpu_amx.json).
    precision = study_precision(args.preset)
    bf16 = (resolve_precision("auto")[0] if precision == "auto" else precision) == "bf16"
    model = build("act", cfg, channels_last=bf16)
    opt = make_optimizer(model)
    batch = synthetic_batch(cfg, cfg.batch_size)

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss, _ = model.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(2):  # warm-up
        step()
    barrier = Path(args.barrier)
    (barrier / f"ready_{os.getpid()}").touch()
    while len(list(barrier.glob("ready_*"))) < args.procs:
        time.sleep(0.01)
    start = time.perf_counter()
    for _ in range(args.steps):
        step()
    wall = time.perf_counter() - start
    print(json.dumps({"threads": args.threads, "steps": args.steps, "wall_s": round(wall, 2),
                      "samples_per_s": round(args.steps * cfg.batch_size / wall, 2), "bf16": bf16}))


def run_layout(preset: str, procs: int, threads: int, steps: int, passive: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    with tempfile.TemporaryDirectory() as barrier:
        cmd = [sys.executable, __file__, "--worker", "--preset", preset, "--threads", str(threads),
               "--steps", str(steps), "--procs", str(procs), "--barrier", barrier]
        children = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) for _ in range(procs)]
        outs = [json.loads(c.communicate()[0].strip().splitlines()[-1]) for c in children]
    return {"processes": procs, "threads_each": threads, "omp_wait_policy": "PASSIVE" if passive else "default",
            "aggregate_samples_per_s": round(sum(o["samples_per_s"] for o in outs), 2),
            "per_process": [o["samples_per_s"] for o in outs]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--procs", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--barrier", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args)

    from causal_act.utils.io import write_json_atomic
    from causal_act.utils.provenance import machine_info, package_versions

    cores = os.cpu_count() or 1
    layouts = [(1, cores, False), (cores, 1, True), (cores, 1, False), (1, cores, False)]  # baseline again last
    rows = []
    for procs, threads, passive in layouts:
        rows.append(run_layout(args.preset, procs, threads, args.steps, passive))
        print(rows[-1], flush=True)
    base = (rows[0]["aggregate_samples_per_s"] + rows[-1]["aggregate_samples_per_s"]) / 2  # host drift
    for r in rows:
        r["vs_one_job"] = round(r["aggregate_samples_per_s"] / base, 2)
    result = {"preset": args.preset, "cores": cores, "steps": args.steps, "rows": rows,
              "machine": machine_info(), "versions": package_versions()}
    out = HERE / "results" / f"parallel_training_{args.preset}.json"
    write_json_atomic(out, result)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
