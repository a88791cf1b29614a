"""Policies on the shift suite's development split, development seeds (issues 44-45): where to look, not a result.

    .venv/bin/python bench/suite_dev.py --episodes 50                     # the shipped ACT and Causal-ACT
    .venv/bin/python bench/suite_dev.py --ckpt runs/x --graph best --name x --episodes 50

Each policy runs on the training scene and every shift of `suite-dev-*` on the same development seeds
(100,000 + i: paired across policies and shifts), one worker. Development data only: choices may be made on it
(issue 45's protocol); the final split is for the study's reported rows. Evaluations resume (rerun the command).
Writes bench/results/suite_dev_<names>.json (per policy and scene: transfer with its Wilson interval) and prints a
markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from causal_act.evaluation.evaluate import evaluate  # noqa: E402
from causal_act.evaluation.graphs import resolve_graphs  # noqa: E402
from causal_act.policies.loaded import load_policy  # noqa: E402
from causal_act.seeds import ID_SCENE, SEED_RANGES  # noqa: E402
from causal_act.sim.suite import SHIFTS, scene_name  # noqa: E402

SHIPPED = (("ACT", ROOT / "models" / "act-cpu", None), ("Causal-ACT", ROOT / "models" / "causal-act-cpu", "best"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", type=Path, nargs="*", default=None, help="checkpoints (default: the shipped two)")
    p.add_argument("--graph", nargs="*", default=None, help="one --graph spec per --ckpt ('none' for ACT)")
    p.add_argument("--name", nargs="*", default=None, help="one name per --ckpt")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--work", type=Path, default=Path("/tmp/suite_dev"))
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.ckpt:
        graphs = args.graph or ["none"] * len(args.ckpt)
        policies = [(n, c, None if g == "none" else g) for n, c, g in zip(args.name or [c.name for c in args.ckpt],
                                                                           args.ckpt, graphs)]
    else:
        policies = list(SHIPPED)
    seeds = range(SEED_RANGES["dev"][0], SEED_RANGES["dev"][0] + args.episodes)
    scenes = [(ID_SCENE, "training scene")] + [(scene_name("dev", s.name), s.family) for s in SHIFTS]
    results = {}
    for name, ckpt, graph in policies:
        loaded = load_policy(ckpt)
        g = resolve_graphs(graph, loaded)[0][1] if graph else None
        results[name] = {}
        for scene, family in scenes:
            start = time.perf_counter()
            summary = evaluate(loaded, scene, seeds, args.work / name / scene, workers=args.workers, videos=0,
                               graph=g, graph_name=graph, progress=False, why="suite dev split (bench)")
            t = summary["transferred"]
            results[name][scene] = {"family": family, "transfer": t["rate"], "wilson95": t["wilson95"],
                                    "n": summary["n"], "seconds": round(time.perf_counter() - start, 1)}
            print(f"{name:12s} {scene:34s} {t['rate']:.2f} [{t['wilson95'][0]:.2f}, {t['wilson95'][1]:.2f}]",
                  flush=True)
    names = list(results)
    lines = ["| scene | family | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for scene, family in scenes:
        cells = [f"{results[n][scene]['transfer']:.2f} [{results[n][scene]['wilson95'][0]:.2f}, "
                 f"{results[n][scene]['wilson95'][1]:.2f}]" for n in names]
        lines.append(f"| {scene} | {family} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    out = args.out or ROOT / "bench" / "results" / f"suite_dev_{'_'.join(n.lower() for n in names)}.json"
    out.write_text(json.dumps({"bench": "suite_dev", "seeds": [seeds.start, seeds.stop - 1],
                               "policies": {n: str(c) for n, c, _ in policies}, "results": results,
                               "table": table, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
                              indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
