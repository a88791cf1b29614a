"""``causal-act robust``: from demonstrations to a robust policy (the recipe the project recommends), resumable."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from causal_act.cli.options import NON_NEGATIVE, OUT_FOLDER, POSITIVE
from causal_act.cli.train import parse_override
from causal_act.presets import PRESET_NAMES, presets_help
from causal_act.study.methods import RECIPES, RECOMMENDED
from causal_act.study.robust import DEFAULT_CARD_EPISODES  # the planner only: torch is not loaded here


def add_subcommands(sub) -> None:
    p = sub.add_parser(
        "robust", help="one command from demonstrations to a robust policy: OUT/policy with its graph and model card",
        description=f"{RECOMMENDED.summary} (by default: the study's recommended row, docs/causal_act.md), "
                    "and write OUT/policy: a checkpoint folder with graph_best.npy and a model "
                    "card measured on development seeds of the training scene. Rerun the same command to resume: "
                    "finished stages (OUT/stages/*.json) are skipped, a killed training or search continues.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", type=Path, required=True,
                   help="demonstrations of the training scene (`causal-act record --preset PRESET`)")
    p.add_argument("--out", type=OUT_FOLDER, required=True, help="everything it makes; OUT/policy the result")
    p.add_argument("--preset", default="cpu", choices=PRESET_NAMES, help=presets_help())
    p.add_argument("--seed", type=NON_NEGATIVE, default=0, help="training seed")
    p.add_argument("--recipe", default=RECOMMENDED.method, choices=list(RECIPES),
                   help="the study's row to make: " + "; ".join(f"{k}: {r.summary}" for k, r in RECIPES.items()))
    p.add_argument("--threads", type=POSITIVE, default=None,
                   help="torch threads of a training and rollout workers of a search (default: what the machine "
                        "gives, as `causal-act train` chooses)")
    p.add_argument("--card-episodes", type=POSITIVE, default=DEFAULT_CARD_EPISODES,
                   help="development episodes of the training scene the model card is measured on (seeds 100000..)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the stages, their status and estimated time on this machine; run nothing")
    p.add_argument("--no-timing", action="store_true",
                   help="estimate from the preset's record (its training step and episode times) instead of "
                        "timing them here")
    short = p.add_argument_group("short runs (tests, trials; the recipe is measured at the defaults)")
    short.add_argument("--steps", type=POSITIVE, default=None,
                       help="ACT's training steps (the fine-tunings a quarter each; default: the preset's)")
    short.add_argument("--search-iterations", type=POSITIVE, default=None,
                       help="the search's iterations (default: the recipe's, 750 of 4 graphs)")
    short.add_argument("--set", dest="overrides", type=parse_override, action="append", default=[],
                       metavar="KEY=VALUE", help="override a policy config field of every training")
    p.set_defaults(func=cmd_robust)


def cmd_robust(args) -> int:
    if args.threads is None:  # before torch loads: OpenMP reads its waiting policy once (utils/cpu_share.py)
        from causal_act.utils.cpu_share import apply_wait_policy, initial_thread_choice

        apply_wait_policy(initial_thread_choice())
    from causal_act.study.robust import RobustConfig, run_robust

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = RobustConfig(data=args.data, out=args.out, preset=args.preset, seed=args.seed, steps=args.steps,
                       search_iterations=args.search_iterations, card_episodes=args.card_episodes,
                       threads=args.threads, overrides=dict(args.overrides), recipe=RECIPES[args.recipe])
    run_robust(cfg, timing=not args.no_timing, dry_run=args.dry_run)
    return 0
