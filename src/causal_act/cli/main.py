"""The ``causal-act`` command line: one subcommand per stage of the pipeline."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from causal_act.cli import evaluate, export, quickstart, robust, search, train
from causal_act.cli.options import (
    NON_NEGATIVE,
    OUT_FOLDER,
    POSITIVE,
    OneLineErrorParser,
    out_file_or_folder,
    parse_hw,
)
from causal_act.cli.reproduce import add_subcommands as add_reproduce_subcommands
from causal_act.presets import PRESET_NAMES
from causal_act.sim.constants import CAMERA_SIZE
from causal_act.study.config import recording_pipeline


def warn_final_eval_seeds(option: str, seed_start: int, episodes: int) -> None:
    """A warning when a recording's first seeds fall in the final-evaluation range (its episodes would be seen
    in training, then evaluated on)."""
    from causal_act.seeds import seed_range

    lo, hi = seed_range("eval")
    if seed_start < hi and seed_start + episodes > lo:
        print(f"warning: {option} {seed_start}: seeds {seed_start}..{seed_start + episodes - 1} (at least) overlap "
              f"the final-evaluation range {lo}..{hi - 1}; evaluations on them would not be held out "
              "(data seeds are 0..99999)", file=sys.stderr)


CAMERA = "{}x{}".format(*CAMERA_SIZE)  # 480x640


def _add_image_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--image-size", type=parse_hw, default=CAMERA_SIZE, metavar="HxW",
                   help=f"image size stored / shown (default {CAMERA}, the paper's top camera)")
    p.add_argument("--render-size", type=parse_hw, default=None, metavar="HxW",
                   help="render larger and area-downsample to --image-size (an integer multiple of it)")
    p.add_argument("--quality", choices=("fast", "full"), default="fast",
                   help="fast: no shadows or multisampling (~10x faster on CPU); full: gym-aloha's look")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(prog="causal-act", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineErrorParser)

    p = sub.add_parser("record", help="record scripted demonstrations as HDF5 episodes")
    p.add_argument("--scene", required=True, help="clean | distractors | randomized:K | path/to/scene.json")
    p.add_argument("--episodes", type=POSITIVE, required=True, help="successful episodes wanted")
    p.add_argument("--out", type=OUT_FOLDER, required=True, help="dataset folder (rerun to resume)")
    p.add_argument("--seed-start", type=NON_NEGATIVE, default=0, help="first seed (data seeds are 0..99999)")
    p.add_argument("--workers", type=POSITIVE, default=1, help="parallel worker processes")
    p.add_argument("--physical", action="store_true", help="distractors collide (default: visual only)")
    p.add_argument("--keep-failed", action="store_true", help="also keep episodes that did not reach reward 4")
    _add_image_args(p)
    p.add_argument("--preset", default=None, choices=PRESET_NAMES,
                   help="record what the preset (as in `train --preset`) trains on: its image size, rendered at "
                        f"the camera's {CAMERA} and area-downsampled; in place of --image-size / --render-size")
    p.set_defaults(func=cmd_record, image_size=None)  # None: --image-size not given (the camera's unless --preset)

    p = sub.add_parser("show", help="write a PNG of a scene (and an MP4 of a scripted episode)")
    p.add_argument("--scene", default="all", help="a scene name or file; 'all' for an overview of the built-in "
                   "scenes; 'suite-dev' or 'suite-final' for every shift of that split of the shift suite")
    p.add_argument("--seed", type=NON_NEGATIVE, default=0)
    p.add_argument("--out", type=out_file_or_folder, default=None,
                   help="output PNG, or a folder to write it in (default outputs/scene_<name>.png)")
    p.add_argument("--video", action="store_true", help="also write an MP4 of the scripted expert")
    p.add_argument("--physical", action="store_true")
    _add_image_args(p)
    p.set_defaults(func=cmd_show)

    # The quickstart and the later stages live in their own modules, each adding its subcommands.
    quickstart.add_subcommands(sub)
    train.add_subcommands(sub)
    export.add_subcommands(sub)
    evaluate.add_subcommands(sub)
    search.add_subcommands(sub)
    robust.add_subcommands(sub)
    add_reproduce_subcommands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"causal-act {args.command}: error: {exc}", file=sys.stderr)
        return 2


# ----------------------------------------------------------------------------------------------------------


def cmd_record(args) -> int:
    from causal_act.data.record import RecordConfig, record_dataset  # MuJoCo: each command imports what it runs
    from causal_act.sim.scene import load_scene  # (so that `causal-act --help` loads neither MuJoCo nor torch)

    load_scene(args.scene)  # fail fast on a bad scene name or file
    warn_final_eval_seeds("--seed-start", args.seed_start, args.episodes)
    image_size, render_size = args.image_size or CAMERA_SIZE, args.render_size
    if args.preset is not None:
        if args.image_size is not None or args.render_size is not None:
            raise ValueError("--preset sets the image size: give --preset or --image-size / --render-size, not both")
        pipeline = recording_pipeline(args.preset)
        image_size, render_size = pipeline["image_size"], pipeline["render_size"]
    cfg = RecordConfig(
        scene=args.scene, episodes=args.episodes, out=args.out, seed_start=args.seed_start,
        image_size=image_size, render_size=render_size, quality=args.quality,
        physical=args.physical, keep_failed=args.keep_failed, workers=args.workers,
    )
    summary = record_dataset(cfg)
    mb = (summary.mean_episode_bytes or 0) / 1e6
    print(
        f"{summary.scene}: {summary.episodes} episodes in {summary.out} | expert success "
        f"{summary.succeeded}/{summary.attempted} = {summary.success_rate:.0%} | "
        f"{summary.recorded_now} recorded now in {summary.seconds:.0f} s | {mb:.1f} MB per episode"
    )
    return 0 if summary.episodes >= args.episodes else 1


def cmd_show(args) -> int:
    from causal_act.sim.scene import scene_tag
    from causal_act.visualize.scenes import (  # MuJoCo
        scene_overview,
        scene_video,
        single_scene_picture,
        suite_overview,
    )

    outputs = Path("outputs")
    if args.scene == "all":
        out = args.out or outputs / "scenes.png"
        out = out / "scenes.png" if out.is_dir() else out  # an existing folder: the picture goes inside
        scene_overview(out, seed=args.seed, image_size=args.image_size, quality=args.quality)
    elif args.scene in ("suite-dev", "suite-final"):
        out = args.out or outputs / f"{args.scene}.png"
        out = out / f"{args.scene}.png" if out.is_dir() else out
        suite_overview(out, split=args.scene.split("-")[1], seed=args.seed, image_size=args.image_size,
                       quality=args.quality)
    else:
        name = scene_tag(args.scene)
        out = args.out or outputs / f"scene_{name}.png"
        out = out / f"scene_{name}.png" if out.is_dir() else out
        single_scene_picture(args.scene, out, seed=args.seed, image_size=args.image_size,
                             render_size=args.render_size, quality=args.quality, physical=args.physical)
        if args.video:
            video = out.with_suffix(".mp4")
            result = scene_video(args.scene, video, seed=args.seed, image_size=args.image_size,
                                 render_size=args.render_size, quality=args.quality, physical=args.physical)
            print(f"wrote {video} (expert max reward {result['max_reward']})")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
