"""The shipped models as ONNX files: onnxruntime's chunks against torch's on recorded frames, and a query's latency
on the CPU in both (issue 47, item 6).

    pip install 'causal-act[onnx]'
    python bench/onnx_export.py --data data/distractors_120x160 [--queries 200] [--threads 1]

For each model of models/ (Causal-ACT under its searched graph, ACT) it exports `causal-act export --format
onnx`, takes every 20th frame (and its joint state) of the recording's episodes, and compares the chunks of
onnxruntime and torch on them (max and mean |difference|, in the actions' units: radians and gripper fraction).
Latency: one query (state + image -> chunk) at batch 1, `--threads` intra-op threads in both, the median and
90th percentile over `--queries` queries after 10 warm-up queries, alternating the two so that a load change on
the machine hits both alike. Then `causal-act eval --ckpt X.onnx` and `causal-act eval` of the checkpoint on the
same `--eval-episodes` seeds of `distractors` (from 300000): the rates, and the seeds on which they agree. The
result goes to bench/results/onnx_export.json, with the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from causal_act.data.hdf5 import episode_files, read_episode
from causal_act.evaluation.graphs import resolve_graphs
from causal_act.interop.exports import export_onnx
from causal_act.interop.onnx import IMAGE_INPUT, OUTPUT, STATE_INPUT, session, torch_chunk
from causal_act.policies.loaded import load_policy
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import git_commit, machine_info, package_versions

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"causal-act-cpu": "best", "act-cpu": None}
EVERY = 20


def recorded_inputs(data: Path, every: int = EVERY) -> dict[str, np.ndarray]:
    states, images = [], []
    for path in episode_files(data):
        ep = read_episode(path)
        for t in range(0, ep.num_steps, every):
            states.append(ep.qpos[t].astype(np.float32))
            images.append(ep.images["top"][t].transpose(2, 0, 1))
    return {STATE_INPUT: np.stack(states), IMAGE_INPUT: np.ascontiguousarray(np.stack(images))}


def latency(torch_fn, onnx_fn, queries: int) -> dict:
    for _ in range(10):
        torch_fn(), onnx_fn()
    times = {"torch": [], "onnxruntime": []}
    for _ in range(queries):
        for name, fn in (("torch", torch_fn), ("onnxruntime", onnx_fn)):
            start = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - start) * 1e3)
    out = {name: {"median_ms": round(float(np.median(t)), 3), "p90_ms": round(float(np.percentile(t, 90)), 3),
                  "min_ms": round(float(np.min(t)), 3)} for name, t in times.items()}
    out["speedup_median"] = round(out["torch"]["median_ms"] / out["onnxruntime"]["median_ms"], 3)
    return out


def eval_pair(ckpt: Path, onnx_file: Path, graph: str | None, episodes: int, out: Path) -> dict:
    """`causal-act eval` of the ONNX file and of the checkpoint, same seeds: the rates and the agreeing seeds."""
    from causal_act.cli.main import main as cli

    runs = {}
    for tool, path, g in (("onnxruntime", onnx_file, None), ("torch", ckpt, graph)):
        argv = ["eval", "--ckpt", str(path), "--scene", "distractors", "--episodes", str(episodes), "--workers", "1",
                "--videos", "0", "--out", str(out / tool)] + (["--graph", g] if g else [])
        start = time.perf_counter()
        if cli(argv) != 0:
            raise RuntimeError(f"causal-act {' '.join(argv)} failed")
        records = [json.loads(line) for line in (out / tool / "episodes.jsonl").read_text().splitlines()]
        runs[tool] = {"seconds": round(time.perf_counter() - start, 1),
                      "transferred": {r["seed"]: bool(r["transferred"]) for r in records}}
    a, b = runs["onnxruntime"]["transferred"], runs["torch"]["transferred"]
    return {"episodes": episodes, "onnxruntime_rate": sum(a.values()) / len(a), "torch_rate": sum(b.values()) / len(b),
            "seeds_agreeing": sum(a[s] == b[s] for s in a),
            "seconds": {k: v["seconds"] for k, v in runs.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a recording at the cpu preset's 120 x 160")
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "onnx_export.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    inputs = recorded_inputs(args.data)
    load_before = os.getloadavg()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, graph in MODELS.items():
            loaded = load_policy(ROOT / "models" / name)
            mask = None if graph is None else loaded.model.graph_mask(resolve_graphs(graph, loaded)[0][1])
            exported = export_onnx(ROOT / "models" / name, Path(tmp) / f"{name}.onnx", graph=graph)
            sess = session(exported.path, threads=args.threads)
            got = sess.run([OUTPUT], inputs)[0]
            want = torch_chunk(loaded.model, mask, inputs)
            diff = np.abs(got - want)
            one = {k: v[:1] for k, v in inputs.items()}
            batch = {"observation.qpos": torch.from_numpy(one[STATE_INPUT]),
                     "observation.images.top": torch.from_numpy(one[IMAGE_INPUT])}

            def torch_fn(model=loaded.model, batch=batch, mask=mask):
                with torch.inference_mode():
                    return model.predict_chunk(batch, feature_mask=mask)

            results[name] = {
                "graph": graph, "onnx_bytes": exported.bytes, "export_seconds": round(exported.seconds, 2),
                "frames": int(len(inputs[STATE_INPUT])), "max_abs_diff": float(diff.max()),
                "mean_abs_diff": float(diff.mean()), "within_1e-4": bool(diff.max() <= 1e-4),
                "latency_batch1": latency(torch_fn, lambda s=sess, o=one: s.run([OUTPUT], o), args.queries),
            }
            results[name]["eval_distractors"] = eval_pair(ROOT / "models" / name, exported.path, graph,
                                                          args.eval_episodes, Path(tmp) / f"eval_{name}")
            print(name, results[name])
    result = {"what": "ONNX export of the shipped models: onnxruntime vs torch on recorded frames; query latency",
              "data": str(args.data), "every": EVERY, "threads": args.threads, "queries": args.queries,
              "models": results, "load_average_before": load_before, "load_average_after": os.getloadavg(),
              "machine": machine_info(), "versions": {**package_versions(), **_onnx_versions()},
              "commit": git_commit()}
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")


def _onnx_versions() -> dict:
    import onnx
    import onnxruntime

    return {"onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__}


if __name__ == "__main__":
    main()
