"""``causal-act export``: a recording or a policy in another tool's format.

- ``--format lerobot --data REC``: the recording as a LeRobotDataset v3 folder;
- ``--format onnx --ckpt CKPT [--graph best|full|FILE]``: the policy's query as one ONNX file, its graph fixed;
- ``--format lerobot-policy --ckpt CKPT [--graph ...]``: the policy as a LeRobot ``pretrained_model/`` folder of
  the ``lerobot_policy_causal_act`` plugin (``--policy.path`` of ``lerobot-eval``).
"""

from __future__ import annotations

from pathlib import Path

from causal_act.cli.options import out_file_or_folder

FORMATS = ("lerobot", "onnx", "lerobot-policy")
POLICY_FORMATS = ("onnx", "lerobot-policy")


def add_subcommands(sub) -> None:
    p = sub.add_parser("export", help="write a recording as a LeRobotDataset v3 folder (rerun to resume), or a "
                                      "policy as an ONNX file or a LeRobot policy folder")
    p.add_argument("--data", type=Path, default=None, help="dataset folder written by `causal-act record` "
                                                           "(--format lerobot)")
    p.add_argument("--ckpt", type=Path, default=None,
                   help="run folder, checkpoint directory or models/NAME (--format onnx | lerobot-policy)")
    p.add_argument("--format", choices=FORMATS, default="lerobot",
                   help="lerobot: LeRobotDataset v3 (parquet frames, AV1 videos, LeRobot's stats); onnx: the policy "
                        "(state + image in, action chunk out) with its graph fixed; lerobot-policy: a LeRobot "
                        "pretrained_model/ folder (config.json, model.safetensors, processors)")
    p.add_argument("--graph", default=None, metavar="best|full|FILE.npy",
                   help="a causal_act policy's graph, fixed in the export (best = RUN/graph_best.npy)")
    p.add_argument("--out", type=out_file_or_folder, required=True,
                   help="the dataset folder, the .onnx file, or the policy folder to write")
    p.add_argument("--task", default=None,
                   help="the task string stored with every episode (default: gym-aloha's cube-transfer task)")
    p.add_argument("--camera", default="top", help="the recorded camera exported as observation.images.top")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    if args.format != "onnx" and args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} is an existing file; --format {args.format} writes a folder")
    if args.format in POLICY_FORMATS:
        if args.ckpt is None or args.data is not None:
            raise ValueError(f"--format {args.format} exports a policy: give --ckpt (and no --data)")
        return _export_policy(args)
    if args.data is None or args.ckpt is not None:
        raise ValueError("--format lerobot exports a recording: give --data (and no --ckpt)")
    if args.graph is not None:
        raise ValueError("--graph is for a policy's export (--format onnx | lerobot-policy)")
    from causal_act.data.lerobot import TASK, export_lerobot  # h5py, PyAV: only when run

    if args.out.resolve() == args.data.resolve():
        raise ValueError("--out must be another folder than --data")
    summary = export_lerobot(args.data, args.out, task=args.task or TASK, camera=args.camera)
    state = "up to date" if summary.exported_now == 0 else f"{summary.exported_now} episode(s) encoded now"
    print(f"{summary.out}: LeRobotDataset v3, {summary.episodes} episodes, {summary.frames} frames, "
          f"{summary.video_files} video file(s) of {summary.video_bytes / 1e6:.1f} MB | {state} "
          f"in {summary.seconds:.0f} s")
    return 0


def _export_policy(args) -> int:
    if args.format == "onnx":
        from causal_act.interop.exports import export_onnx  # torch, onnx: only when run

        out = args.out / "model.onnx" if args.out.is_dir() else args.out
        if out.suffix != ".onnx":
            raise ValueError(f"--out {out}: an ONNX file's name ends in .onnx")
        r = export_onnx(args.ckpt, out, graph=args.graph)
        print(f"wrote {r.path} ({r.bytes / 1e6:.1f} MB) in {r.seconds:.1f} s | onnxruntime vs torch: max |diff| "
              f"{r.max_abs_diff:.2e} on random observations")
        return 0
    from causal_act.interop.exports import export_lerobot_policy  # torch: only when run

    r = export_lerobot_policy(args.ckpt, args.out, graph=args.graph)
    print(f"wrote {r.path} (LeRobot policy type {r.policy_type!r}: config.json, model.safetensors, processors)")
    return 0
