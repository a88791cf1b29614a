"""``causal-act quickstart``: see it work in minutes, from a fresh clone, on 2 CPU cores.

Part 1 rolls the shipped policies (models/act-cpu, models/causal-act-cpu) out in `distractors` and `clean` on
the same final-evaluation seeds, prints their transfer rates with 95% intervals beside the committed study's and
writes a side-by-side MP4 and a contact sheet (`evaluation/showcase.py`). Part 2 runs the whole study (record,
train, search, evaluate, tables) at a tiny size (`QUICKSTART_STUDY`), whose numbers are noise.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from causal_act.cli.options import OUT_FOLDER, POSITIVE

PART1_FOLDER = "shipped"  # OUT/shipped: part 1's evaluations, table, MP4 and contact sheet


def add_subcommands(sub) -> None:
    p = sub.add_parser("quickstart", help="the shipped policies in and out of distribution (rates, videos), then "
                                          "the whole study at a tiny size (<= 10 min on 2 cores)")
    p.add_argument("--out", type=OUT_FOLDER, default=Path("outputs/quickstart"),
                   help=f"output folder (part 1 in OUT/{PART1_FOLDER}, part 2 in OUT/results and OUT/work); "
                        "rerun to resume")
    p.add_argument("--episodes", type=POSITIVE, default=None,
                   help="part 1: paired episodes per policy and scene (default 50, seeds from 300000)")
    p.add_argument("--workers", type=POSITIVE, default=2, help="part 1: parallel worker processes")
    p.add_argument("--videos", action=argparse.BooleanOptionalAction, default=True,
                   help="part 1: write the side-by-side MP4 and contact sheet")
    p.add_argument("--models", type=Path, default=Path("models"), help="folder of the shipped models")
    p.add_argument("--pipeline", action=argparse.BooleanOptionalAction, default=True,
                   help="part 2: the tiny end-to-end study (--no-pipeline: part 1 only)")
    p.add_argument("--jobs", type=POSITIVE, default=2, help="part 2: stages run in parallel")
    p.set_defaults(func=cmd_quickstart)


def cmd_quickstart(args) -> int:
    if not args.pipeline:
        showcase(args, parts=1)
        return 0
    table = showcase(args, parts=2)
    status = pipeline(args, parts=2)
    print(f"\nPart 1, the shipped policies (what trained ones do):\n\n{table}")
    return status


def showcase(args, parts: int) -> str:
    """Part 1: the shipped policies in both scenes, the table beside the committed study, the pictures; returns
    the table."""
    from causal_act.evaluation.showcase import DEFAULT_EPISODES, run_showcase  # torch, MuJoCo: only when run

    out = args.out / PART1_FOLDER
    episodes = args.episodes or DEFAULT_EPISODES
    print(f"part 1/{parts}: the shipped ACT and Causal-ACT, {episodes} paired episodes each in distractors (ID) "
          f"and clean (OOD) -> {out}", flush=True)
    result = run_showcase(out, episodes=episodes, workers=args.workers, models_dir=args.models, videos=args.videos)
    print(result["table"])
    if args.videos:
        film = result["film"]
        print(f"wrote {result['video']} and {result['sheet']}: both policies in both scenes on seed {film['seed']}, "
              f"{film['chosen_by']}")
    return result["table"]


def pipeline(args, parts: int) -> int:
    """Part 2: the whole study at a tiny size; its Table 1 and findings, which are noise."""
    from tqdm import tqdm

    from causal_act.cli.reproduce import finish_report
    from causal_act.study.config import QUICKSTART_STUDY, StudyConfig
    from causal_act.study.runner import run_study

    cfg = StudyConfig(**QUICKSTART_STUDY, out=args.out / "results", work=args.out / "work")
    print(f"part {parts}/{parts}: the whole study at a tiny size (record, train, search, evaluate, tables) -> "
          f"{cfg.out}", flush=True)
    with tqdm(desc=f"part {parts}: tiny study", unit="stage") as bar:
        def progress(settled: int, total: int) -> None:
            bar.total = total
            bar.update(settled - bar.n)

        report = run_study(cfg, jobs=args.jobs, log=bar.write, progress=progress)
    status = finish_report(cfg, report)
    print("NOTE: part 2 is a tiny study (a few demonstrations, a few training steps, a few evaluation episodes): "
          "its numbers are noise and say nothing about the methods; part 1's shipped policies show what trained "
          "ones do. `causal-act reproduce --preset cpu` runs the real study.")
    return status
