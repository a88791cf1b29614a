"""The reader's walk of `causal-act eval`: which files one follows, in which order, from cmd_eval's arguments.

    PYTHONPATH=src python bench/reader_walk.py                   # this checkout's code
    PYTHONPATH=/path/to/other/src python bench/reader_walk.py    # another's (the before of a change)

Runs ``causal-act eval --graph full`` of a tiny Causal-ACT checkpoint (one episode, one worker, so everything
runs in this process) and records each function of src/causal_act the first time it is entered with one of
cmd_eval's arguments, or a value made from them, among its arguments (`Taint`), in call order: the order a
reader meets them who follows where the arguments go. A reader's unit is a module-level function or a class: a
class is read whole (its methods are one visit), and a function with the functions it defines. The simulator,
the networks and the leaf utilities are black boxes (`BOXES`): a function entered in one is a visit of its
file, what it calls is not followed (how MuJoCo steps, how a transformer attends or how a file is written
atomically is not where cmd_eval's arguments go). Module bodies, comprehensions and lambdas are not functions a
reader follows (`NOT_FUNCTIONS`).

Figures: stays (runs of consecutive units in one file), files (distinct files), returns (stays in a file
already left: stays - files), and the walk itself.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

# Black boxes: the simulator and its scenes, the networks and their configs and graphs, and the leaf utilities (file
# writes, hashes, provenance, seed ranges, intervals). Entering one is a visit of its file; what it calls is not
# followed.
BOXES = ("causal_act/sim/", "causal_act/policies/act/", "causal_act/policies/causal_act/",
         "causal_act/policies/factory.py", "causal_act/utils/io.py", "causal_act/utils/provenance.py",
         "causal_act/seeds.py", "causal_act/evaluation/stats.py", "causal_act/scenes/")
# Frames that are not functions a reader follows: module bodies (an import), comprehensions and lambdas (inside
# the function that holds them).
NOT_FUNCTIONS = ("<module>", "<listcomp>", "<dictcomp>", "<setcomp>", "<genexpr>", "<lambda>")


def tiny_checkpoint(directory: Path) -> Path:
    """A tiny Causal-ACT checkpoint of 48 x 64 images (the tests' kind)."""
    from causal_act.policies.causal_act import CausalACTConfig, CausalACTPolicy
    from causal_act.policies.checkpoint import save_checkpoint
    from causal_act.policies.keys import ACTION, OBS_QPOS

    try:
        from causal_act.sim.pipeline import ImagePipeline
    except ImportError:  # before sim/pipeline.py
        from causal_act.sim.env import ImagePipeline

    size = (48, 64)
    config = CausalACTConfig(image_size=size, backbone_weights=None, backbone_init="scratch", norm="group_norm",
                             hidden_dim=32, n_heads=4, dim_feedforward=64, n_encoder_layers=1,
                             n_vae_encoder_layers=1, n_decoder_layers=1, chunk_size=100, graph_granularity="token")
    torch.manual_seed(0)
    model = CausalACTPolicy(config)
    model.set_normalization({OBS_QPOS: {"mean": torch.zeros(14), "std": torch.ones(14)},
                             ACTION: {"mean": torch.zeros(14), "std": torch.full((14,), 0.05)}})
    extra = {"dataset": {"path": "data/fake", "scene": {"name": "distractors"}, "seeds": [0],
                         "episodes": 1, "image_pipeline": ImagePipeline(size).to_dict()}, "step": 7, "train_seed": 3}
    save_checkpoint(directory, model, extra=extra)
    return directory


class Taint:
    """The values that come from cmd_eval's arguments: the arguments themselves (but numbers, flags and None, which
    are shared by everyone), and whatever a followed function returns or builds (its result, a constructed
    object, one level of their items and attributes)."""

    def __init__(self) -> None:
        self._objects: dict[int, object] = {}  # id -> the object (kept alive, so that no id is reused)

    def add(self, value, depth: int = 1) -> None:
        if value is None or isinstance(value, (bool, int, float)) or id(value) in self._objects:
            return
        self._objects[id(value)] = value
        if depth:
            items = value.values() if isinstance(value, dict) else value if isinstance(value, (list, tuple)) \
                else vars(value).values() if type(value).__module__.startswith("causal_act") and \
                hasattr(value, "__dict__") else ()
            for item in list(items):
                self.add(item, depth - 1)

    def __contains__(self, value) -> bool:
        if id(value) in self._objects:
            return True
        if isinstance(value, (list, tuple)):
            return any(id(v) in self._objects for v in value)
        return isinstance(value, dict) and any(id(v) in self._objects for v in value.values())


def walk(argv: list[str]) -> list[tuple[str, str]]:
    """(file relative to src/, function) of each function of src/causal_act first entered, while `causal-act ARGV`
    runs, with a value that comes from cmd_eval's arguments (`Taint`) among its arguments."""
    from causal_act.cli.main import main

    seen: set = set()
    order: list[tuple[str, str]] = []
    taint = Taint()
    followed: set[int] = set()  # ids of the frames of followed functions (their results are tainted)
    inside_box = [0]  # frames of a box on the stack (of any box function entered, followed or not)

    def arguments(frame) -> list:
        code = frame.f_code
        n = code.co_argcount + code.co_kwonlyargcount + bool(code.co_flags & 4) + bool(code.co_flags & 8)
        values = [frame.f_locals.get(name) for name in code.co_varnames[:n]]
        return [v for value in values for v in (value.values() if isinstance(value, dict) and frame.f_code.co_flags & 8
                                                and value is values[-1] else [value])]

    def profile(frame, event, arg):
        code = frame.f_code
        path = code.co_filename.replace("\\", "/")
        boxed = any(b in path for b in BOXES)
        if event == "call":
            if code.co_name == "cmd_eval":
                taint.add(frame.f_locals["args"])
                for value in vars(frame.f_locals["args"]).values():
                    taint.add(value)
            if inside_box[0]:
                inside_box[0] += boxed
                return
            ours = "causal_act/" in path and "/src/" in path and code.co_name not in NOT_FUNCTIONS \
                and "__module__" not in frame.f_locals  # not a class body
            if ours and any(v in taint for v in arguments(frame)):
                followed.add(id(frame))
                unit = (path, code.co_qualname.split(".")[0])  # a class, or a function with what it defines
                if unit not in seen:
                    seen.add(unit)
                    order.append((path.split("/src/", 1)[1], unit[1]))
                if code.co_varnames[:1] == ("self",):
                    taint.add(frame.f_locals["self"])
            if boxed:  # followed or not, what a box calls is not followed (it is the box's own business)
                inside_box[0] = 1
        elif event == "return":
            if inside_box[0]:
                inside_box[0] -= boxed
                if inside_box[0]:
                    return
            if id(frame) in followed:
                followed.discard(id(frame))
                taint.add(arg)
                if code.co_varnames[:1] == ("self",):
                    taint.add(frame.f_locals.get("self"))

    sys.setprofile(profile)
    try:
        rc = main(argv)
    finally:
        sys.setprofile(None)
    assert rc == 0, rc
    return order


def figures(order: list[tuple[str, str]]) -> dict:
    stays: list[list] = []
    for file, function in order:
        if stays and stays[-1][0] == file:
            stays[-1][1].append(function)
        else:
            stays.append([file, [function]])
    files = [file for file, _ in stays]
    return {"stays": len(stays), "files": len(set(files)), "returns": len(stays) - len(set(files)),
            "walk": [f"{file}: {', '.join(functions)}" for file, functions in stays]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures and the walk here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        run = tiny_checkpoint(Path(tmp) / "run" / "best").parent
        order = walk(["eval", "--ckpt", str(run), "--scene", "distractors", "--episodes", "1", "--seed-start",
                      "300000", "--workers", "1", "--videos", "0", "--graph", "full", "--out", f"{tmp}/eval",
                      "--ood-log", f"{tmp}/ood.jsonl"])
    result = figures(order)
    for i, stay in enumerate(result["walk"], 1):
        print(f"{i:3d}  {stay}")
    print(f"{result['stays']} stays in {result['files']} files, {result['returns']} returns")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
