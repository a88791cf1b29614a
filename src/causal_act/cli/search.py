"""``causal-act search``: the targeted-intervention search for a Causal-ACT checkpoint's graph; ``causal-act
graph``: a graph read from the demonstrations alone, with no rollout (the recommended recipe's)."""

from __future__ import annotations

from pathlib import Path

from causal_act.cli.options import NON_NEGATIVE, OUT_FILE, OUT_FOLDER, POSITIVE
from causal_act.presets import PRESET_NAMES, presets_help
from causal_act.utils.cpu_share import allowed_workers


def add_subcommands(sub) -> None:
    p = sub.add_parser("search", help="search a Causal-ACT checkpoint's causal graph by targeted intervention "
                                      "(writes RUN/graph_best.npy, or OUT/graph_best.npy with --out)")
    p.add_argument("--ckpt", type=Path, required=True, help="run folder (uses RUN/best) or checkpoint directory")
    p.add_argument("--scene", default=None,
                   help="scene of the episodes (default: the checkpoint's training scene, as the authors did)")
    p.add_argument("--iterations", type=POSITIVE, default=50, help="sampled graphs (50 in the paper)")
    p.add_argument("--episodes-per-iteration", type=POSITIVE, default=1,
                   help="episodes per sampled graph (1 in the paper); they run in parallel with --workers")
    p.add_argument("--temperature", type=float, default=10.0, help="T in g_i ~ Bernoulli(sigmoid(w_i / T))")
    p.add_argument("--alpha", type=float, default=1.0, help="ridge penalty of the fit of return on g")
    p.add_argument("--seed-start", type=NON_NEGATIVE, default=200_000,
                   help="seed of episode 0; episode e uses seed-start + e (search seeds: 200000..299999)")
    p.add_argument("--search-seed", type=NON_NEGATIVE, default=0, help="seed of the graph proposals")
    p.add_argument("--workers", type=POSITIVE, default=allowed_workers(),
                   help="processes for the episodes of one iteration (iterations are sequential; default: the "
                        "cores this process may use, by CPU affinity and cgroup quota)")
    p.add_argument("--out", type=OUT_FOLDER, default=None,
                   help="output folder for everything, the best graph included (default RUN/search_<scene>, with "
                        "the graph in RUN; for a shipped model models/NAME, outputs/models/NAME/search_<scene>); "
                        "rerun the same command to resume a killed search")
    p.add_argument("--query-every", type=POSITIVE, default=None,
                   help="steps between policy queries (default: the chunk size; 1 with --temporal-ensemble)")
    p.add_argument("--temporal-ensemble", action="store_true", help="ACT's temporal ensembling (as in eval)")
    p.add_argument("--allow-test-scene", action="store_true",
                   help="allow searching in the clean (OOD test) scene; logged to the OOD log")
    p.add_argument("--ood-log", type=OUT_FILE, default="results/ood_log.jsonl",
                   help="log of every use of the clean (OOD test) scene")
    p.add_argument("--granularity", default=None,
                   help="search space if not the policy's own (only for an element policy): token, channel or "
                        "grid:RxC; writes graph_best_<granularity>.npy (in RUN or --out; use it with eval "
                        "--graph FILE)")
    p.add_argument("--graphs-per-iteration", type=POSITIVE, default=1,
                   help="graphs per iteration, all run on the iteration's same seeds and fitted within them "
                        "(a paired design; 1 in the paper)")
    p.add_argument("--keep-probability", type=float, default=None,
                   help="propose every graph iid Bernoulli(P) instead of sigmoid(w / T) (a designed experiment)")
    p.add_argument("--rule", default="positive",
                   help="fit -> g*: 'positive' (1[w > 0], the paper) or 'lcb:Z' (keep a bit only if w > Z s.e.)")
    p.add_argument("--within", type=Path, default=None, metavar="G.npy",
                   help="propose only graphs inside this one (a coarse-to-fine search's second step: e.g. a token "
                        "search's g* for a patch:RxC policy, refined to its patches; written to OUT/support.npy)")
    p.add_argument("--keep-varying", action="store_true",
                   help="g* also keeps the cells whose camera frame differs between the search seeds' resets "
                        "(where each episode places something anew; image-site token or grid graphs)")
    p.add_argument("--why", default="unspecified", help="why the clean (OOD test) scene is used (logged)")
    p.set_defaults(func=cmd_search)

    p = sub.add_parser("graph", help="the demonstrations' graph: the image cells where their frames change (no "
                                     "rollout; `train --graph-anchor G.npy`, `eval --graph G.npy`)")
    p.add_argument("--data", type=Path, required=True, help="demonstrations of the training scene")
    p.add_argument("--out", type=OUT_FILE, required=True, help="the graph, G.npy (with its G.json sidecar)")
    p.add_argument("--preset", default="cpu", choices=PRESET_NAMES, help=presets_help())
    p.add_argument("--granularity", default="token",
                   help="the policy's graph granularity: token (one bit a cell, the recipe's) or grid:RxC")
    p.set_defaults(func=cmd_graph)


def cmd_search(args) -> int:
    from causal_act.policies.loaded import load_policy
    from causal_act.search.run import run_search  # torch and MuJoCo: only when run

    s = run_search(
        load_policy(args.ckpt), scene=args.scene, iterations=args.iterations,
        episodes_per_iteration=args.episodes_per_iteration,
        temperature=args.temperature, alpha=args.alpha, seed_start=args.seed_start, search_seed=args.search_seed,
        workers=args.workers, out_dir=args.out, query_every=args.query_every,
        temporal_ensemble=args.temporal_ensemble, allow_test_scene=args.allow_test_scene, ood_log=args.ood_log,
        why=args.why, granularity=args.granularity, graphs_per_iteration=args.graphs_per_iteration,
        keep_probability=args.keep_probability, rule=args.rule, within=args.within,
        keep_varying=args.keep_varying,
    )
    d = s["diagnostics"]
    r2 = "n/a" if d["r2_loo"] is None else f"{d['r2_loo']:.3f}"
    if d["r2_loo_means"] is not None:
        r2 += f" (on {s['settings']['episodes_per_iteration']}-seed graph means {d['r2_loo_means']:.3f})"
    print(f"{s['settings']['iterations']} iterations in {s['scene']['name']}: mean return {d['mean_return']:.2f}, "
          f"best sampled {d['best_sampled_return']:.2f} (iteration {d['best_sampled_iteration']}); "
          f"g* keeps {d['best_graph_kept_fraction']:.1%} of {s['search_granularity']} graph {tuple(s['graph_shape'])}; "
          f"LOO R^2 {r2}; {d['wall_seconds']:.0f} s")
    if "varying_cells" in d:  # --keep-varying: what the resets added to the rule's graph
        rule_kept = {(r, c) for r, row in enumerate(d["rule_graph"]) for c, bit in enumerate(row) if bit}
        added = [tuple(cell) for cell in d["varying_cells"] if tuple(cell) not in rule_kept]
        print(f"{s['settings']['rule']} keeps {len(rule_kept)} cells; what varies at reset adds {len(added)}: {added}")
    print(f"wrote {s['best_graph']} and {Path(s['files']['trace']).parent}/ (trace, summary, pictures)")
    return 0


def cmd_graph(args) -> int:
    """The cells where the training episodes' frames change (the arms' band, the cube's square), as the study's
    graph stage makes it for an image-site policy of ``--preset`` (`study.stages.run_graph_stage`)."""
    from causal_act.study.stages import run_graph_stage

    made = run_graph_stage({"anchor": "demo", "policy": "causal-act", "preset": args.preset, "data": str(args.data),
                            "overrides": {"graph_site": "image", "graph_granularity": args.granularity},
                            "graph": str(args.out)}, threads=1)
    print(f"{args.out}: the demonstrations' graph, {made['kept']} of {made['cells']} cells kept")
    return 0
