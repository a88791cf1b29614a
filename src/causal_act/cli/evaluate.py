"""``causal-act eval`` and ``causal-act sensitivity``."""

from __future__ import annotations

from pathlib import Path

from causal_act.cli.options import NON_NEGATIVE, OUT_FILE, OUT_FOLDER, POSITIVE, parse_hw
from causal_act.evaluation.graph_spec import graph_tag
from causal_act.utils.cpu_share import allowed_workers


def add_subcommands(sub) -> None:
    p = sub.add_parser("eval", help="roll a policy checkpoint out in a scene: success rates with 95%% intervals")
    p.add_argument("--ckpt", type=Path, required=True,
                   help="run folder (uses RUN/best), checkpoint directory, LeRobot plugin folder (pretrained_model) "
                        "or .onnx file (`causal-act export`; its graph is fixed, so no --graph)")
    p.add_argument("--scene", required=True, help="clean | distractors | randomized:K | path/to/scene.json")
    p.add_argument("--episodes", type=POSITIVE, default=50, help="episodes (one per seed)")
    p.add_argument("--seed-start", type=NON_NEGATIVE, default=300_000,
                   help="first seed (final-eval seeds: 300000..399999)")
    p.add_argument("--workers", type=POSITIVE, default=allowed_workers(),
                   help="parallel worker processes (default: the cores this process may use, by CPU affinity and "
                        "cgroup quota)")
    p.add_argument("--out", type=OUT_FOLDER, default=None,
                   help="output folder (default RUN/eval/<scene>_<seed-start>_<episodes>[_te][_qN][_graph-NAME]; "
                        "for a shipped model models/NAME: outputs/models/NAME/eval/...); rerun to resume")
    p.add_argument("--query-every", type=POSITIVE, default=None,
                   help="steps between policy queries (default: the chunk size; 1 with --temporal-ensemble)")
    p.add_argument("--temporal-ensemble", action="store_true",
                   help="ACT's temporal ensembling: query every step, average overlapping chunks (exp(-0.01 i))")
    p.add_argument("--videos", type=NON_NEGATIVE, default=3, help="MP4s of the first N episodes")
    p.add_argument("--graph", default=None, metavar="best|full|random[:N]|FILE.npy",
                   help="Causal-ACT's graph (required for a causal_act policy, refused for act): best = "
                        "RUN/graph_best.npy from `causal-act search`; full = all ones; random:N = N seeded "
                        "Bernoulli(0.5) graphs (default 5) on the same seeds, with their mean and range; or a "
                        ".npy file (compact graph of the policy's granularity, or an expanded (D, H', W') mask)")
    p.add_argument("--allow-seed-overlap", action="store_true", help="allow seeds the training data used")
    p.add_argument("--ood-log", type=OUT_FILE, default="results/ood_log.jsonl",
                   help="log of every evaluation in the clean (OOD test) scene")
    p.add_argument("--why", default="unspecified", help="why the clean (OOD test) scene is evaluated (logged)")
    p.add_argument("--image-size", type=parse_hw, default=None, metavar="HxW",
                   help="expected image size; must match the checkpoint's training data (default: the checkpoint's)")
    p.add_argument("--render-size", type=parse_hw, default=None, metavar="HxW",
                   help="expected render size; must match the checkpoint's training data")
    p.add_argument("--quality", choices=("fast", "full"), default=None,
                   help="expected render quality; must match the checkpoint's training data")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("sensitivity", help="how much the predicted chunk changes when a dataset's states are "
                                           "re-rendered without distractors")
    p.add_argument("--ckpt", type=Path, required=True, help="run folder (uses RUN/best) or checkpoint directory")
    p.add_argument("--data", type=Path, required=True, help="a recorded dataset in a scene with distractors")
    p.add_argument("--out", type=OUT_FOLDER, default=None,
                   help="output folder (default RUN/sensitivity/<dataset name>; for a shipped model models/NAME: "
                        "outputs/models/NAME/sensitivity/...)")
    p.add_argument("--every", type=POSITIVE, default=20, help="use every N-th step of each episode")
    p.add_argument("--episodes", type=POSITIVE, default=None, help="use the first N episodes (default all)")
    p.add_argument("--graph", default=None, help="feature mask: a .npy file of the policy's feature shape")
    p.set_defaults(func=cmd_sensitivity)


def cmd_eval(args) -> int:
    # torch and MuJoCo: each command imports what it runs (`causal-act --help` loads neither)
    from causal_act.evaluation.evaluate import RANDOM_SUMMARY_FILE, evaluate_graphs, markdown_table
    from causal_act.evaluation.graphs import resolve_graphs
    from causal_act.evaluation.shipped import outputs_folder
    from causal_act.policies.loaded import load_policy
    from causal_act.sim.scene import load_scene

    scene = load_scene(args.scene)  # fail fast on a bad scene name or file
    # The default folder names every setting that changes the result, so that runs do not share a summary.
    folder = f"{scene.tag(args.scene)}_{args.seed_start}_{args.episodes}"
    folder += "_te" if args.temporal_ensemble else ""
    folder += f"_q{args.query_every}" if args.query_every else ""
    folder += f"_graph-{graph_tag(args.graph)}" if args.graph else ""  # fail fast on a bad --graph spec
    policy = load_policy(args.ckpt)  # read once: the graphs and every evaluation below use this copy
    if args.graph is None:
        if policy.takes_graph:
            raise ValueError("a causal_act policy needs --graph best|full|random[:N]|FILE.npy "
                             "(best: the graph found by `causal-act search`)")
        graphs = [(None, None)]
    else:
        graphs = resolve_graphs(args.graph, policy)
    out = args.out or outputs_folder(policy.ckpt_dir) / "eval" / folder  # a shipped model's: outside models/
    requested = {"image_size": args.image_size, "render_size": args.render_size, "quality": args.quality}

    def report(folder: Path, summary: dict) -> None:
        print(f"wrote {folder / 'summary.json'} ({summary['seconds_per_episode']:.1f} s per episode)")

    summaries, combined = evaluate_graphs(
        policy, scene, range(args.seed_start, args.seed_start + args.episodes), out, graphs, report=report,
        workers=args.workers, query_every=args.query_every, temporal_ensemble=args.temporal_ensemble,
        videos=args.videos, image_pipeline=requested, allow_seed_overlap=args.allow_seed_overlap,
        ood_log=args.ood_log, why=args.why,
    )
    if combined is not None:
        print(markdown_table(summaries))
        print(f"{len(graphs)} random graphs x {args.episodes} episodes: " + ", ".join(
            f"{k} {combined[k]['mean']:.2f} [{combined[k]['min']:.2f}, {combined[k]['max']:.2f}]"
            for k in ("touched", "lifted", "transferred")) + " (mean [min, max] over graphs)")
        print(f"wrote {out / RANDOM_SUMMARY_FILE}")
    return 0


def cmd_sensitivity(args) -> int:
    from causal_act.evaluation.sensitivity import sensitivity  # torch and MuJoCo: only when run
    from causal_act.evaluation.shipped import outputs_folder
    from causal_act.policies.loaded import load_policy

    out = args.out or outputs_folder(args.ckpt) / "sensitivity" / args.data.name
    s = sensitivity(load_policy(args.ckpt), args.data, out, episodes=args.episodes, every=args.every, graph=args.graph,
                    graph_name=args.graph and Path(args.graph).name)
    print(f"{s['scene']['name']} vs clean over {s['states']} states: mean |delta action| "
          f"{s['raw']['mean']:.4f} raw (median {s['raw']['median']:.4f}, p90 {s['raw']['p90']:.4f}), "
          f"{s['normalized']['mean']:.4f} normalized")
    print(f"wrote {out / 'sensitivity.json'} and {out / 'sensitivity.png'}")
    return 0
