"""Learning curve of a training run on DEVELOPMENT seeds of the training scene (never the test scene).

    python bench/learning_curve.py --run runs/cpu_A --episodes 30 [--workers 2]

Evaluates every snapshot (RUN/snapshots/step_N) and the final weights (RUN/last) on the same development
seeds (100000 + i: paired across steps and across candidate presets), and writes
results/preset_selection/<run>.json and .png with in-distribution success and validation loss per step.
This is how the `cpu` preset is chosen.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from causal_act.evaluation.evaluate import evaluate  # noqa: E402
from causal_act.policies.loaded import load_policy  # noqa: E402
from causal_act.seeds import seed_range  # noqa: E402
from causal_act.utils.io import read_jsonl, write_json_atomic  # noqa: E402


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    found = []
    for d in sorted((run / "snapshots").glob("step_*")):
        found.append((int(d.name.split("_")[1]), d))
    last = json.loads((run / "last" / "config.json").read_text())["extra"]["step"]
    if last not in {s for s, _ in found}:
        found.append((last, run / "last"))
    return sorted(found)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--scene", default="distractors", help="the training scene (development seeds)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("results/preset_selection"))
    args = ap.parse_args()
    if args.scene == "clean":
        raise SystemExit("choices are made on the training scene, never on the clean test scene")

    dev_start = seed_range("dev")[0]
    seeds = list(range(dev_start, dev_start + args.episodes))
    val = {r["step"]: r["val_loss"] for r in read_jsonl(args.run / "metrics.jsonl") if "val_loss" in r}
    points = []
    for step, ckpt in checkpoints(args.run):
        summary = evaluate(load_policy(ckpt), args.scene, seeds, args.run / "dev_eval" / f"step_{step}",
                           workers=args.workers,
                           videos=1, progress=False)
        points.append({"step": step, "val_loss": val.get(step),
                       **{k: summary[k] for k in ("touched", "lifted", "transferred")},
                       "seconds_per_episode": summary["seconds_per_episode"]})
        t = summary["transferred"]
        print(f"step {step:6d}: transfer {t['rate']:.2f} [{t['wilson95'][0]:.2f}, {t['wilson95'][1]:.2f}] "
              f"lifted {summary['lifted']['rate']:.2f} touched {summary['touched']['rate']:.2f} "
              f"val loss {val.get(step)}", flush=True)
    run_info = json.loads((args.run / "run.json").read_text())
    summary_path = args.run / "summary.json"
    result = {"run": str(args.run), "scene": args.scene, "seeds": [seeds[0], seeds[-1]], "points": points,
              "plan": run_info["plan"], "policy_config": run_info["policy_config"],
              "commit": run_info["commit"], "machine": run_info["machine"],
              "train_summary": json.loads(summary_path.read_text()) if summary_path.exists() else None}
    name = args.run.name
    write_json_atomic(args.out / f"{name}.json", result)

    fig, ax = plt.subplots(figsize=(6, 3.6))
    steps = [p["step"] for p in points]
    for key, color in (("touched", "tab:gray"), ("lifted", "tab:blue"), ("transferred", "tab:green")):
        rates = [p[key]["rate"] for p in points]
        lo = [p[key]["wilson95"][0] for p in points]
        hi = [p[key]["wilson95"][1] for p in points]
        ax.plot(steps, rates, "o-", color=color, label=key)
        ax.fill_between(steps, lo, hi, color=color, alpha=0.15)
    ax.set_xlabel("training step")
    ax.set_ylabel(f"success on {args.episodes} dev seeds")
    ax.set_ylim(0, 1)
    ax.set_title(f"{name}: in-distribution ({args.scene}) learning curve", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / f"{name}.png", dpi=120)
    print(f"wrote {args.out / (name + '.json')} and .png")


if __name__ == "__main__":
    main()
