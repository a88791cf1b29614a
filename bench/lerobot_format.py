"""Our LeRobotDataset v3 export and import, checked against LeRobot 0.4.4 itself (issue 30, item 3).

    python3 -m venv /work/lerobot-venv && PIP_CONSTRAINT=/dev/null /work/lerobot-venv/bin/pip install lerobot==0.4.4
    apt-get install -y ffmpeg     # torchcodec (LeRobot's default video decoder) loads the system's FFmpeg
    .venv/bin/python bench/lerobot_format.py --data data/distractors_120x160 --episodes 3

(``--build`` runs the venv step itself; LeRobot pins torch < 2.11, so its venv has its own torch and pip's cap
in /etc/xdg/pip, which holds torch at this project's 2.14, is lifted for that one install by an empty
constraint file. Without ``--data`` it records the episodes first, at the cpu preset's 120 x 160.)

What it does, each side in its own interpreter (LeRobot's runs `bench/lerobot_format_worker.py`):

1. exports the first ``--episodes`` episodes of the recording with `causal-act export --format lerobot`;
2. LeRobot loads that folder with ``LeRobotDataset(repo_id, root=OUT)`` and returns frames 0, T/2 and T-1 of each
   episode (with torchcodec, its default decoder, and with pyav); they are compared with the HDF5 source: state,
   velocity and action exactly (float32), timestamps and indices, and images within the codec's error (mean and
   max absolute error in grey levels, PSNR);
3. LeRobot computes the stats of the same episodes with its own functions (``compute_episode_stats``,
   ``aggregate_stats``), compared with our ``meta/stats.json``;
4. LeRobot's own writer (``LeRobotDataset.create``, ``add_frame``, ``save_episode``, ``finalize``) writes the same
   episodes; our reader loads that folder (the arrays compared with the source again) and `train` runs a few steps
   on it.

The result goes to bench/results/lerobot_format.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from causal_act.data import lerobot as L
from causal_act.data.hdf5 import episode_files, read_episode
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import git_commit, machine_info, package_versions

ROOT = Path(__file__).resolve().parents[1]
WORKER = ROOT / "bench" / "lerobot_format_worker.py"
LEROBOT = "lerobot==0.4.4"


def build_venv(venv: Path) -> None:
    """A venv with LeRobot and its own torch (< 2.11); pip's torch cap of this machine lifted for that install."""
    subprocess.run(["python3", "-m", "venv", str(venv)], check=True)
    with tempfile.NamedTemporaryFile("w", suffix=".txt") as empty:
        env = {**os.environ, "PIP_CONSTRAINT": empty.name}
        subprocess.run([str(venv / "bin" / "pip"), "install", LEROBOT], check=True, env=env)


def run_worker(python: str, *argv: str, timeout: int = 1800) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.setdefault("OMP_NUM_THREADS", "2")
    proc = subprocess.run([python, str(WORKER), *argv], env=env, cwd="/tmp", capture_output=True, text=True,
                          timeout=timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("LEROBOT_WORKER ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"worker {' '.join(argv)} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1].split(" ", 1)[1])


def image_error(decoded: np.ndarray, source: np.ndarray) -> dict:
    diff = decoded.astype(np.float64) - source.astype(np.float64)
    mse = float((diff**2).mean())
    return {"mean_abs": round(float(np.abs(diff).mean()), 3), "max_abs": int(np.abs(diff).max()),
            "psnr_db": round(10 * math.log10(255**2 / mse), 2) if mse > 0 else None}


def stats_difference(ours: dict, theirs: dict, keys: list[str]) -> dict:
    """Largest absolute difference of each stat, per feature."""
    out = {}
    for key in keys:
        out[key] = {s: float(np.max(np.abs(np.asarray(ours[key][s], float) - np.asarray(theirs[key][s], float))))
                    for s in ("min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99", "count")
                    if s in ours[key] and s in theirs[key]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="a recording (default: record --episodes of distractors)")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path("/tmp/lerobot_format"))
    ap.add_argument("--lerobot-python", default="/work/lerobot-venv/bin/python")
    ap.add_argument("--build", action="store_true", help=f"create the venv of --lerobot-python with {LEROBOT}")
    ap.add_argument("--train-steps", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "lerobot_format.json")
    args = ap.parse_args()

    venv = Path(args.lerobot_python).parents[1]
    if args.build and not Path(args.lerobot_python).exists():
        build_venv(venv)
    if not Path(args.lerobot_python).exists():
        raise SystemExit(f"no {args.lerobot_python}: run with --build, or see this script's docstring")
    shutil.rmtree(args.work, ignore_errors=True)
    recording = args.work / "recording"
    recording.mkdir(parents=True)
    if args.data is None:
        from causal_act.data.record import RecordConfig, record_dataset
        from causal_act.study.config import recording_pipeline

        pipe = recording_pipeline("cpu")
        record_dataset(RecordConfig(scene="distractors", episodes=args.episodes, out=recording,
                                    image_size=pipe["image_size"], render_size=pipe["render_size"]))
    else:
        for i, path in enumerate(episode_files(args.data)[: args.episodes]):
            shutil.copy(path, recording / f"episode_{i}.hdf5")
    source = [read_episode(p, cameras=("top",)) for p in episode_files(recording)]
    lengths = [e.num_steps for e in source]
    starts = np.cumsum([0, *lengths[:-1]])
    result: dict = {"lerobot": LEROBOT, "source": str(args.data or "recorded now"), "episodes": len(source),
                    "frames": int(sum(lengths)), "image_size": list(source[0].images["top"].shape[1:3])}

    # 1. our export
    ours = args.work / "ours"
    start = time.perf_counter()
    summary = L.export_lerobot(recording, ours)
    result["export"] = {"seconds": round(time.perf_counter() - start, 2), "video_bytes": summary.video_bytes,
                        "hdf5_bytes": sum(p.stat().st_size for p in episode_files(recording)),
                        "codec": json.loads((ours / L.INFO_PATH).read_text())["features"][L.IMAGE_TOP]["info"]}

    # 2. LeRobot reads it
    picks = [(e, t) for e in range(len(source)) for t in (0, lengths[e] // 2, lengths[e] - 1)]
    indices = np.array([starts[e] + t for e, t in picks])
    src_images = np.stack([source[e].images["top"][t] for e, t in picks])
    result["lerobot_reads_our_export"] = {}
    for backend in ("torchcodec", "pyav"):
        npz = args.work / f"read_{backend}.npz"
        np.savez(npz, indices=indices)
        try:
            meta = run_worker(args.lerobot_python, "read", str(ours), str(npz), "--backend", backend)
        except RuntimeError as exc:
            result["lerobot_reads_our_export"][backend] = {"error": str(exc)[-600:]}
            continue
        got = np.load(npz)
        check = {
            "frames_compared": len(picks), "num_frames": meta["num_frames"], "num_episodes": meta["num_episodes"],
            "fps": meta["fps"], "task": meta["tasks"][0],
            "state_max_abs_diff": float(np.abs(got["state"] - np.stack(
                [source[e].qpos[t] for e, t in picks]).astype(np.float32)).max()),
            "velocity_max_abs_diff": float(np.abs(got["velocity"] - np.stack(
                [source[e].qvel[t] for e, t in picks]).astype(np.float32)).max()),
            "action_max_abs_diff": float(np.abs(got["action"] - np.stack(
                [source[e].action[t] for e, t in picks]).astype(np.float32)).max()),
            "episode_and_frame_index_match": bool(
                np.array_equal(got["episode_index"], [e for e, _ in picks])
                and np.array_equal(got["frame_index"], [t for _, t in picks])),
            "timestamps_match": bool(np.allclose(got["timestamp"], [t / L.FPS for _, t in picks], atol=1e-5)),
            "image_error_vs_hdf5": image_error(got["image"], src_images),
            "lerobot_version": meta["lerobot"],
        }
        result["lerobot_reads_our_export"][backend] = check
        result["lerobot_loaded_stats_keys"] = sorted(meta["stats"])

    # 3. LeRobot's stats of the same episodes
    src_npz = args.work / "source.npz"
    np.savez(src_npz, images=np.concatenate([e.images["top"] for e in source]),
             qpos=np.concatenate([e.qpos for e in source]), qvel=np.concatenate([e.qvel for e in source]),
             action=np.concatenate([e.action for e in source]), lengths=np.array(lengths), task=L.TASK)
    their_stats_path = args.work / "lerobot_stats.json"
    run_worker(args.lerobot_python, "stats", str(src_npz), str(their_stats_path))
    our_stats = json.loads((ours / L.STATS_PATH).read_text())
    their_stats = json.loads(their_stats_path.read_text())
    result["stats_ours_minus_lerobots"] = stats_difference(
        our_stats, their_stats, [L.STATE, L.VELOCITY, L.ACTION, L.TIMESTAMP, L.IMAGE_TOP])

    # 4. LeRobot's writer; our reader and train on its folder
    theirs = args.work / "theirs"
    start = time.perf_counter()
    wrote = run_worker(args.lerobot_python, "write", str(src_npz), str(theirs))
    result["lerobot_writer"] = {"seconds": round(time.perf_counter() - start, 2), **wrote}
    os.environ[L.CACHE_ENV] = str(args.work / "cache")
    from causal_act.data.training_set import load_demonstrations
    from causal_act.training.trainer import TrainConfig, train

    demos = load_demonstrations(theirs)
    result["our_reader_on_lerobots_folder"] = {
        "episodes": len(demos), "image_shape": list(demos.image_shape),
        "state_max_abs_diff": float(max(np.abs(d - e.qpos.astype(np.float32)).max()
                                        for d, e in zip(demos.qpos, source))),
        "action_max_abs_diff": float(max(np.abs(d - e.action.astype(np.float32)).max()
                                         for d, e in zip(demos.action, source))),
        "image_error_vs_hdf5_all_frames": image_error(np.concatenate(demos.images),
                                                      np.concatenate([e.images["top"] for e in source])),
    }
    run = args.work / "run"
    start = time.perf_counter()
    train(TrainConfig(data=theirs, out=run, preset="cpu", steps=args.train_steps, val_every=args.train_steps,
                      ckpt_every=args.train_steps, threads=2, precision="fp32"), progress=False)
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    losses = [m["loss"] for m in metrics if "loss" in m]
    result["train_on_lerobots_folder"] = {
        "preset": "cpu", "steps": args.train_steps, "seconds": round(time.perf_counter() - start, 1),
        "losses": [round(x, 4) for x in losses], "all_finite": bool(losses and np.all(np.isfinite(losses))),
        "best_checkpoint": (run / "best" / "model.safetensors").is_file()}

    result.update(commit=git_commit(), versions=package_versions(), machine=machine_info())
    write_json_atomic(args.out, result)
    print(json.dumps({k: v for k, v in result.items() if k not in ("versions", "machine")}, indent=2))


if __name__ == "__main__":
    main()
