"""``causal-act train``: from a dataset folder to a run folder with checkpoints and metrics."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from causal_act.cli.options import NON_NEGATIVE, OUT_FOLDER, POSITIVE
from causal_act.policies.factory import POLICY_TYPES
from causal_act.presets import PRESET_NAMES, presets_help


def parse_override(text: str) -> tuple[str, object]:
    """'hidden_dim=128' -> ('hidden_dim', 128); values are JSON when they parse as JSON, else strings."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got '{text}'")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if isinstance(value, list):
        value = tuple(value)
    return key.strip(), value


def add_subcommands(sub) -> None:
    p = sub.add_parser("train", help="train a policy on recorded demonstrations")
    p.add_argument("--data", type=Path, required=True,
                   help="dataset folder written by `causal-act record`, or a LeRobotDataset v3 folder")
    p.add_argument("--lerobot-keys", default=None, metavar="NAME=FEATURE,...",
                   help="a LeRobot dataset's feature for state, action, image, velocity (default: observation.state, "
                        "action, observation.images.top, observation.velocity; velocity=none skips it)")
    p.add_argument("--out", type=OUT_FOLDER, required=True, help="run folder (checkpoints, metrics.jsonl)")
    p.add_argument("--policy", default="act", choices=POLICY_TYPES, help="the policy to train")
    p.add_argument("--preset", default="cpu", choices=PRESET_NAMES, help=presets_help())
    p.add_argument("--seed", type=NON_NEGATIVE, default=0, help="training seed (model init, sampling, dropout)")
    p.add_argument("--input-mode", choices=("image", "blind", "oracle"), default=None,
                   help="diagnostic variants: blind = qpos only, oracle = qpos + true cube pose")
    p.add_argument("--set", dest="overrides", type=parse_override, action="append", default=[],
                   metavar="KEY=VALUE", help="override a policy config field, e.g. --set hidden_dim=128")
    p.add_argument("--steps", type=POSITIVE, default=None, help="override the preset's number of steps")
    p.add_argument("--val-every", type=POSITIVE, default=None)
    p.add_argument("--ckpt-every", type=POSITIVE, default=None)
    p.add_argument("--snapshots", type=POSITIVE, nargs="+", default=None, metavar="STEP",
                   help="steps at which to keep a copy of the weights (default: the preset's)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="auto: bf16 autocast on CUDA, and on CPUs where a matmul probe finds bf16 faster; else fp32")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                   help="channels_last memory format (default: on a CPU, whichever this run's step measures faster)")
    p.add_argument("--threads", type=POSITIVE, default=None,
                   help="torch CPU threads (default: what the machine gives: its cores, quota and other busy "
                        "processes, looked at again when the step time changes; docs/training.md)")
    p.add_argument("--init-from", type=Path, default=None, metavar="CKPT",
                   help="start from this checkpoint's weights (fine-tuning; same network and data; weights only the "
                        "new policy has start at zero), e.g. Causal-ACT from the ACT of the same data")
    p.add_argument("--graph-anchor", type=Path, default=None, metavar="G.npy",
                   help="Causal-ACT: every training graph keeps this graph's kept bits (e.g. a searched g*; "
                        "sets graph_anchor)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--dry-run", action="store_true", help="print the plan and its estimated time; train nothing")
    p.set_defaults(func=cmd_train)


def cmd_train(args) -> int:
    if args.threads is None:  # before torch loads: OpenMP reads its waiting policy once (utils/cpu_share.py)
        from causal_act.utils.cpu_share import apply_wait_policy, initial_thread_choice

        apply_wait_policy(initial_thread_choice())
    from causal_act.training.trainer import TrainConfig, train  # torch: only when run

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    overrides = dict(args.overrides)
    if args.input_mode:
        overrides["input_mode"] = args.input_mode
    if args.graph_anchor is not None:
        from causal_act.policies.causal_act.graph import pack_graph
        from causal_act.policies.causal_act.graph_io import load_graph

        overrides["graph_anchor"] = pack_graph(load_graph(args.graph_anchor)[0])
    cfg = TrainConfig(
        data=args.data, out=args.out, policy=args.policy, preset=args.preset, seed=args.seed,
        overrides=overrides, steps=args.steps, precision=args.precision, channels_last=args.channels_last,
        threads=args.threads, val_every=args.val_every, ckpt_every=args.ckpt_every,
        snapshot_steps=tuple(args.snapshots) if args.snapshots else None, resume=args.resume,
        lerobot_keys=args.lerobot_keys, init_from=args.init_from,
    )
    train(cfg, dry_run=args.dry_run)
    return 0
