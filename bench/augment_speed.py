"""What the training-time image transforms cost a batch (issue 45: G's fine-tune step), against a baseline.

    .venv/bin/python bench/augment_speed.py --data DATA [--baseline REV] [--threads 1] [--repeats 30]

For the erasing and pasting of the study's rows that use them (`se`: erasing; `dp`: erasing + pasting; `dpbml`,
issue 45's G: erasing + every object pasted away from the cube's colours + brightness), times
`ImageErasing.__call__` on one batch of the preset's size cut from the demonstrations at DATA, for this tree's
`data/erasing.py` and for the one at git revision REV (the baseline, loaded from `git show`), interleaved
round by round in one process so both meet the same machine. Writes
bench/results/augment_speed_<cpu>.json with `rows` (recipe, ms a batch for each, the ratio).
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from causal_act.data import erasing as current  # noqa: E402
from causal_act.data.static_objects import find_static_objects  # noqa: E402
from causal_act.data.training_set import load_demonstrations, split_episodes  # noqa: E402
from causal_act.policies.factory import policy_config  # noqa: E402
from causal_act.policies.keys import OBS_IMAGE, OBS_QPOS  # noqa: E402
from causal_act.study.methods import MODELS, method_by_name  # noqa: E402
from causal_act.utils.io import write_json_atomic  # noqa: E402
from causal_act.utils.provenance import machine_info, package_versions  # noqa: E402

ROWS = ("se", "dp", "dpbml")  # the study's rows whose fine-tune transforms its images


def baseline_module(rev: str):
    """`causal_act.data.erasing` as it was at git revision ``rev``."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:src/causal_act/data/erasing.py"],
                            check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "erasing_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("erasing_baseline", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def row_config(alias: str, preset: str):
    model = MODELS[method_by_name(alias).model]
    cfg = policy_config(model.policy, preset)
    for key, value in model.overrides:
        setattr(cfg, key, value)
    return cfg


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True, help="recorded demonstrations (`causal-act record`)")
    p.add_argument("--baseline", default="23f18ad", help="git revision of the baseline erasing.py")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=30, help="batches timed for each, in interleaved rounds of 1")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    demos = load_demonstrations(args.data)
    train_eps, _ = split_episodes(len(demos))
    objects = find_static_objects(demos, train_eps)
    old = baseline_module(args.baseline)
    rows = []
    for alias in ROWS:
        cfg = row_config(alias, args.preset)
        frames = np.stack([demos.frame(train_eps[i % len(train_eps)], (37 * i) % len(demos.qpos[train_eps[0]]))
                           for i in range(cfg.batch_size)])
        batch = {OBS_IMAGE: torch.as_tensor(frames).permute(0, 3, 1, 2).contiguous(),  # (B, 3, H, W) uint8
                 OBS_QPOS: torch.zeros(cfg.batch_size, 14)}
        transforms = {"current": current.ImageErasing.for_policy(cfg, objects),
                      "baseline": old.ImageErasing.for_policy(cfg, objects)}
        times = {k: [] for k in transforms}
        for name, t in transforms.items():  # warm-up
            torch.manual_seed(0)
            t(batch)
        for r in range(args.repeats):
            for name, t in (transforms.items() if r % 2 == 0 else reversed(transforms.items())):
                torch.manual_seed(r)
                start = time.perf_counter()
                t(batch)
                times[name].append(time.perf_counter() - start)
        ms = {k: 1000 * statistics.median(v) for k, v in times.items()}
        rows.append({"recipe": alias, "batch": cfg.batch_size, "image_size": list(cfg.image_size),
                     "current_ms_per_batch": round(ms["current"], 2), "baseline_ms_per_batch": round(ms["baseline"], 2),
                     "baseline_over_current": round(ms["baseline"] / ms["current"], 2)})
        print(f"{alias:6s} current {ms['current']:6.1f} ms  baseline ({args.baseline}) {ms['baseline']:6.1f} ms  "
              f"-> {ms['baseline'] / ms['current']:.2f}x")
    machine = machine_info()
    out = args.out or ROOT / "bench" / "results" / \
        f"augment_speed_{machine['cpu'].split()[0].lower()}_{args.threads}t.json"
    write_json_atomic(out, {"baseline": args.baseline, "threads": args.threads, "repeats": args.repeats,
                            "data": str(args.data), "objects": objects.count, "compact": objects.compact(),
                            "rows": rows, "machine": machine, "packages": package_versions()})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
