"""Open-loop validation loss of a policy (Causal-ACT: under different graphs), no simulator.

    python bench/graph_val_loss.py --run outputs/study_cpu/runs/causal_s0 [--graph FILE.npy ...]

The training's validation loss is measured under random graphs (one per sample, the training distribution).
A rollout runs under ONE fixed graph (g*, a random graph, or all ones). This script measures the loss on the
same validation samples (the run's held-out episodes, every 20th step, z = posterior mean) under each of
those graphs, so a gap between open-loop loss and closed-loop success can be told apart from a graph the
policy cannot use; and the same on the reach alone (chunks starting in the episode's first quarter, where
the cube's position decides where the arm goes). The training's validation also lets the CVAE encoder see
the target chunk (z = posterior mean); rollouts use z = 0, so the L1 at z = 0 is reported too (whole chunk
and its first 25 steps). An ACT
checkpoint gets the same numbers without graphs, for comparison.
Writes results/cpu-3k/diagnostics/graph_val_loss_<run name>.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from causal_act.data.training_set import ChunkSampler, load_demonstrations
from causal_act.evaluation.graphs import resolve_graphs
from causal_act.policies import keys as K
from causal_act.policies.causal_act.configuration import CausalACTConfig
from causal_act.policies.checkpoint import load_checkpoint
from causal_act.policies.loaded import load_policy, resolve_checkpoint
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import git_commit, machine_info


@torch.no_grad()
def losses(model, sampler: ChunkSampler, indices, graph, causal: bool, early: int = 25, batch_size: int = 16) -> dict:
    """Under `graph` (None: the validation's random graphs, one per sample): the training's validation terms
    (z = posterior mean of the CVAE encoder, which sees the target actions) and the L1 with z = 0, as at
    inference, over the whole chunk and over its first `early` steps (normalized actions, padding excluded)."""
    from causal_act.policies.causal_act.modeling import VALIDATION_GRAPH_SEED

    totals, count = {}, 0
    err_all, err_early, n_all, n_early = 0.0, 0.0, 0, 0
    for i in range(0, len(indices), batch_size):
        chunk = indices[i : i + batch_size]
        batch = sampler.batch(chunk)
        mask = None
        if causal:
            if graph is None:
                gen = torch.Generator().manual_seed(VALIDATION_GRAPH_SEED + i)
                g = model.sample_graph(len(chunk), generator=gen, sampling="per_sample")  # (B, *graph_shape)
            else:
                g = torch.as_tensor(graph, dtype=torch.float32)
            mask = model.expand_graph(g, batch_size=len(chunk))
        _, metrics = model.compute_loss(batch, mask)
        for k, v in metrics.items():
            totals[k] = totals.get(k, 0.0) + v * len(chunk)
        obs = {k: v for k, v in batch.items() if k not in (K.ACTION, K.ACTION_IS_PAD)}
        pred, _ = model.forward(obs, mask)  # (B, S, A) normalized, z = 0
        target = model.normalizer.normalize_actions(batch[K.ACTION])  # (B, S, A)
        err = (pred.float() - target).abs().mean(-1)  # (B, S)
        valid = ~batch[K.ACTION_IS_PAD].bool()  # (B, S)
        err_all += float(err[valid].sum())
        n_all += int(valid.sum())
        err_early += float(err[:, :early][valid[:, :early]].sum())
        n_early += int(valid[:, :early].sum())
        count += len(chunk)
    out = {f"val_{k}": round(v / count, 5) for k, v in totals.items()}
    out["l1_z0"] = round(err_all / n_all, 5)
    out[f"l1_z0_first_{early}"] = round(err_early / n_early, 5)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--graph", type=Path, nargs="*", default=[], help="extra .npy graphs (compact or expanded)")
    ap.add_argument("--random", type=int, default=5, help="fixed random graphs (random_0..N-1 of eval)")
    ap.add_argument("--every", type=int, default=20, help="validation sample stride (the trainer's is 20)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    ckpt = resolve_checkpoint(args.run)
    model, config, extra = load_checkpoint(ckpt)
    run_info = json.loads((args.run / "run.json").read_text())
    demos = load_demonstrations(run_info["dataset"]["path"])
    val = ChunkSampler(demos, run_info["dataset"]["val_episodes"], config.chunk_size,
                       use_images=config.input_mode == "image", use_cube_pose=config.input_mode == "oracle")
    indices = val.fixed_indices(every=args.every)

    causal = isinstance(config, CausalACTConfig)
    graphs = [("random per sample", None)] if causal else [("none (ACT)", None)]
    for spec in ("best", "full", f"random:{args.random}") if causal else ():
        try:
            graphs += resolve_graphs(spec, load_policy(args.run))
        except FileNotFoundError as exc:
            print(f"skip {spec}: {exc}")
    graphs += [(str(p), np.load(p)) for p in args.graph]
    # The reach: chunks that start in the first quarter of the episode, where the cube's position decides
    # where the arm goes (a policy that ignores the image can only guess it).
    reach = [(e, t) for e in val.episodes for t in range(0, len(demos.action[e]) // 4 + 1, 25)]
    rows = []
    for name, g in graphs:
        row = {"graph": name, "kept": None if g is None else round(float(np.mean(g)), 4),
               **losses(model, val, indices, g, causal),
               **{f"reach_{k}": v for k, v in losses(model, val, reach, g, causal).items() if k.startswith("l1_z0")}}
        rows.append(row)
        print(row, flush=True)
    result = {"run": str(args.run), "checkpoint": str(ckpt), "samples": len(indices), "reach_samples": len(reach),
              "val_episodes": run_info["dataset"]["val_episodes"],
              "granularity": getattr(config, "graph_granularity", None),
              "rows": rows, "commit": git_commit(), "machine": machine_info()}
    out = args.out or Path("results/cpu-3k/diagnostics") / f"graph_val_loss_{args.run.name}.json"
    write_json_atomic(out, result)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
