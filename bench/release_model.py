"""Ship a trained run as a release model under models/NAME (issue 29): its best checkpoint, its searched graph
(Causal-ACT), its measured rates and a model card.

    python bench/release_model.py --run /work/runs/act_cpu_s0 --name act-cpu
    python bench/release_model.py --run /work/runs/causal_cpu_s0 --name causal-act-cpu --graph best

1. copies RUN/best/{config.json, model.safetensors} (and, with --graph best, RUN/graph_best.{npy,json} and the
   search's pictures) to models/NAME, refusing a model over 6.5 MB;
2. evaluates it with `causal-act eval` on 200 development seeds of `distractors` (100,000-100,199) and on the
   study's 200 paired final seeds (300,000-300,199) of `distractors` and `clean` (logged in
   results/ood_log.jsonl like every `clean` evaluation); evaluations resume (rerun the command);
3. writes models/NAME/README.md: the commit and command that trained it, the dataset's seeds, the machine, the
   rates with 95% Wilson intervals, and the files' checksums.
Evaluation folders go to --work (default /tmp/release/NAME), never into models/.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAX_BYTES = 6_500_000
RATES_FILE = "rates.json"
EVALS = (  # (label, scene, first seed, episodes)
    ("development, training scene", "distractors", 100_000, 200),
    ("final, training scene (ID)", "distractors", 300_000, 200),
    ("final, without distractors (OOD)", "clean", 300_000, 200),
)
GRAPH_FILES = ("graph_best.npy", "graph_best.json", "graph_view.png", "search_fit.png", "search_summary.json")


def copy_model(run: Path, dest: Path, graph: bool) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("config.json", "model.safetensors"):
        shutil.copy2(run / "best" / name, dest / name)
    if graph:
        for name in GRAPH_FILES:
            if (run / name).is_file():
                shutil.copy2(run / name, dest / name)
        if not (dest / "graph_best.npy").is_file():
            raise SystemExit(f"{run}/graph_best.npy is missing: run `causal-act search --ckpt {run}` first")
    size = sum(p.stat().st_size for p in dest.iterdir() if p.is_file())
    if size > MAX_BYTES:
        raise SystemExit(f"{dest} holds {size / 1e6:.1f} MB, over the {MAX_BYTES / 1e6:.1f} MB a shipped model may")


def evaluate(model: Path, work: Path, graph: bool) -> list[tuple[str, dict]]:
    results = []
    for label, scene, start, n in EVALS:
        out = work / f"{scene}_{start}_{n}"
        cmd = [sys.executable, "-m", "causal_act.cli.main", "eval", "--ckpt", str(model), "--scene", scene,
               "--episodes", str(n), "--seed-start", str(start), "--workers", "2", "--out", str(out),
               "--videos", "0", "--why", f"release model card of {model.name}"]
        if graph:
            cmd += ["--graph", "best"]
        subprocess.run(cmd, check=True, cwd=REPO)
        summary = out / "summary.json"
        if not summary.is_file():  # a graph evaluation writes one folder per graph
            summary = next(out.glob("*/summary.json"))
        results.append((label, json.loads(summary.read_text())))
    return results


def rate(entry: dict) -> str:
    lo, hi = entry["wilson95"]
    return f"{entry['rate']:.3f} [{lo:.2f}, {hi:.2f}]"


def model_card(name: str, run: Path, dest: Path, results: list[tuple[str, dict]], graph: bool) -> str:
    info = json.loads((run / "run.json").read_text())
    meta = json.loads((dest / "config.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    tc, ds, machine = info["train_config"], info["dataset"], info["machine"]
    command = ["causal-act", "train", "--data", "DATA", "--out", "RUN", "--policy", tc["policy"], "--preset",
               tc["preset"], "--seed", str(tc["seed"]), "--precision", info["plan"]["precision"]]
    for key, value in (tc.get("overrides") or {}).items():
        command += ["--set", f"{key}={value if isinstance(value, str) else json.dumps(value)}"]
    if tc.get("steps"):
        command += ["--steps", str(tc["steps"])]
    if tc.get("init_from"):
        command += ["--init-from", "SOURCE"]
    seeds = ds["seeds"]
    lines = [
        f"# {name}",
        "",
        f"A `{meta['policy_type']}` policy of the `{tc['preset']}` preset ({info['parameters'] / 1e6:.2f} M "
        f"parameters), trained on {ds['episodes']} scripted demonstrations of `{ds['scene']['name']}` (seeds "
        f"{seeds[0]}-{seeds[-1]}; "
        f"{len(ds['train_episodes'])} for training, {len(ds['val_episodes'])} for validation). A normal checkpoint "
        "folder: `causal-act eval --ckpt models/" + name + " --scene clean" + (" --graph best" if graph else "") + "`.",
        "",
        "## How it was trained",
        "",
        f"- commit `{(info.get('commit') or '?')[:12]}`, `{shlex.join(command)}` (DATA: `causal-act record --scene "
        f"{ds['scene']['name']} --episodes {ds['episodes']} --preset {tc['preset']}`)",
        f"- {summary['steps']} steps in {summary['train_seconds'] / 60:.1f} min; best validation loss "
        f"{summary['best_val_loss']:.4f} at step {summary['best_step']} (this checkpoint)",
        f"- machine: {machine.get('cpu')}, {machine.get('cores')} cores, CPU flags "
        f"{', '.join(machine.get('cpu_flags') or results[0][1]['machine'].get('cpu_flags') or ['not recorded'])}; "
        f"precision {info['plan']['precision']}, {tc.get('threads') or 'default'} thread(s)",
    ]
    if info.get("init_from"):
        source = info["init_from"]
        shipped = {p.parent.name: p.parent for p in (REPO / "models").glob("*/config.json")
                   if json.loads(p.read_text()).get("weights_sha256") == source.get("weights_sha256")}
        lines += [f"- SOURCE: {', '.join(f'`models/{n}`' for n in shipped) or '`' + source['path'] + '`'} "
                  f"(step {source.get('step')}, weights sha256 `{(source.get('weights_sha256') or '?')[:16]}`); "
                  f"zero-initialised: {', '.join(source.get('zeroed') or []) or 'none'}"]
    if graph:
        g = json.loads((dest / "graph_best.json").read_text())
        search = json.loads((dest / "search_summary.json").read_text()) if (dest / "search_summary.json").is_file() \
            else {}
        settings, diag = search.get("settings") or {}, search.get("diagnostics") or {}
        rule = (g.get("meta") or {}).get("rule") or settings.get("rule")
        lines += [f"- graph: `graph_best.npy` (rule `{rule}`), keeps {g.get('kept_fraction', float('nan')):.1%} of "
                  f"its bits, from a search in `distractors` (search seeds from 200,000; {diag.get('episodes')} "
                  f"episodes, {settings.get('graphs_per_iteration')} graphs an iteration, keep probability "
                  f"{settings.get('keep_probability')}; leave-one-seed-out R^2 "
                  f"{diag.get('r2_loo', float('nan')):.2f}); `graph_view.png`, `search_fit.png`"]
    lines += ["", "## Measured rates", "",
              "Transfer rate [95% Wilson interval], touched and lifted rates; one episode per seed.", "",
              "| seeds | scene | episodes | transfer | touched | lifted |", "|---|---|---|---|---|---|"]
    for label, s in results:
        lines.append(f"| {label} | `{s['scene']['name']}` | {s['n']} | {rate(s['transferred'])} | "
                     f"{s['touched']['rate']:.2f} | {s['lifted']['rate']:.2f} |")
    lines += ["", "## Files", "", "| file | bytes | sha256 |", "|---|---|---|"]
    for p in sorted(dest.iterdir()):
        if p.is_file() and p.name != "README.md":
            digest = subprocess.run(["sha256sum", str(p)], capture_output=True, text=True).stdout.split()[0]
            lines.append(f"| `{p.name}` | {p.stat().st_size:,} | `{digest[:16]}` |")
    lines += ["", "`config.json` carries the weights' full sha256; loading checks it.", ""]
    return "\n".join(lines)


def write_rates(dest: Path, results: list[tuple[str, dict]]) -> None:
    """models/NAME/rates.json: the card's rates, machine-readable (the quickstart prints them beside its own)."""
    rates = [{"label": label, "scene": s["scene"]["name"], "first_seed": s["seeds"]["first"], "episodes": s["n"],
              **{k: {"rate": s[k]["rate"], "wilson95": s[k]["wilson95"]} for k in ("touched", "lifted", "transferred")}}
             for label, s in results]
    (dest / RATES_FILE).write_text(json.dumps({"evaluations": rates}, indent=1) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True, help="a training run folder (RUN/best is shipped)")
    ap.add_argument("--name", required=True, help="the folder under models/")
    ap.add_argument("--graph", choices=("best",), default=None, help="ship RUN/graph_best.npy with it")
    ap.add_argument("--work", type=Path, default=None, help="evaluation folders (default /tmp/release/NAME)")
    args = ap.parse_args()
    dest = REPO / "models" / args.name
    copy_model(args.run, dest, graph=args.graph is not None)
    results = evaluate(dest, args.work or Path("/tmp/release") / args.name, graph=args.graph is not None)
    (dest / "README.md").write_text(model_card(args.name, args.run, dest, results, graph=args.graph is not None))
    write_rates(dest, results)
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
