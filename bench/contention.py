"""A training step beside other busy processes: the default thread choice against every fixed one (issue 49).

    .venv/bin/python bench/contention.py                          # about 10-15 minutes; a quiet machine
    .venv/bin/python bench/contention.py --steps 20 --cases idle --out /tmp/contention_smoke.json   # smoke
    .venv/bin/python bench/contention.py --steps 250 --repeats 3 --out OUT.json --resume  # the cases OUT lacks

For each case (nothing else running; 1 or 2 busy loops at nice 0; the same at nice 19; a second training at
today's default threads, at nice 0 and 19) it runs `causal-act train --policy act --preset cpu --steps N` on a
small recorded dataset as a user would, once per configuration, in turn:

| config | what it is |
|---|---|
| default | no `--threads`: threads and OpenMP waiting chosen from what the machine gives (utils/cpu_share.py) |
| 1-spin, 2-spin | `--threads 1` / `2`, OpenMP's own waiting (2-spin is the previous default: torch's threads = cores) |
| 1-passive, 2-passive | the same with OMP_WAIT_POLICY=PASSIVE |

A configuration's figure is the median seconds a step over the training's logged windows after the first
(metrics.jsonl: batch / samples_per_s of each 10-step window), and with `--repeats R` the median over R interleaved
rounds, each starting one configuration later than the one before (no configuration always runs first, just
after the case's competitors started or the previous configuration ended); one run of a configuration varies by
up to 1.7x on a shared VM (bench/results/contention_epyc_avx512_r3.json): use R >= 3 and long runs to compare
within 1.25x.
The best fixed choice is the fastest of the four;
the targets: default within 1.25x of it in every case, and never over 1.05x the previous default (2-spin) with
nothing else running. Writes `bench/results/contention_<host>.json` with `rows` (case, default_s_per_step,
best_s_per_step, best_config, previous_default_s_per_step, every config's figure, the threads the default chose).
Run it alone: every case's competitors are started by the script. It writes OUT after every case; `--resume`
keeps the cases OUT holds (measured with the same steps, repeats and CPU) and runs the others.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "causal_act.cli.main"]
PASSIVE = {"OMP_WAIT_POLICY": "PASSIVE"}
CONFIGS = {"default": (None, {}), "1-spin": (1, {}), "2-spin": (2, {}), "1-passive": (1, PASSIVE),
           "2-passive": (2, PASSIVE)}
FIXED = ("1-spin", "2-spin", "1-passive", "2-passive")
PREVIOUS_DEFAULT = "2-spin"
CASES = {  # name: [(kind, nice)]
    "idle": [], "1 busy, nice 0": [("loop", 0)], "1 busy, nice 19": [("loop", 19)],
    "2 busy, nice 0": [("loop", 0), ("loop", 0)], "2 busy, nice 19": [("loop", 19), ("loop", 19)],
    "a second training, nice 0": [("train", 0)], "a second training, nice 19": [("train", 19)],
}
SPIN = "import time\nend = time.time() + 3600\nwhile time.time() < end: pass\n"


def _env(extra: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env["PYTHONPATH"] = str(ROOT / "src")
    return {**env, **extra}


def _competitor(kind: str, nice: int, data: Path, work: Path) -> subprocess.Popen:
    if kind == "loop":
        cmd = [sys.executable, "-c", SPIN]
    else:  # a second user's training at the previous default (torch's threads = cores, spinning)
        cmd = [*CLI, "train", "--data", str(data), "--out", str(work / f"competitor_{time.time_ns()}"), "--policy",
               "act", "--preset", "cpu", "--steps", "100000", "--val-every", "100000", "--ckpt-every", "100000",
               "--threads", str(os.cpu_count() or 1)]
    return subprocess.Popen(cmd, env=_env({}), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=lambda: os.nice(nice))


def _train(config: str, data: Path, work: Path, steps: int) -> dict:
    threads, extra = CONFIGS[config]
    out = work / f"run_{config}_{time.time_ns()}"
    cmd = [*CLI, "train", "--data", str(data), "--out", str(out), "--policy", "act", "--preset", "cpu",
           "--steps", str(steps), "--val-every", str(10 * steps), "--ckpt-every", str(10 * steps)]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    proc = subprocess.run(cmd, env=_env(extra), capture_output=True, text=True, cwd=work)
    if proc.returncode != 0:
        raise RuntimeError(f"{config}: {proc.stderr[-2000:]}")
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    windows = [r for r in lines if "samples_per_s" in r][1:]  # the first window warms up
    batch = json.loads((out / "run.json").read_text())["policy_config"]["batch_size"]
    chosen = re.search(r"threads: (\d+) \((\w+) OpenMP waiting\)", proc.stderr + proc.stdout)
    changes = [r for r in lines if "threads" in r and "from" in r]
    return {"s_per_step": statistics.median(batch / r["samples_per_s"] for r in windows),
            "chose": {"threads": int(chosen[1]), "waiting": chosen[2]} if chosen else None, "changes": changes}


def _dataset(work: Path) -> Path:
    data = work / "data"
    cmd = [*CLI, "record", "--scene", "distractors", "--episodes", "4", "--preset", "cpu", "--out", str(data),
           "--workers", "2"]
    subprocess.run(cmd, env=_env({}), check=True, capture_output=True)
    return data


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--repeats", type=int, default=1, help="interleaved rounds over the configs; the median counts")
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--data", type=Path, default=None, help="a recorded dataset (default: record 4 episodes)")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--resume", action="store_true",
                   help="keep the cases OUT already holds (same steps, repeats and CPU) and run the others")
    args = p.parse_args(argv)
    host = platform.node() or "host"
    out = args.out or ROOT / "bench" / "results" / f"contention_{_cpu_tag()}.json"
    rows = _resumed_rows(out, args) if args.resume else []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        data = args.data or _dataset(work)
        for case in [c for c in args.cases if c not in {r["case"] for r in rows}]:
            competitors = [_competitor(kind, nice, data, work) for kind, nice in CASES[case]]
            try:
                time.sleep(8 if any(k == "train" for k, _ in CASES[case]) else 1)  # a training loads first
                runs = {config: [] for config in CONFIGS}
                for r in range(args.repeats):  # interleaved: a slow phase of the machine hits every config ...
                    order = list(CONFIGS)[r % len(CONFIGS):] + list(CONFIGS)[:r % len(CONFIGS)]  # ... each first once
                    for config in order:
                        runs[config].append(_train(config, data, work, args.steps))
                results = {c: {**r[-1], "s_per_step": statistics.median(x["s_per_step"] for x in r),
                               "repeats": [round(x["s_per_step"], 4) for x in r]} for c, r in runs.items()}
            finally:
                for c in competitors:
                    c.kill()
                    c.wait()
            fixed = {c: results[c]["s_per_step"] for c in FIXED}
            best = min(fixed, key=fixed.get)
            row = {"case": case, "default_s_per_step": round(results["default"]["s_per_step"], 4),
                   "best_s_per_step": round(fixed[best], 4), "best_config": best,
                   "previous_default_s_per_step": round(fixed[PREVIOUS_DEFAULT], 4),
                   "default_over_best": round(results["default"]["s_per_step"] / fixed[best], 3),
                   "default_over_previous": round(results["default"]["s_per_step"] / fixed[PREVIOUS_DEFAULT], 3),
                   "default_chose": results["default"]["chose"], "default_changes": results["default"]["changes"],
                   "configs": {c: round(r["s_per_step"], 4) for c, r in results.items()},
                   "repeats": {c: r["repeats"] for c, r in results.items()}}
            rows.append({**row, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
            print(json.dumps(row), flush=True)
            _write(out, host, args, rows)  # after every case: a run cut short keeps what it measured (--resume)
    _write(out, host, args, rows)
    print(f"wrote {out}")
    return 0


def _write(out: Path, host: str, args, rows: list[dict]) -> None:
    result = {"bench": "contention", "host": host, "cpu": _cpu_name(), "cpu_tag": _cpu_tag(), "cores": os.cpu_count(),
              "steps": args.steps, "repeats": args.repeats, "complete": set(CASES) <= {r["case"] for r in rows},
              "rows": rows, "targets": {"default_over_best_max": 1.25, "idle_default_over_previous_max": 1.05},
              "met": {"default_within_1.25x_of_best": all(r["default_over_best"] <= 1.25 for r in rows),
                      "idle_not_slower_than_previous": all(r["default_over_previous"] <= 1.05 for r in rows
                                                           if r["case"] == "idle")},
              "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    tmp.replace(out)


def _resumed_rows(out: Path, args) -> list[dict]:
    """The rows of an earlier run at OUT, if it measured the same way on the same CPU (else a clear error)."""
    if not out.exists():
        return []
    try:
        earlier = json.loads(out.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"--resume: {out} is not a contention result ({e})") from e
    theirs = {k: earlier.get(k) for k in ("steps", "repeats", "cpu", "cpu_tag", "cores")}
    ours = {"steps": args.steps, "repeats": args.repeats, "cpu": _cpu_name(), "cpu_tag": _cpu_tag(),
            "cores": os.cpu_count()}
    if theirs != ours:
        raise SystemExit(f"--resume: {out} was measured with {theirs}, this run would be {ours}: "
                         "use another --out or the same settings")
    return list(earlier["rows"])


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _cpu_tag() -> str:
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    vendor = "epyc" if "EPYC" in flags else "xeon" if "Xeon" in flags else "cpu"
    return f"{vendor}_{'avx512' if 'avx512f' in flags else 'avx2'}"


if __name__ == "__main__":
    raise SystemExit(main())
