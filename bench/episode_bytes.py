"""Bytes per recorded 400-step episode at 480 x 640, against ACT's uncompressed layout.

    python bench/episode_bytes.py [--episodes 2] [--scene distractors]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from causal_act.data.hdf5 import episode_files, read_episode
from causal_act.data.record import RecordConfig, record_dataset
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import machine_info, package_versions

ACT_BYTES = 400 * 480 * 640 * 3 + 3 * 400 * 14 * 8  # images uint8 + qpos/qvel/action float64, uncompressed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--scene", default="distractors")
    ap.add_argument("--out", type=Path, default=Path("bench/results/episode_bytes.json"))
    args = ap.parse_args()
    rows = []
    for size in ((480, 640), (120, 160)):
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            cfg = RecordConfig(scene=args.scene, episodes=args.episodes, out=Path(tmp), image_size=size)
            record_dataset(cfg, progress=False)
            seconds = (time.perf_counter() - start) / args.episodes
            files = episode_files(tmp)
            sizes = [f.stat().st_size for f in files]
            start = time.perf_counter()
            read_episode(files[0])
            read_s = time.perf_counter() - start
        mean = sum(sizes) / len(sizes)
        raw = 400 * size[0] * size[1] * 3 + 3 * 400 * 14 * 8
        rows.append({
            "image_size": list(size), "mean_bytes": int(mean), "mb": round(mean / 1e6, 2),
            "uncompressed_mb": round(raw / 1e6, 1), "ratio_vs_uncompressed": round(raw / mean, 1),
            "record_s_per_episode": round(seconds, 2), "read_s_per_episode": round(read_s, 2),
        })
        print(rows[-1], flush=True)
    print(f"ACT's uncompressed 480x640 episode: {ACT_BYTES / 1e6:.0f} MB; ours {rows[0]['mb']} MB "
          f"({ACT_BYTES / rows[0]['mean_bytes']:.1f}x smaller, lossless gzip)")
    write_json_atomic(args.out, {"rows": rows, "act_uncompressed_bytes": ACT_BYTES, "scene": args.scene,
                                 "machine": machine_info(), "versions": package_versions()})


if __name__ == "__main__":
    main()
