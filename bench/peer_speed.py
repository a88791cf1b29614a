"""Training throughput against the previous code and against LeRobot's ACT, in one run (issue 11, item 4).

    git worktree add /work/wt_c34a1f3 c34a1f3      # once: the previous code (cpu-3k)
    git worktree add /work/wt_3fb273c 3fb273c      # once: the code before issue 28's changes (cpu)
    python3 -m venv /work/lerobot-venv && /work/lerobot-venv/bin/pip install lerobot==0.4.4   # once, ~15 min
    .venv/bin/python bench/peer_speed.py --threads 2 --steps 10 --repeats 5

(if pip's cap in /etc/xdg/pip refuses LeRobot's torch < 2.11, prefix that one pip command with
PIP_CONFIG_FILE=/dev/null). Smoke check, seconds of work, result kept out of bench/results:
`.venv/bin/python bench/peer_speed.py --threads 1 --steps 1 --warmup 0 --repeats 1 --out /tmp/peer_speed_smoke.json`.
Run it on a quiet machine: every variant shares the cores with whatever else runs.

Samples/s of one training step (forward + loss, backward, AdamW step; fp32; batch 8; one synthetic batch) for:

| variant | code | configuration |
| --- | --- | --- |
| old-cpu-3k | c34a1f3 (its `cpu` = today's `cpu-3k`), as its fp32 trainer: contiguous, per-tensor AdamW | cpu-3k |
| main-cpu-3k | main, channels_last, AdamW as its trainer makes it (foreach) | cpu-3k |
| prev-cpu | 3fb273c (before issue 28's changes), as its trainer ran: channels_last, per-tensor AdamW | cpu |
| main-cpu | main, the `cpu` preset, channels_last (its trainer's choice on the Xeons measured) | cpu |
| main-cpu-contiguous | main, the `cpu` preset, contiguous (its trainer's choice on the AMD EPYC measured) | cpu |
| lerobot-cpu | LeRobot 0.4.4's ACTPolicy in its own venv (its torch), backbone of our shape | cpu |
| lerobot-cpu-3k | the same at cpu-3k | cpu-3k |
| main-cpu-lrtorch | control: main's code run by LeRobot's venv (its torch build), PYTHONPATH=src | cpu |
| main-cpu-contiguous-lrtorch | the same, contiguous (LeRobot's variant is contiguous) | cpu |

Each variant runs in its own subprocess (`bench/peer_speed_worker.py`) with the right interpreter and PYTHONPATH,
`--threads` torch threads, `--warmup` untimed steps, then `--steps` timed ones; a repeat is one such process per
variant, in the order above, and `--repeats` rounds interleave them (a, b, c, ..., a, b, c, ...) so that a slow
phase of the machine hits every variant. A repeat's figure is the median of its steps; the table shows the median
over repeats (and the range). Each round also measures the fp32 matmul peak (1024^3, this interpreter's torch, the
same threads); FLOPs of one step are counted once per variant (FlopCounterMode: matmuls and convolutions).

LeRobot at our configuration: dim_model = hidden_dim, n_heads, dim_feedforward, feedforward_activation,
n_encoder_layers, n_decoder_layers, n_vae_encoder_layers, latent_dim, kl_weight, dropout, pre_norm, chunk_size, lr /
lr_backbone / weight_decay map one to one; pretrained_backbone_weights=None (we train from scratch). LeRobot's ACT
always builds torchvision's `vision_backbone` to layer4 with FrozenBatchNorm2d, while ours ends at layer3 with
GroupNorm (and `cpu` is a ResNet-10 at width 32, not a torchvision name), so the worker replaces LeRobot's backbone
by the same torchvision-built ResNet ours is, ending at our layer, and rebuilds the 1x1 input projection for its
channels; the backbone's parameter count is checked equal to ours. What still differs is each code's own: LeRobot
gets normalised float images (its pre-processor's work is not timed), ours normalises its uint8 images inside the
step; LeRobot uses torch's default AdamW (no `fused`; per-tensor on a CPU), main its trainer's (`foreach=True`, the
same arithmetic, bench/optimizer_step.py); neither clips gradients (LeRobot's training script clips at norm 10, our
trainer does not); LeRobot's torch is its own (< 2.11), which the control variant main-cpu-lrtorch measures.
Parameters come out equal (1,412,462 at cpu, 8,707,470 at cpu-3k) and so do the convolution FLOPs; LeRobot's step
counts ~6% more GFLOP because its CVAE encoder's last layer computes every token, while ours computes only the CLS
token that is read (`n_out=1`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from causal_act.policies.act.configuration import ACTConfig, act_preset
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import git_commit, machine_info, package_versions

ROOT = Path(__file__).resolve().parents[1]
WORKER = ROOT / "bench" / "peer_speed_worker.py"
OLD_COMMIT = "c34a1f3"
PREV_COMMIT = "3fb273c"  # before issue 28's memory-format and optimizer changes (session 22)
VARIANTS = ("old-cpu-3k", "main-cpu-3k", "prev-cpu", "main-cpu", "main-cpu-contiguous", "lerobot-cpu",
            "lerobot-cpu-3k", "main-cpu-lrtorch", "main-cpu-contiguous-lrtorch")
# Ratios are taken against LeRobot at the same configuration.
PEER = {"cpu": "lerobot-cpu", "cpu-3k": "lerobot-cpu-3k"}


def variant_spec(name: str, args) -> dict:
    """(interpreter, PYTHONPATH, worker arguments, configuration name) of a variant."""
    main_src, old_src = str(ROOT / "src"), str(Path(args.worktree) / "src")
    specs = {
        "old-cpu-3k": dict(python=args.python, pythonpath=old_src, config="cpu-3k", code=f"commit {OLD_COMMIT}",
                           argv=["--impl", "causal_act", "--preset", "cpu", "--channels-last", "0"]),
        "main-cpu-3k": dict(python=args.python, pythonpath=main_src, config="cpu-3k", code="main",
                            argv=["--impl", "causal_act", "--preset", "cpu-3k", "--channels-last", "1"]),
        "prev-cpu": dict(python=args.python, pythonpath=str(Path(args.prev_worktree) / "src"), config="cpu",
                         code=f"commit {PREV_COMMIT}, as its trainer ran: channels_last, per-tensor AdamW",
                         argv=["--impl", "causal_act", "--preset", "cpu", "--channels-last", "1"]),
        "main-cpu": dict(python=args.python, pythonpath=main_src, config="cpu", code="main, channels_last",
                         argv=["--impl", "causal_act", "--preset", "cpu", "--channels-last", "1"]),
        "main-cpu-contiguous": dict(python=args.python, pythonpath=main_src, config="cpu", code="main, contiguous",
                                    argv=["--impl", "causal_act", "--preset", "cpu", "--channels-last", "0"]),
        "lerobot-cpu": dict(python=args.lerobot_python, pythonpath=main_src, config="cpu", code="lerobot 0.4.4",
                            argv=["--impl", "lerobot", "--config", json.dumps(act_preset("cpu").to_dict())]),
        "lerobot-cpu-3k": dict(python=args.lerobot_python, pythonpath=main_src, config="cpu-3k", code="lerobot 0.4.4",
                               argv=["--impl", "lerobot", "--config", json.dumps(act_preset("cpu-3k").to_dict())]),
        "main-cpu-lrtorch": dict(python=args.lerobot_python, pythonpath=main_src, config="cpu",
                                 code="main on LeRobot's venv",
                                 argv=["--impl", "causal_act", "--preset", "cpu", "--channels-last", "1"]),
        "main-cpu-contiguous-lrtorch": dict(python=args.lerobot_python, pythonpath=main_src, config="cpu",
                                            code="main on LeRobot's venv, contiguous",
                                            argv=["--impl", "causal_act", "--preset", "cpu", "--channels-last", "0"]),
    }
    return specs[name]


def run_worker(name: str, spec: dict, args, flops: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    if spec["pythonpath"]:
        env["PYTHONPATH"] = spec["pythonpath"]
    cmd = [spec["python"], str(WORKER), *spec["argv"], "--batch-size", str(args.batch_size), "--steps",
           str(args.steps), "--warmup", str(args.warmup), "--threads", str(args.threads)]
    cmd += ["--flops"] if flops else []
    proc = subprocess.run(cmd, env=env, cwd="/tmp", capture_output=True, text=True, timeout=args.timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("PEER_SPEED_RESULT ")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"{name} failed (exit {proc.returncode}):\n{' '.join(cmd)}\n{proc.stderr[-4000:]}")
    out = json.loads(lines[-1].split(" ", 1)[1])
    if "causal_act" in spec["argv"] and not out["code"].startswith(spec["pythonpath"]):
        raise SystemExit(f"{name} imported causal_act from {out['code']}, not {spec['pythonpath']}")
    return out


def matmul_peak(n: int = 1024, reps: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - start) / 1e9


def check(args) -> None:
    if "old-cpu-3k" in args.variants and not (Path(args.worktree) / "src" / "causal_act").is_dir():
        raise SystemExit(f"no checkout of {OLD_COMMIT} at {args.worktree}: git worktree add {args.worktree} "
                         f"{OLD_COMMIT}")
    if "prev-cpu" in args.variants and not (Path(args.prev_worktree) / "src" / "causal_act").is_dir():
        raise SystemExit(f"no checkout of {PREV_COMMIT} at {args.prev_worktree}: git worktree add "
                         f"{args.prev_worktree} {PREV_COMMIT}")
    if any(v.startswith("lerobot") or v.endswith("lrtorch") for v in args.variants) and not Path(
            args.lerobot_python).exists():
        raise SystemExit(f"no {args.lerobot_python}: python3 -m venv /work/lerobot-venv && "
                         "/work/lerobot-venv/bin/pip install lerobot==0.4.4")


def markdown(result: dict) -> str:
    lines = ["| variant | code | config | parameters | GFLOP/step | samples/s (median, range) | vs LeRobot, same "
             "config |",
             "| --- | --- | --- | --: | --: | --: | --: |"]
    for r in result["rows"]:
        ratio = "" if r["vs_lerobot"] is None else f"{r['vs_lerobot']:.2f}x"
        lines.append(f"| {r['variant']} | {r['code']} | {r['config']} | {r['parameters']:,} | {r['gflop_per_step']} | "
                     f"{r['samples_per_s']} ({r['samples_per_s_min']}-{r['samples_per_s_max']}) | {ratio} |")
    peak = result["matmul_peak_fp32_gflops"]
    lines.append(f"\nfp32 matmul peak {peak['median']} GFLOP/s (median of {len(peak['all'])}), "
                 f"{result['threads']} thread(s), batch {result['batch_size']}, {result['repeats']} interleaved "
                 f"repeats x {result['steps']} steps; {result['machine']['cpu']}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="torch threads of every variant (1 or 2 here)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per repeat")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps before them")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved rounds over the variants")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--worktree", default="/work/wt_c34a1f3", help=f"a checkout of {OLD_COMMIT}")
    ap.add_argument("--prev-worktree", default=f"/work/wt_{PREV_COMMIT}", help=f"a checkout of {PREV_COMMIT}")
    ap.add_argument("--python", default=sys.executable, help="interpreter of the causal_act variants")
    ap.add_argument("--lerobot-python", default="/work/lerobot-venv/bin/python")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds per worker process")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "peer_speed.json")
    args = ap.parse_args()
    check(args)
    torch.set_num_threads(args.threads)
    specs = {v: variant_spec(v, args) for v in args.variants}
    runs: dict[str, list[dict]] = {v: [] for v in args.variants}
    peaks = []
    for rep in range(args.repeats):
        peaks.append(matmul_peak())
        for v in args.variants:
            out = run_worker(v, specs[v], args, flops=rep == 0)
            runs[v].append(out)
            print(f"repeat {rep + 1}/{args.repeats} {v}: {args.batch_size / statistics.median(out['step_s']):.2f} "
                  f"samples/s", flush=True)
    peaks.append(matmul_peak())

    # The old code's `cpu` must be today's `cpu-3k` (the fields the old code lacks take their defaults).
    if "old-cpu-3k" in runs:
        old, new = runs["old-cpu-3k"][0]["config"], act_preset("cpu-3k").to_dict()
        defaults = ACTConfig(backbone_weights=None).to_dict()
        diff = {k: (old.get(k), new.get(k)) for k in set(old) | set(new)
                if old.get(k, defaults.get(k)) != new.get(k)}
        if diff:
            raise SystemExit(f"commit {OLD_COMMIT}'s cpu preset is not cpu-3k: {diff}")
    rows = []
    for v, outs in runs.items():
        per_repeat = [args.batch_size / statistics.median(o["step_s"]) for o in outs]
        first = outs[0]
        rows.append({"variant": v, "code": specs[v]["code"], "config": specs[v]["config"],
                     "parameters": first["parameters"], "backbone_parameters": first["backbone_parameters"],
                     "gflop_per_step": round(first["flops"] / 1e9, 2),
                     "samples_per_s": round(statistics.median(per_repeat), 2),
                     "samples_per_s_min": round(min(per_repeat), 2), "samples_per_s_max": round(max(per_repeat), 2),
                     "samples_per_s_per_repeat": [round(x, 3) for x in per_repeat],
                     "share_of_fp32_peak": round(first["flops"] / 1e9 * statistics.median(per_repeat)
                                                 / args.batch_size / statistics.median(peaks), 3),
                     "torch": first["torch"], "channels_last": first["channels_last"],
                     "optimizer": first["optimizer"], "imported_from": first["code"],
                     "executable": first["executable"], "build_s": first["build_s"],
                     "lerobot_config": first.get("lerobot_config")})
    by_name = {r["variant"]: r for r in rows}
    for r in rows:
        peer = by_name.get(PEER[r["config"]])
        r["vs_lerobot"] = round(r["samples_per_s"] / peer["samples_per_s"], 2) if peer else None
    for cfg in ("cpu", "cpu-3k"):  # the swapped-in backbone must be ours
        ours = [r for r in rows if r["config"] == cfg and not r["variant"].startswith("lerobot")]
        peer = by_name.get(PEER[cfg])
        if peer and ours and ours[0]["backbone_parameters"] != peer["backbone_parameters"]:
            raise SystemExit(f"LeRobot's backbone at {cfg} has {by_name[PEER[cfg]]['backbone_parameters']} "
                             f"parameters, ours {ours[0]['backbone_parameters']}")
    result = {"threads": args.threads, "batch_size": args.batch_size, "steps": args.steps, "warmup": args.warmup,
              "repeats": args.repeats, "precision": "fp32",
              "configs": {c: act_preset(c).to_dict() for c in ("cpu", "cpu-3k")},
              "matmul_peak_fp32_gflops": {"median": round(statistics.median(peaks), 1),
                                          "all": [round(p, 1) for p in peaks]},
              "rows": rows, "machine": machine_info(), "commit": git_commit(), "versions": package_versions(),
              "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default (unset)"),
              "raw": {v: [{"step_s": o["step_s"]} for o in outs] for v, outs in runs.items()}}
    write_json_atomic(args.out, result)
    print(markdown(result))
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
