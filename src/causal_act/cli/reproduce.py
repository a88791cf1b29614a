"""``causal-act reproduce``: the study behind the paper's Tables 1 and 2, as a resumable job graph."""

from __future__ import annotations

import argparse
from pathlib import Path

from causal_act.cli.options import NON_NEGATIVE, OUT_FOLDER, POSITIVE
from causal_act.presets import PRESET_NAMES, presets_help
from causal_act.study.config import (
    DEFAULT_EPISODES,
    DEFAULT_EVAL_EPISODES,
    DEFAULT_SEARCH_ITERATIONS,
    STUDY_RANDOM_GRAPHS,
    StudyConfig,
)
from causal_act.study.costs import format_duration
from causal_act.study.methods import EXTRA_METHODS, METHOD_NAMES, METHODS, SUITE_ROWS, method_by_name
from causal_act.study.plan import format_plan, measure_training_costs, plan_stages, threads_per_stage
from causal_act.study.runner import run_study
from causal_act.study.stage import CHANGED, RETRAINED, plan_status
from causal_act.study.tables import write_tables


def add_subcommands(sub) -> None:
    aliases = ", ".join(f"{m.alias} = {m.name!r}" for m in METHODS)
    extras = ", ".join(f"{m.alias} = {m.name!r}" for m in EXTRA_METHODS)
    p = sub.add_parser(
        "reproduce", help="run (or resume) the study of the paper's Tables 1 and 2",
        description="Record, train, search and evaluate everything Tables 1 and 2 need, then write the tables. "
                    "Rerun the same command to resume: finished stages (OUT/stages/*.json) are skipped.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", default="cpu", choices=PRESET_NAMES, help=presets_help())
    p.add_argument("--seeds", type=NON_NEGATIVE, nargs="+", default=[0, 1, 2], metavar="SEED", help="training seeds")
    p.add_argument("--out", type=OUT_FOLDER, default=None,
                   help="small, committed outputs: tables, stage results, graphs, eval summaries, OOD log "
                        "(default results/<preset>)")
    p.add_argument("--work", type=OUT_FOLDER, default=None,
                   help="big outputs: datasets, checkpoints, rollouts (default outputs/study_<preset>)")
    p.add_argument("--jobs", type=POSITIVE, default=1, help="stages run in parallel (each gets cores / jobs threads)")
    p.add_argument("--gpus", nargs="+", default=(), metavar="ID",
                   help="GPU ids: each training job gets one of them via CUDA_VISIBLE_DEVICES (local backend)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: stages run as processes of this machine; ray: stages are Ray tasks on the "
                        "cluster at --ray-address (trainings get one GPU each; needs a shared file system)")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join, e.g. 'auto' on a cluster node (default: start a local one)")
    p.add_argument("--threads", type=POSITIVE, default=None,
                   help="CPU threads per stage (default: cores / jobs, the cluster's with --backend ray)")
    p.add_argument("--only", nargs="+", default=None, metavar="METHOD",
                   help=f"rows to run (default: all of the paper's), by name or alias: {aliases}; "
                        f"outside the paper's tables, only when named: {extras}")
    p.add_argument("--dry-run", action="store_true",
                   help="print the plan (done / needed, estimated cost, elapsed time at --jobs) only; the trainings "
                        "still to run are costed by timing their steps on this machine (seconds)")
    p.add_argument("--no-timing", action="store_true",
                   help="with --dry-run: cost the trainings from the preset's record instead of timing them here")
    p.add_argument("--tables-only", action="store_true",
                   help="write the tables and findings from the evaluations finished so far (a study in "
                        "progress: missing cells are shown as missing) and run nothing else")
    p.add_argument("--episodes", type=POSITIVE, default=DEFAULT_EPISODES, help="demonstrations per dataset")
    p.add_argument("--eval-episodes", type=POSITIVE, default=DEFAULT_EVAL_EPISODES,
                   help="evaluation episodes per row and scene (seeds 300000..)")
    p.add_argument("--steps", type=POSITIVE, default=None, help="override the preset's training steps (tiny studies)")
    p.add_argument("--search-iterations", type=POSITIVE, default=DEFAULT_SEARCH_ITERATIONS)
    p.add_argument("--random-graphs", type=POSITIVE, default=STUDY_RANDOM_GRAPHS,
                   help="graphs of the random-graph ablation")
    p.add_argument("--suite", action="store_true",
                   help="also evaluate every row on each shift of the shift suite's final split and write "
                        f"OUT/suite.json and suite.md (docs/suite.md); without --only: the suite's rows "
                        f"({', '.join(SUITE_ROWS)})")
    p.add_argument("--suite-episodes", type=POSITIVE, default=None,
                   help="final seeds per suite shift (the first of --eval-episodes'; default: all of them)")
    p.set_defaults(func=cmd_reproduce)


def study_config(args):
    default = SUITE_ROWS if args.suite else METHOD_NAMES
    methods = tuple(dict.fromkeys(method_by_name(m).name for m in (args.only or default)))
    return StudyConfig(
        preset=args.preset, train_seeds=tuple(args.seeds), out=args.out or Path("results") / args.preset,
        work=args.work or Path("outputs") / f"study_{args.preset}", episodes=args.episodes,
        eval_episodes=args.eval_episodes, search_iterations=args.search_iterations,
        random_graphs=args.random_graphs, steps=args.steps, methods=methods, suite=args.suite,
        suite_episodes=args.suite_episodes,
    )


def cmd_reproduce(args) -> int:
    cfg = study_config(args)
    if args.dry_run:
        stages, threads = plan_stages(cfg), args.threads or threads_per_stage(args.jobs)
        if not args.no_timing:
            stages = measure_training_costs(stages, jobs=args.jobs, threads=threads)
        print(format_plan(stages, jobs=args.jobs, threads=threads, timed=not args.no_timing))
        return 0
    if args.tables_only:
        return tables_only(cfg)
    if args.backend == "ray" and args.gpus:
        raise ValueError("--gpus is for the local backend; with --backend ray, Ray assigns the GPUs")
    report = run_study(cfg, jobs=args.jobs, gpus=tuple(args.gpus), threads=args.threads,
                       pool="ray" if args.backend == "ray" else "process", ray_address=args.ray_address)
    return finish_report(cfg, report)


def tables_only(cfg) -> int:
    """Tables and findings from the evaluations finished so far. An evaluation the plan will redo because its
    model is trained again or its parameters changed measured another model than its row will have: left out."""
    stages = plan_stages(cfg)
    status = plan_status(stages)
    stale = {s.params["file"]: s.name for s in stages if s.kind == "eval" and status[s.name] in (RETRAINED, CHANGED)}
    tables = next(s for s in stages if s.kind == "tables")
    rows = [{**r, "stale": r["file"] in stale} for r in tables.params["rows"]]
    written = write_tables(cfg.out, rows, preset=cfg.preset)
    for name in ("table1.md", "findings.md"):
        print((cfg.out / name).read_text())
    missing = ", ".join(dict.fromkeys(written["rows_with_missing_evals"])) or "none"
    print(f"tables written to {cfg.out}; rows still missing evaluations: {missing}")
    left_out = [f"{name} ({status[name]})" for file, name in stale.items() if Path(file).is_file()]
    if left_out:
        print(f"left out, to be measured again: {', '.join(left_out)}")
    return 0


def finish_report(cfg, report) -> int:
    """Print Table 1, the findings and what failed; exit status 1 if any stage failed."""
    for name in ("table1.md", "findings.md"):
        if (cfg.out / name).is_file():
            print((cfg.out / name).read_text())
    print(f"{len(report.ran)} stages run in {format_duration(report.wall_seconds)}; tables in {cfg.out}")
    for name, error in report.failed.items():
        print(f"FAILED {name}: {error.strip().splitlines()[-1]}")
    if report.skipped:
        print(f"skipped (a dependency failed): {', '.join(report.skipped)}")
    return 0 if report.ok else 1
