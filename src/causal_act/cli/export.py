"""``causal-act export``: a recording in another dataset format (LeRobotDataset v3)."""

from __future__ import annotations

from pathlib import Path

from causal_act.cli.options import OUT_FOLDER

FORMATS = ("lerobot",)


def add_subcommands(sub) -> None:
    p = sub.add_parser("export", help="write a recording as a LeRobotDataset v3 folder (rerun to resume)")
    p.add_argument("--data", type=Path, required=True, help="dataset folder written by `causal-act record`")
    p.add_argument("--format", choices=FORMATS, default="lerobot",
                   help="lerobot: LeRobotDataset v3 (parquet frames, AV1 videos, LeRobot's stats)")
    p.add_argument("--out", type=OUT_FOLDER, required=True, help="the dataset folder to write (it appears complete)")
    p.add_argument("--task", default=None,
                   help="the task string stored with every episode (default: gym-aloha's cube-transfer task)")
    p.add_argument("--camera", default="top", help="the recorded camera exported as observation.images.top")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    from causal_act.data.lerobot import TASK, export_lerobot  # h5py, PyAV: only when run

    if args.out.resolve() == args.data.resolve():
        raise ValueError("--out must be another folder than --data")
    summary = export_lerobot(args.data, args.out, task=args.task or TASK, camera=args.camera)
    state = "up to date" if summary.exported_now == 0 else f"{summary.exported_now} episode(s) encoded now"
    print(f"{summary.out}: LeRobotDataset v3, {summary.episodes} episodes, {summary.frames} frames, "
          f"{summary.video_files} video file(s) of {summary.video_bytes / 1e6:.1f} MB | {state} "
          f"in {summary.seconds:.0f} s")
    return 0
