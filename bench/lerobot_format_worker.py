"""The LeRobot side of bench/lerobot_format.py: run by LeRobot's own venv (lerobot==0.4.4, its torch), never
imports causal_act.

    read  ROOT OUT.npz [--backend torchcodec|pyav]   LeRobotDataset(repo_id, root=ROOT): frames at the indices in
                                                     OUT.npz's "indices", saved back into OUT.npz with meta
    write SOURCE.npz ROOT                            LeRobotDataset.create + add_frame/save_episode/finalize of
                                                     the episodes in SOURCE.npz (LeRobot's own writer)
    stats SOURCE.npz OUT.json                        compute_episode_stats + aggregate_stats of those episodes
Prints one line ``LEROBOT_WORKER {json}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO_ID = "causal-act/cube_transfer"
IMAGE, STATE, VELOCITY, ACTION = "observation.images.top", "observation.state", "observation.velocity", "action"


def read(root: str, out: str, backend: str) -> dict:
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=root, video_backend=backend)
    indices = np.load(out)["indices"]
    items = [ds[int(i)] for i in indices]
    arrays = {
        "indices": indices,
        "image": np.stack([(it[IMAGE].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8) for it in items]),
        "state": np.stack([it[STATE].numpy() for it in items]),
        "action": np.stack([it[ACTION].numpy() for it in items]),
        "velocity": np.stack([it[VELOCITY].numpy() for it in items]),
        "episode_index": np.array([int(it["episode_index"]) for it in items]),
        "frame_index": np.array([int(it["frame_index"]) for it in items]),
        "timestamp": np.array([float(it["timestamp"]) for it in items]),
    }
    np.savez(out, **arrays)
    stats = {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in ds.meta.stats.items()}
    return {"lerobot": lerobot.__version__, "backend": backend, "num_frames": ds.num_frames,
            "num_episodes": ds.num_episodes, "fps": ds.fps, "tasks": [it["task"] for it in items[:1]],
            "features": sorted(ds.features), "stats": stats}


def _features(h: int, w: int) -> dict:
    vector = {"dtype": "float32", "shape": (14,), "names": None}
    return {IMAGE: {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
            STATE: dict(vector), VELOCITY: dict(vector), ACTION: dict(vector)}


def write(source: str, root: str) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = np.load(source, allow_pickle=True)
    task = str(src["task"])
    lengths = src["lengths"]
    h, w = src["images"].shape[1:3]
    ds = LeRobotDataset.create(REPO_ID, fps=50, root=root, robot_type="aloha", features=_features(h, w),
                               use_videos=True, image_writer_threads=2)
    start = 0
    for length in lengths:
        for t in range(start, start + length):
            ds.add_frame({IMAGE: src["images"][t], STATE: src["qpos"][t].astype(np.float32),
                          VELOCITY: src["qvel"][t].astype(np.float32), ACTION: src["action"][t].astype(np.float32),
                          "task": task})
        ds.save_episode()
        start += length
    ds.finalize()
    return {"episodes": int(len(lengths)), "frames": int(start), "codec": ds.meta.info["features"][IMAGE]["info"]}


def stats(source: str, out: str) -> dict:
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from PIL import Image

    src = np.load(source, allow_pickle=True)
    features = {**_features(*src["images"].shape[1:3]), "timestamp": {"dtype": "float32", "shape": (1,)}}
    per_episode, start = [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for e, length in enumerate(src["lengths"]):
            paths = []
            for t in range(length):  # LeRobot computes image stats from the frames' PNG files
                path = Path(tmp) / f"e{e}_{t:06d}.png"
                Image.fromarray(src["images"][start + t]).save(path)
                paths.append(str(path))
            data = {IMAGE: paths, STATE: src["qpos"][start:start + length].astype(np.float32),
                    VELOCITY: src["qvel"][start:start + length].astype(np.float32),
                    ACTION: src["action"][start:start + length].astype(np.float32),
                    "timestamp": (np.arange(length) / 50).astype(np.float32)}
            per_episode.append(compute_episode_stats(data, features))
            start += length
    agg = aggregate_stats(per_episode)
    Path(out).write_text(json.dumps({k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in agg.items()}))
    return {"episodes": len(per_episode)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("command", choices=("read", "write", "stats"))
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--backend", default="torchcodec")
    args = ap.parse_args()
    if args.command == "read":
        result = read(args.a, args.b, args.backend)
    elif args.command == "write":
        result = write(args.a, args.b)
    else:
        result = stats(args.a, args.b)
    print("LEROBOT_WORKER " + json.dumps(result))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
