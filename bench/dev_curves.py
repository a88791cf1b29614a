"""Learning curves on DEVELOPMENT seeds of the training scene, for several runs in one picture.

    python bench/dev_curves.py --run act_s0=runs/act_s0 --run causal_s0=runs/causal_s0 ... \
        [--episodes 50] [--graphs 3] [--out results/cpu_preset]

For every snapshot (RUN/snapshots/step_N) and the final weights (RUN/last) of each run: success on the same
development seeds of `distractors` (100000 + i, paired across runs and steps; `clean` is refused), the
training's validation loss at that step, and the hand-over error in radians: the mean absolute error of the
arm joints' predicted targets (grippers excluded) over the validation episodes' chunks that start in
[200, 300), where the left arm takes the cube, with z = 0 as at inference. A Causal-ACT run is evaluated under
N random graphs of its training distribution (`--graph random:N` of `causal-act eval`; the rates are the mean
over graphs) and its hand-over error under one random graph per sample. Writes OUT/<label>.json per run
(resumable: finished evaluations are kept; a run still training contributes its snapshots only, so the script
can follow trainings as they go) and OUT/learning_curves.png with all runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from learning_curve import checkpoints  # noqa: E402

from causal_act.data.training_set import ChunkSampler, load_demonstrations, split_episodes  # noqa: E402
from causal_act.evaluation.evaluate import combine_summaries, evaluate  # noqa: E402
from causal_act.evaluation.graphs import resolve_graphs  # noqa: E402
from causal_act.evaluation.stats import rate_with_interval  # noqa: E402
from causal_act.policies import keys as K  # noqa: E402
from causal_act.policies.checkpoint import load_checkpoint  # noqa: E402
from causal_act.policies.factory import takes_graph  # noqa: E402
from causal_act.policies.loaded import load_policy  # noqa: E402
from causal_act.seeds import seed_range  # noqa: E402
from causal_act.utils.io import read_jsonl, write_json_atomic  # noqa: E402

HANDOVER = (200, 300)  # chunk start times of the hand-over (the left arm re-aims at 235, closes by 282)
GRIPPERS = (6, 13)  # action indices of the two grippers (normalized 0..1, not radians)
RATES = ("touched", "lifted", "transferred")


@torch.no_grad()
def handover_error_rad(ckpt: Path, data: Path, every: int = 5, batch_size: int = 16) -> float:
    """Mean |predicted - demonstrated| joint target (rad) of the arm joints, hand-over chunks, z = 0."""
    model, config, _ = load_checkpoint(ckpt)
    demos = load_demonstrations(data)
    _, val_eps = split_episodes(len(demos))
    sampler = ChunkSampler(demos, val_eps, config.chunk_size, use_images=config.input_mode == "image",
                           use_cube_pose=config.input_mode == "oracle")
    indices = [(e, t) for e in val_eps for t in range(HANDOVER[0], HANDOVER[1], every)]
    causal = hasattr(model, "sample_graph")
    arm = [i for i in range(config.action_dim) if i not in GRIPPERS]
    total, count = 0.0, 0
    for i in range(0, len(indices), batch_size):
        batch = sampler.batch(indices[i : i + batch_size])
        mask = None
        if causal:  # one random graph per sample: the training distribution
            g = model.sample_graph(len(batch[K.OBS_QPOS]), generator=torch.Generator().manual_seed(i),
                                   sampling="per_sample")
            mask = model.expand_graph(g, batch_size=len(batch[K.OBS_QPOS]))
        obs = {k: v for k, v in batch.items() if k not in (K.ACTION, K.ACTION_IS_PAD)}
        pred = model.predict_chunk(obs, mask)  # (B, S, A), un-normalized, z = 0
        err = (pred - batch[K.ACTION]).abs()[..., arm]  # (B, S, arm joints)
        valid = ~batch[K.ACTION_IS_PAD]  # (B, S)
        total += float(err[valid].sum())
        count += int(valid.sum()) * len(arm)
    return total / count


def evaluate_point(ckpt: Path, run: Path, step: int, seeds: list[int], graphs: int, workers: int) -> dict:
    meta = json.loads((ckpt / "config.json").read_text())
    out = run / "dev_eval" / f"step_{step}"
    if not takes_graph(meta["policy_type"]):
        return evaluate(load_policy(ckpt), "distractors", seeds, out, workers=workers, videos=0, progress=False)
    policy = load_policy(ckpt)
    named = resolve_graphs(f"random:{graphs}", policy)
    summaries = [evaluate(policy, "distractors", seeds, out / name, workers=workers, videos=0, graph=g,
                          graph_name=name, progress=False) for name, g in named]
    combined = combine_summaries(summaries, [n for n, _ in named])
    # Pooled rates with a Wilson interval over all graph-episodes, beside the per-graph range.
    n = sum(s["n"] for s in summaries)
    result = {"n": n, "graphs": [name for name, _ in named]}
    for key in RATES:
        result[key] = {**rate_with_interval(sum(s[key]["successes"] for s in summaries), n),
                       "graph_min": combined[key]["min"], "graph_max": combined[key]["max"]}
    result["seconds_per_episode"] = float(np.mean([s["seconds_per_episode"] for s in summaries]))
    return result


def curve(label: str, run: Path, data: Path, seeds: list[int], graphs: int, workers: int, out: Path) -> dict:
    path = out / f"{label}.json"
    done = {p["step"]: p for p in json.loads(path.read_text())["points"]} if path.exists() else {}
    val = {r["step"]: r for r in read_jsonl(run / "metrics.jsonl") if "val_loss" in r}
    points = []
    finished = (run / "summary.json").exists()
    for step, ckpt in checkpoints(run):
        if ckpt.parent.name != "snapshots" and not finished:
            continue  # a run still training: its snapshots only (RUN/last moves on)
        if step in done:  # a snapshot, or the final weights of a finished run: both never change
            points.append(done[step])
            continue
        s = evaluate_point(ckpt, run, step, seeds, graphs, workers)
        p = {"step": step, "val_loss": val.get(step, {}).get("val_loss"), "val_l1": val.get(step, {}).get("val_l1"),
             "handover_rad": round(handover_error_rad(ckpt, data), 5),
             **{k: {f: s[k][f] for f in ("rate", "successes", "wilson95")} for k in RATES},
             "episodes": s["n"], "seconds_per_episode": s["seconds_per_episode"]}
        points.append(p)
        t = p["transferred"]
        print(f"{label} step {step:6d}: transfer {t['rate']:.2f} [{t['wilson95'][0]:.2f}, {t['wilson95'][1]:.2f}] "
              f"lifted {p['lifted']['rate']:.2f} touched {p['touched']['rate']:.2f} "
              f"val loss {p['val_loss']} hand-over {p['handover_rad']:.4f} rad", flush=True)
    run_info = json.loads((run / "run.json").read_text())
    summary_path = run / "summary.json"
    result = {"label": label, "run": str(run), "scene": "distractors", "seeds": [seeds[0], seeds[-1]],
              "random_graphs": graphs if run_info["train_config"]["policy"] != "act" else None,
              "points": points, "plan": run_info["plan"], "policy_config": run_info["policy_config"],
              "commit": run_info["commit"], "machine": run_info["machine"],
              "train_summary": json.loads(summary_path.read_text()) if summary_path.exists() else None}
    write_json_atomic(path, result)
    return result


def plot(results: list[dict], path: Path, episodes: int) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for r, color in zip(results, plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        steps = [p["step"] for p in r["points"]]
        for ax, key in zip(axes[:2], ("transferred", "lifted")):
            ax.plot(steps, [p[key]["rate"] for p in r["points"]], "o-", color=color, label=r["label"])
            ax.fill_between(steps, [p[key]["wilson95"][0] for p in r["points"]],
                            [p[key]["wilson95"][1] for p in r["points"]], color=color, alpha=0.12)
        axes[2].plot(steps, [p["handover_rad"] for p in r["points"]], "o-", color=color, label=r["label"])
    for ax, title in zip(axes, ("transfer", "lifted", "hand-over error (rad, validation episodes)")):
        ax.set_xlabel("training step")
        ax.set_title(title, fontsize=9)
    axes[0].set_ylabel(f"rate on {episodes} dev seeds of distractors")
    for ax in axes[:2]:
        ax.set_ylim(0, 1)
        ax.axhline(0.85, color="gray", lw=0.8, ls="--")
    axes[2].set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def table(results: list[dict]) -> str:
    """The points of every run as one markdown table (what docs/cpu_preset.md shows)."""
    lines = ["| run | step | val loss | hand-over error (rad) | touched | lifted | transfer [95% Wilson] |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        for i, p in enumerate(r["points"]):
            t = p["transferred"]
            val = f"{p['val_loss']:.3f}" if p.get("val_loss") is not None else ""
            lines.append(f"| {r['label'] if i == 0 else ''} | {p['step']} | {val} | {p['handover_rad']:.4f} | "
                         f"{p['touched']['rate']:.2f} | {p['lifted']['rate']:.2f} | "
                         f"{t['rate']:.2f} [{t['wilson95'][0]:.2f}, {t['wilson95'][1]:.2f}] |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, metavar="LABEL=RUN", help="a run folder and its label")
    ap.add_argument("--data", type=Path, default=None, help="the training dataset (default: the run's)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--graphs", type=int, default=3, help="random graphs per Causal-ACT point")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("results/cpu_preset"))
    ap.add_argument("--table-only", action="store_true",
                    help="evaluate nothing: redraw the picture and the table from OUT/<label>.json")
    args = ap.parse_args()
    dev_start = seed_range("dev")[0]
    seeds = list(range(dev_start, dev_start + args.episodes))
    results = []
    for item in args.run:
        label, _, run = item.partition("=")
        if args.table_only:
            results.append(json.loads((args.out / f"{label}.json").read_text()))
            continue
        run = Path(run)
        data = args.data or Path(json.loads((run / "run.json").read_text())["dataset"]["path"])
        results.append(curve(label, run, data, seeds, args.graphs, args.workers, args.out))
    plot(results, args.out / "learning_curves.png", args.episodes)
    (args.out / "learning_curves.md").write_text(table(results))
    print(f"wrote {args.out}/<label>.json, {args.out / 'learning_curves.png'} and learning_curves.md")


if __name__ == "__main__":
    main()
