"""The quickstart's wall time on the slowest machine kind the project meets, emulated here with a CPU quota.

    python bench/quickstart_slow_cpu.py [--kind "@ 2.00GHz"] [--stats min median]      # as root, from the root

Issue 29 bounds the whole `causal-act quickstart` at 10 minutes on 2 cores of the slowest kind (a Xeon @ 2.00 GHz,
AVX-512 without BF16), which is not always the machine at hand. That kind's speed is on record: every evaluation
writes its machine and its wall time a new episode into its summary, and results/ holds the ones run there (a
`cpu`-preset ACT, 2 workers, 50 development episodes of 400 steps and no video, 480 x 640 renders area-downsampled
to 120 x 160, a query every 50 steps: the work of the quickstart's part 1). This script

1. times the same evaluation here (models/act-cpu in `distractors`, development seeds from 100000, 2 workers);
2. for each reference speed of that kind (by default its fastest and its median recorded evaluation), caps this
   machine's CPU time with a cgroup CPU quota at 2 x (here / there) cores' worth, and records whether the
   capped evaluation's wall time an episode is at least the reference's;
3. runs the whole `causal-act quickstart` (both parts, default options) under that cap in a fresh folder, in an
   environment without MUJOCO_GL / PYOPENGL_PLATFORM as a newcomer's shell has, and times it and its parts.

A quota emulates throughput (CPU seconds a second), not the other kind's caches or instruction set; and the
references are evaluations of earlier commits with the same settings (any later speed-up of an episode makes
the emulation slower than the real machine would be, not faster). Results: bench/results/quickstart_slow_cpu.json.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import itertools
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
CAUSAL_ACT = str(Path(sys.executable).with_name("causal-act"))
REFERENCE_EPISODES, REFERENCE_WORKERS, REFERENCE_SEED = 50, 2, 100000
PERIOD_US = 100_000  # the quota's period: CFS's default
PART2_MARK = "part 2/2"  # the quickstart's line that starts its second part
CGROUP_V1, CGROUP_V2 = Path("/sys/fs/cgroup/cpu"), Path("/sys/fs/cgroup")
_groups = itertools.count()  # a new group each cap: an ended one may linger while its last processes exit


def reference_speeds(kind: str) -> list[dict]:
    """The recorded evaluations of machine `kind` (a substring of its CPU name) done like the reference one:
    2 workers, 50 episodes of 400 steps at the same image pipeline and query rule."""
    found = []
    for path in sorted(glob.glob(str(ROOT / "results" / "**" / "*.json"), recursive=True)):
        try:
            summary = json.loads(Path(path).read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(summary, dict) or kind not in str((summary.get("machine") or {}).get("cpu", "")):
            continue
        if (summary.get("workers"), summary.get("n"), summary.get("episode_steps")) != (
                REFERENCE_WORKERS, REFERENCE_EPISODES, 400) or not summary.get("wall_seconds_per_new_episode"):
            continue
        if summary.get("policy_type") != "act" or summary.get("videos"):  # ACT, and no film rendered
            continue
        if (summary.get("image_pipeline") or {}).get("render_size") != [480, 640] or (
                summary.get("query") or {}).get("query_every") != 50:
            continue
        found.append({"file": str(Path(path).relative_to(ROOT)), "created": summary.get("created"),
                      "commit": summary.get("commit"),
                      "wall_seconds_per_new_episode": summary["wall_seconds_per_new_episode"]})
    if not found:
        raise SystemExit(f"no evaluation of a machine whose CPU name holds {kind!r} (2 workers, 50 episodes) "
                         "in results/: nothing to emulate")
    return found


@contextlib.contextmanager
def cpu_quota(cpus: float | None):
    """A cgroup whose members share `cpus` cores' worth of CPU time (None: no cap); yields the function a child
    runs before its exec (Popen's preexec_fn) to join it, so that all it spawns is capped too. cgroup v1's cpu
    controller or cgroup v2's cpu.max; root only."""
    if cpus is None:
        yield None
        return
    quota = int(round(cpus * PERIOD_US))
    if (CGROUP_V1 / "cpu.cfs_quota_us").exists():
        group = CGROUP_V1 / f"causal_act_quota_{os.getpid()}_{next(_groups)}"
        limits = {"cpu.cfs_period_us": str(PERIOD_US), "cpu.cfs_quota_us": str(quota)}
    elif "cpu" in (CGROUP_V2 / "cgroup.controllers").read_text(errors="ignore").split():
        group = CGROUP_V2 / f"causal_act_quota_{os.getpid()}_{next(_groups)}"
        limits = {"cpu.max": f"{quota} {PERIOD_US}"}
    else:
        raise SystemExit("no cgroup CPU controller to write here (/sys/fs/cgroup/cpu or cgroup v2 with cpu): "
                         "a CPU quota needs one, and root")
    try:
        group.mkdir()
        for name, value in limits.items():
            (group / name).write_text(value)
    except OSError as err:
        raise SystemExit(f"cannot set a CPU quota in {group}: {err}") from err
    try:
        yield lambda: (group / "cgroup.procs").write_text(str(os.getpid()))
    finally:
        for _ in range(50):  # empty once its processes have ended
            try:
                group.rmdir()
                break
            except OSError:
                time.sleep(0.1)


def run_timed(cmd: list[str], cpus: float | None, log: Path, env: dict | None = None) -> dict:
    """Run `cmd` (its processes capped at `cpus` cores' worth), its output to `log`; wall time, CPU time of
    its processes, the time at which its output first held PART2_MARK."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with cpu_quota(cpus) as join, open(log, "wb") as sink:
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=ROOT,
                                preexec_fn=join)
        part2, tail = None, b""
        for chunk in iter(lambda: proc.stdout.read1(4096), b""):
            sink.write(chunk)
            tail = (tail + chunk)[-200:]
            if part2 is None and PART2_MARK.encode() in tail:
                part2 = time.perf_counter() - start
        status = proc.wait()
        wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if status != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {status}; its output: {log}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_seconds": round(wall, 1), "cpu_seconds": round(cpu, 1),
            "part2_started_at_seconds": None if part2 is None else round(part2, 1)}


def timed_evaluation(out: Path, cpus: float | None) -> dict:
    """The reference evaluation here (capped at `cpus` cores), from a fresh folder."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [CAUSAL_ACT, "eval", "--ckpt", "models/act-cpu", "--scene", "distractors", "--episodes",
           str(REFERENCE_EPISODES), "--seed-start", str(REFERENCE_SEED), "--workers", str(REFERENCE_WORKERS),
           "--videos", "0", "--out", str(out)]
    timing = run_timed(cmd, cpus, out.with_suffix(".log"))
    summary = json.loads((out / "summary.json").read_text())
    return {**timing, "wall_seconds_per_new_episode": summary["wall_seconds_per_new_episode"],
            "transferred": summary["transferred"]["rate"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", default="@ 2.00GHz", help="a substring of the emulated kind's CPU name")
    ap.add_argument("--stats", nargs="+", default=["min", "median"], choices=["min", "median", "max"],
                    help="which of its recorded speeds to emulate")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench/results/quickstart_slow_cpu.json")
    args = ap.parse_args()

    refs = reference_speeds(args.kind)
    speeds = [r["wall_seconds_per_new_episode"] for r in refs]
    work = args.work or Path(tempfile.mkdtemp(prefix="quickstart_slow_cpu_"))
    work.mkdir(parents=True, exist_ok=True)
    newcomer = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}

    here = timed_evaluation(work / "eval_here", None)
    print(f"here, uncapped: {here['wall_seconds_per_new_episode']:.3f} s a new episode "
          f"({REFERENCE_WORKERS} workers)", flush=True)
    result = {"kind": args.kind, "references": refs, "here_uncapped": here, "emulations": [],
              "quickstart_uncapped": None}
    quickstart = [CAUSAL_ACT, "quickstart"]
    result["quickstart_uncapped"] = run_timed(quickstart + ["--out", str(work / "qs_uncapped")], None,
                                              work / "qs_uncapped.log", env=newcomer)
    print(f"quickstart here, uncapped: {result['quickstart_uncapped']}", flush=True)
    for stat in args.stats:
        target = {"min": min, "median": statistics.median, "max": max}[stat](speeds)
        cpus = round(REFERENCE_WORKERS * here["wall_seconds_per_new_episode"] / target, 3)
        capped = timed_evaluation(work / f"eval_{stat}", cpus)
        qs = run_timed(quickstart + ["--out", str(work / f"qs_{stat}")], cpus, work / f"qs_{stat}.log",
                       env=newcomer)
        row = {"reference": stat, "reference_seconds_per_episode": target, "quota_cores": cpus,
               "capped_evaluation": capped, "quickstart": qs,
               "within_10_minutes": qs["wall_seconds"] <= 600,
               "capped_at_least_as_slow": capped["wall_seconds_per_new_episode"] >= target}
        result["emulations"].append(row)
        print(f"{stat}: {target:.3f} s an episode there -> {cpus} cores here; capped evaluation "
              f"{capped['wall_seconds_per_new_episode']:.3f} s an episode; quickstart {qs}", flush=True)
        write_json_atomic(args.out, {**result, **provenance()})  # each emulation as it comes
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
