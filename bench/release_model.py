"""Ship a trained run as a release model under models/NAME (issue 29): its best checkpoint, its searched graph
(Causal-ACT), its measured rates and a model card.

    python bench/release_model.py --run /work/runs/act_cpu_s0 --name act-cpu
    python bench/release_model.py --run /work/runs/causal_cpu_s0 --name causal-act-cpu --graph best

1. copies RUN/best/{config.json, model.safetensors} (and, with --graph best, RUN/graph_best.{npy,json} and the
   search's pictures) to models/NAME, refusing a model over 6.5 MB;
2. evaluates it with `causal-act eval` on 200 development seeds of `distractors` (100,000-100,199) and on the
   study's 200 paired final seeds (300,000-300,199) of `distractors` and `clean` (logged in
   results/ood_log.jsonl like every `clean` evaluation); evaluations resume (rerun the command);
3. writes models/NAME/README.md and rates.json (`causal_act.evaluation.model_card`, shared with `causal-act
   robust`): the commit and command that trained it, the dataset's seeds, the machine, the
   rates with 95% Wilson intervals, and the files' checksums.
Evaluation folders go to --work (default /tmp/release/NAME), never into models/.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from causal_act.evaluation.model_card import model_card, write_rates

REPO = Path(__file__).resolve().parents[1]
MAX_BYTES = 6_500_000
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
    (dest / "README.md").write_text(model_card(args.name, args.run, dest, results, graph=args.graph is not None,
                                               models_dir=REPO / "models"))
    write_rates(dest, results)
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
