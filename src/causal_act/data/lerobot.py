"""LeRobotDataset v3 folders in and out: our recordings for LeRobot users, LeRobot datasets for our policies.

Layout of a v3 folder (LeRobot's ``lerobot.datasets.utils``; many episodes per file)::

    meta/info.json                                   fps, features (dtype, shape, names), paths, totals
    meta/stats.json                                  global stats of every numeric feature
    meta/tasks.parquet                               task strings (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row an episode: length, frame range, video range, stats/*
    data/chunk-000/file-000.parquet                  one row a frame: state, velocity, action, indices
    videos/observation.images.top/chunk-000/file-000.mp4   the episodes' frames back to back

`export_lerobot` writes one from a recording (`causal-act export --format lerobot`): each episode is encoded
and its statistics computed once into ``OUT.episodes/`` (a rerun after a kill continues from there), then the
folder is assembled and appears under ``OUT`` only complete (`atomic_dir`). Videos are encoded as LeRobot 0.4.4
encodes them by default (AV1 by SVT-AV1, yuv420p, crf 30, a key frame every 2 frames, preset 12), so the frames
LeRobot's decoders (torchcodec or PyAV) return differ from the recorded ones by the codec's error, not more.

`training_cache` reads one (ours, or any other whose features `KeyMapping` names) for training: it checks the
features fit the policy (a `DatasetError` naming the field), decodes the videos once, and writes the episodes as
HDF5 files in our layout into a cache folder, which `load_demonstrations` then reads like a recording.

Statistics are computed as LeRobot 0.4.4 computes them (``lerobot.datasets.compute_stats``): per episode min, max,
mean, std, count and the 1/10/50/90/99% quantiles from a 5000-bin histogram, for every numeric feature; images
from up to 100 evenly spaced frames, strided down below 300 pixels, per channel in [0, 1], shape (3, 1, 1); and
the global stats as the count-weighted aggregate of the episodes'. One deliberate difference: LeRobot squares
uint8 pixels in uint8 (which wraps) for the image std; here pixels are squared in float64, so an image ``std``
is the true one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from tqdm import tqdm

from causal_act.data.hdf5 import DatasetError, Episode, episode_files, read_episode, write_episode
from causal_act.sim import constants as C
from causal_act.utils.io import atomic_dir, atomic_path, recover_dir, write_json_atomic

# ---------------------------------------------------------------------------------------------------------
# The format (names as in lerobot.datasets.utils, v3.0)

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
PROVENANCE_PATH = "meta/causal_act.json"  # ours: the recording it came from (LeRobot ignores it)
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_SIZE_MB = 100
VIDEO_FILE_SIZE_MB = 200  # a new video file is started past this size

# Feature keys of our export (LeRobot's names for an ALOHA robot)
STATE = "observation.state"
VELOCITY = "observation.velocity"
IMAGE_TOP = "observation.images.top"
ACTION = "action"
TIMESTAMP, FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX = (
    "timestamp", "frame_index", "episode_index", "index", "task_index")
INDEX_FEATURES = (FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX)

FPS = round(1 / C.CONTROL_DT)  # 50 Hz: the rate our policies act at
ROBOT_TYPE = "aloha"
TASK = "Pick up the cube with the right arm and transfer it to the left arm."  # gym-aloha's task string
JOINT_NAMES = [f"{arm}_{j}" for arm in C.ARMS for j in (*C.ARM_JOINTS, "gripper")]

# LeRobot 0.4.4's default encoding (lerobot.datasets.video_utils.encode_video_frames)
VIDEO_CODEC = "libsvtav1"
VIDEO_PIX_FMT = "yuv420p"
VIDEO_OPTIONS = {"g": "2", "crf": "30", "preset": "12"}
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance between a frame's and its row's timestamp

# Stats (lerobot.datasets.compute_stats)
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_BINS = 5000
IMAGE_SAMPLES = (100, 10_000, 0.75)  # min, max samples, power of estimate_num_samples
IMAGE_STATS_MAX_SIZE, IMAGE_STATS_TARGET = 300, 150  # auto_downsample_height_width

CACHE_ENV = "CAUSAL_ACT_CACHE"  # where decoded datasets are kept (default ~/.cache/causal-act)


@dataclass(frozen=True)
class KeyMapping:
    """Which LeRobot feature holds each of our inputs. The defaults are our export's (and LeRobot's ALOHA
    datasets'); ``--lerobot-keys image=observation.images.cam_high`` maps another robot's camera."""

    state: str = STATE
    action: str = ACTION
    image: str = IMAGE_TOP
    velocity: str | None = VELOCITY  # optional: read when present, zeros otherwise (no policy reads it)

    @classmethod
    def parse(cls, text: str | None) -> KeyMapping:
        """'state=observation.state,image=observation.images.cam_high' -> KeyMapping (the rest default)."""
        if not text:
            return cls()
        names = {f.name for f in fields(cls)}
        changes = {}
        for item in text.split(","):
            key, sep, value = item.partition("=")
            key, value = key.strip(), value.strip()
            if not sep or key not in names or not value:
                raise ValueError(f"--lerobot-keys: expected NAME=FEATURE with NAME in {sorted(names)}, got '{item}'")
            changes[key] = None if (key == "velocity" and value.lower() == "none") else value
        return cls(**changes)


# ---------------------------------------------------------------------------------------------------------
# Statistics, as lerobot.datasets.compute_stats computes them


def feature_stats(array: np.ndarray) -> dict[str, np.ndarray]:
    """min, max, mean, std, count and quantiles of (N, D) values per column (LeRobot's `get_feature_stats` with
    one `RunningQuantileStats.update`: quantiles interpolated in a histogram of 5000 bins over [min, max])."""
    batch = np.asarray(array, dtype=np.float64).reshape(len(array), -1)
    count = len(batch)
    mean = batch.mean(0)
    if count < 2:  # LeRobot's _compute_basic_stats: quantiles are the mean
        stats = {"min": batch.min(0), "max": batch.max(0), "mean": mean, "std": batch.std(0)}
        stats.update({_quantile_key(q): mean.copy() for q in QUANTILES})
    else:
        std = np.sqrt(np.maximum(0.0, (batch**2).mean(0) - mean**2))
        stats = {"min": batch.min(0), "max": batch.max(0), "mean": mean, "std": std}
        quantiles = np.zeros((len(QUANTILES), batch.shape[1]))
        for d in range(batch.shape[1]):
            edges = np.linspace(stats["min"][d] - 1e-10, stats["max"][d] + 1e-10, QUANTILE_BINS + 1)
            cumsum = np.cumsum(np.histogram(batch[:, d], bins=edges)[0])
            for k, q in enumerate(QUANTILES):
                quantiles[k, d] = _histogram_quantile(cumsum, edges, q * count)
        stats.update({_quantile_key(q): quantiles[k] for k, q in enumerate(QUANTILES)})
    stats["count"] = np.array([count])
    return stats


def _quantile_key(q: float) -> str:
    return f"q{int(q * 100):02d}"


def _histogram_quantile(cumsum: np.ndarray, edges: np.ndarray, target: float) -> float:
    idx = int(np.searchsorted(cumsum, target))
    if idx == 0:
        return float(edges[0])
    if idx >= len(cumsum):
        return float(edges[-1])
    before, in_bin = cumsum[idx - 1], cumsum[idx] - cumsum[idx - 1]
    if in_bin == 0:
        return float(edges[idx])
    return float(edges[idx] + (target - before) / in_bin * (edges[idx + 1] - edges[idx]))


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of an episode's (T, H, W, 3) uint8 frames in [0, 1], shape (3, 1, 1), as LeRobot takes
    them: up to 100 evenly spaced frames (more for long episodes), strided below 300 pixels a side."""
    n = len(frames)
    lo, hi, power = IMAGE_SAMPLES
    num = max(min(lo, n), min(int(n**power), hi))
    picked = frames[np.round(np.linspace(0, n - 1, num)).astype(int)]
    h, w = picked.shape[1:3]
    if max(h, w) >= IMAGE_STATS_MAX_SIZE:
        step = int(w / IMAGE_STATS_TARGET) if w > h else int(h / IMAGE_STATS_TARGET)
        picked = picked[:, ::step, ::step]
    pixels = picked.reshape(-1, 3)
    stats = feature_stats(pixels)
    stats["count"] = np.array([len(picked)])  # LeRobot counts images, not pixels
    return {k: v if k == "count" else (v / 255.0).reshape(3, 1, 1) for k, v in stats.items()}


def aggregate_stats(stats_list: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """The global stats of several episodes' (LeRobot's `aggregate_stats`): min of mins, max of maxes, the
    count-weighted mean, the pooled std, and count-weighted quantiles."""
    out = {}
    for key in sorted({k for s in stats_list for k in s}):
        per = [s[key] for s in stats_list if key in s]
        means = np.stack([s["mean"] for s in per])
        variances = np.stack([s["std"] ** 2 for s in per])
        counts = np.stack([s["count"] for s in per])
        total = counts.sum(axis=0)
        while counts.ndim < means.ndim:
            counts = np.expand_dims(counts, -1)
        mean = (means * counts).sum(0) / total
        var = ((variances + (means - mean) ** 2) * counts).sum(0) / total
        agg = {"min": np.min(np.stack([s["min"] for s in per]), 0), "max": np.max(np.stack([s["max"] for s in per]), 0),
               "mean": mean, "std": np.sqrt(var), "count": total}
        for q in (k for k in per[0] if k.startswith("q") and k[1:].isdigit()):
            agg[q] = (np.stack([s[q] for s in per]) * counts).sum(0) / total
        out[key] = agg
    return out


def _jsonable_stats(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def _array_stats(stats: dict) -> dict:
    return {k: {s: np.asarray(v) for s, v in d.items()} for k, d in stats.items()}


# ---------------------------------------------------------------------------------------------------------
# Export


@dataclass
class ExportSummary:
    out: str
    episodes: int
    frames: int
    exported_now: int  # episodes encoded by this run (0: the folder was already up to date)
    seconds: float
    video_files: int
    video_bytes: int


def _features(image_shape: tuple[int, int], video_info: dict | None) -> dict:
    vector = {"dtype": "float32", "shape": [C.STATE_DIM], "names": JOINT_NAMES}
    h, w = image_shape
    return {
        IMAGE_TOP: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                    "info": video_info},
        STATE: dict(vector),
        VELOCITY: dict(vector),
        ACTION: dict(vector, shape=[C.ACTION_DIM]),
        TIMESTAMP: {"dtype": "float32", "shape": [1], "names": None},
        **{k: {"dtype": "int64", "shape": [1], "names": None} for k in INDEX_FEATURES},
    }


def _source_fingerprint(files: list[Path], task: str, camera: str) -> dict:
    """What the export depends on: each episode file's name, size and modification time, the task, the camera."""
    return {"files": [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files], "task": task,
            "camera": camera, "codec": {"vcodec": VIDEO_CODEC, "pix_fmt": VIDEO_PIX_FMT, **VIDEO_OPTIONS}}


def export_lerobot(data: str | Path, out: str | Path, task: str = TASK, camera: str = "top",
                   progress: bool = True) -> ExportSummary:
    """Write the recording in ``data`` (``episode_<i>.hdf5`` files) as a LeRobotDataset v3 folder ``out``.

    Resumable: each episode's video and stats are kept in ``out.episodes/`` as they are done, and a rerun (of the
    same recording) continues there; atomic: ``out`` appears only complete. A complete ``out`` of the same
    recording is left as it is when every file it wrote has its size of then; a damaged one, or one of a changed
    state of the recording (an episode added or re-recorded), is rebuilt, saying why. An ``out`` that holds the
    export of another recording (another folder), or of another task or camera, is refused, as is a folder
    `causal-act export` did not write."""
    data, out = Path(data), Path(out)
    start = time.perf_counter()
    files = episode_files(data)
    if not files:
        raise DatasetError(f"{data}: no episode_<i>.hdf5 files to export")
    fingerprint = _source_fingerprint(files, task, camera)
    recover_dir(out)
    done = _read_provenance(out)
    if done is None and out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} exists and is not a folder written by `causal-act export`; it would be "
                           "replaced: choose another --out")
    if done is not None:
        other = _other_export(done, data, files, task, camera)
        if other:
            raise DatasetError(f"{out} holds the export of {other}; it would be replaced: choose another --out, or "
                               f"remove {out} to export there")
        if done.get("source") == fingerprint:
            damaged = _damaged_files(out, done)
            if not damaged:
                return _summary(out, done, 0, start)
            _note(f"note: {out} is damaged ({damaged}): rebuilt")
        else:
            before = len(done.get("episodes") or [])
            _note(f"note: {out} is the export of an older state of {data} ({before} episode(s) then, {len(files)} "
                  "now, or files re-recorded since): rebuilt")

    work = out.with_name(out.name + ".episodes")
    manifest = work / "manifest.json"
    if work.exists() and (not manifest.exists() or json.loads(manifest.read_text()) != fingerprint):
        shutil.rmtree(work)  # pieces of another recording, or of an older state of this one
    work.mkdir(parents=True, exist_ok=True)
    write_json_atomic(manifest, fingerprint)

    exported_now = 0
    image_shape = None
    for i, path in enumerate(tqdm(files, desc="export: encode episodes", unit="ep", disable=not progress)):
        piece = work / f"episode_{i:06d}.json"
        if piece.exists():
            shape = tuple(json.loads(piece.read_text())["image_shape"])
        else:
            shape = _export_episode(path, camera, work / f"episode_{i:06d}.mp4", piece)
            exported_now += 1
        if image_shape is not None and shape != image_shape:
            raise DatasetError(f"{path}: images are {shape}, earlier episodes {image_shape}")
        image_shape = shape

    with atomic_dir(out) as tmp:
        provenance = _assemble(tmp, files, work, task, camera, image_shape, fingerprint, progress)
    shutil.rmtree(work, ignore_errors=True)
    return _summary(out, provenance, exported_now, start)


def _export_episode(path: Path, camera: str, video: Path, piece: Path) -> tuple[int, int]:
    """Encode one episode's frames and compute its stats; the piece's JSON marks it done (written last)."""
    ep = read_episode(path, cameras=(camera,))
    frames = ep.images[camera]
    h, w = frames.shape[1:3]
    if h % 2 or w % 2:
        raise DatasetError(f"{path}: images are {h}x{w}; {VIDEO_PIX_FMT} video needs an even height and width")
    with atomic_path(video) as tmp:
        encode_video(frames, tmp)
    stats = episode_stats(ep, episode_index=0, first_index=0, task_index=0, frames=frames)
    record = {"length": ep.num_steps, "image_shape": [h, w], "video_duration_s": video_duration_s(video),
              "stats": _jsonable_stats({IMAGE_TOP: stats[IMAGE_TOP]}),
              "attrs": {k: ep.attrs[k] for k in ("seed", "scene", "image_pipeline", "success") if k in ep.attrs}}
    write_json_atomic(piece, record)
    return h, w


def episode_stats(ep: Episode, episode_index: int, first_index: int, task_index: int,
                  frames: np.ndarray | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Stats of every numeric feature of one episode, as LeRobot's `compute_episode_stats` computes them."""
    columns = _frame_columns(ep, episode_index, first_index, task_index)
    stats = {key: feature_stats(value) for key, value in columns.items()}
    for key in (TIMESTAMP, *INDEX_FEATURES):  # 1-D features keep their (1,) shape in LeRobot
        stats[key] = {k: np.asarray(v).reshape(1) for k, v in stats[key].items()}
    if frames is not None:
        stats[IMAGE_TOP] = image_stats(frames)
    return stats


def _frame_columns(ep: Episode, episode_index: int, first_index: int, task_index: int) -> dict[str, np.ndarray]:
    t = ep.num_steps
    return {
        STATE: ep.qpos.astype(np.float32), VELOCITY: ep.qvel.astype(np.float32), ACTION: ep.action.astype(np.float32),
        TIMESTAMP: (np.arange(t) / FPS).astype(np.float32),
        FRAME_INDEX: np.arange(t, dtype=np.int64), EPISODE_INDEX: np.full(t, episode_index, np.int64),
        INDEX: np.arange(first_index, first_index + t, dtype=np.int64), TASK_INDEX: np.full(t, task_index, np.int64),
    }


def encode_video(frames: np.ndarray, path: Path) -> None:
    """(T, H, W, 3) uint8 frames to an MP4 at FPS, with LeRobot's default codec and options."""
    import av  # PyAV: only the commands that read or write video load FFmpeg

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its configuration at info level; errors only
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream(VIDEO_CODEC, FPS, options=dict(VIDEO_OPTIONS))
        stream.pix_fmt, stream.height, stream.width = VIDEO_PIX_FMT, frames.shape[1], frames.shape[2]
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
        container.mux(stream.encode())


def video_duration_s(path: Path) -> float:
    """A video's duration as LeRobot measures it (`get_video_duration_in_s`)."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if stream.duration is not None:
            return float(stream.duration * stream.time_base)
        return float(container.duration / av.time_base)


def video_info(path: Path) -> dict:
    """The ``info`` of a video feature, as LeRobot's `get_video_info` reads it from the first file."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info = {"video.height": stream.height, "video.width": stream.width,
                "video.codec": stream.codec.canonical_name, "video.pix_fmt": stream.pix_fmt,
                "video.is_depth_map": False, "video.fps": int(stream.base_rate), "video.channels": 3,
                "has_audio": len(container.streams.audio) > 0}
    return info


def concatenate_videos(inputs: list[Path], output: Path) -> None:
    """Episode videos back to back in one MP4, packets copied (FFmpeg's concat demuxer, as LeRobot does)."""
    import av

    with tempfile.NamedTemporaryFile("w", suffix=".ffconcat", delete=False) as listing:
        listing.write("ffconcat version 1.0\n")
        listing.writelines(f"file '{p.resolve()}'\n" for p in inputs)
    try:
        with av.open(listing.name, "r", format="concat", options={"safe": "0"}) as src, \
                av.open(str(output), "w", format="mp4", options={"movflags": "faststart"}) as dst:
            streams = {}
            for s in src.streams.video:
                streams[s.index] = dst.add_stream_from_template(template=s, opaque=True)
                streams[s.index].time_base = s.time_base
            for packet in src.demux():
                if packet.stream.index not in streams or packet.dts is None:
                    continue
                packet.stream = streams[packet.stream.index]
                dst.mux(packet)
    finally:
        os.unlink(listing.name)


def _assemble(root: Path, files: list[Path], work: Path, task: str, camera: str, image_shape: tuple[int, int],
              fingerprint: dict, progress: bool) -> dict:
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    pieces = [json.loads((work / f"episode_{i:06d}.json").read_text()) for i in range(len(files))]
    # Video files: episodes back to back, a new file past VIDEO_FILE_SIZE_MB (LeRobot's rule)
    groups: list[list[int]] = [[]]
    size = 0
    for i in range(len(files)):
        ep_size = (work / f"episode_{i:06d}.mp4").stat().st_size
        if groups[-1] and size + ep_size >= VIDEO_FILE_SIZE_MB * 1024**2:
            groups.append([])
            size = 0
        groups[-1].append(i)
        size += ep_size
    video_ref = {}
    for file_index, group in enumerate(tqdm(groups, desc="export: videos", unit="file", disable=not progress)):
        chunk, fidx = divmod(file_index, CHUNKS_SIZE)
        path = root / VIDEO_PATH.format(video_key=IMAGE_TOP, chunk_index=chunk, file_index=fidx)
        path.parent.mkdir(parents=True, exist_ok=True)
        concatenate_videos([work / f"episode_{i:06d}.mp4" for i in group], path)
        offset = 0.0
        for i in group:
            duration = pieces[i]["video_duration_s"]
            video_ref[i] = (chunk, fidx, offset, offset + duration)
            offset += duration

    columns: dict[str, list[np.ndarray]] = {}
    episode_rows, all_stats = [], []
    first = 0
    for i, path in enumerate(tqdm(files, desc="export: frames", unit="ep", disable=not progress)):
        ep = read_episode(path, load_images=False)
        if ep.num_steps != pieces[i]["length"]:
            raise DatasetError(f"{path}: {ep.num_steps} steps, {pieces[i]['length']} when its video was encoded")
        for key, value in _frame_columns(ep, i, first, 0).items():
            columns.setdefault(key, []).append(value)
        stats = episode_stats(ep, episode_index=i, first_index=first, task_index=0)
        stats[IMAGE_TOP] = _array_stats(pieces[i]["stats"])[IMAGE_TOP]
        all_stats.append(stats)
        chunk, fidx, t0, t1 = video_ref[i]
        row = {EPISODE_INDEX: i, "tasks": [task], "length": ep.num_steps, "data/chunk_index": 0,
               "data/file_index": 0, "dataset_from_index": first, "dataset_to_index": first + ep.num_steps,
               f"videos/{IMAGE_TOP}/chunk_index": chunk, f"videos/{IMAGE_TOP}/file_index": fidx,
               f"videos/{IMAGE_TOP}/from_timestamp": t0, f"videos/{IMAGE_TOP}/to_timestamp": t1}
        for key, feature in stats.items():
            for name, value in feature.items():
                row[f"stats/{key}/{name}"] = np.asarray(value).tolist()
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        episode_rows.append(row)
        first += ep.num_steps

    arrays = {}
    for key, parts in columns.items():
        value = np.concatenate(parts)
        if value.ndim == 2:  # a vector feature: LeRobot's Sequence(length=D), a fixed-size list
            arrays[key] = pa.FixedSizeListArray.from_arrays(pa.array(value.reshape(-1)), value.shape[1])
        else:
            arrays[key] = pa.array(value)
    data_path = root / DATA_PATH.format(chunk_index=0, file_index=0)
    data_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(arrays), data_path, compression="snappy")
    episodes_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), episodes_path, compression="snappy")
    pd.DataFrame({TASK_INDEX: [0]}, index=[task]).to_parquet(root / TASKS_PATH)

    first_video = root / VIDEO_PATH.format(video_key=IMAGE_TOP, chunk_index=0, file_index=0)
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE, "total_episodes": len(files),
        "total_frames": first, "total_tasks": 1, "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_SIZE_MB, "video_files_size_in_mb": VIDEO_FILE_SIZE_MB, "fps": FPS,
        "splits": {"train": f"0:{len(files)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
        "features": _features(image_shape, video_info(first_video)),
    }
    (root / INFO_PATH).write_text(json.dumps(info, indent=4) + "\n")
    (root / STATS_PATH).write_text(json.dumps(_jsonable_stats(aggregate_stats(all_stats)), indent=4) + "\n")
    sizes = {p.relative_to(root).as_posix(): p.stat().st_size for p in sorted(root.rglob("*")) if p.is_file()}
    provenance = {"source": fingerprint, "source_folder": str(files[0].parent),
                  "source_path": str(files[0].parent.resolve()), "frames": first,
                  "episodes": [{"file": p.name, **pieces[i]["attrs"]} for i, p in enumerate(files)],
                  "video_files": len(groups), "sizes": sizes}
    (root / PROVENANCE_PATH).write_text(json.dumps(provenance, indent=2) + "\n")
    return provenance


def _note(message: str) -> None:
    print(message, file=sys.stderr)


def _other_export(done: dict, data: Path, files: list[Path], task: str, camera: str) -> str | None:
    """What tells the export described by provenance `done` from the export of `data` asked for: another
    recording (folder), task or camera; None if it is an export of this recording (in any state)."""
    source = done.get("source") or {}
    folder = done.get("source_path") or str(Path(done.get("source_folder", "")).resolve())
    if folder != str(data.resolve()):
        return (f"another recording ({done.get('source_folder')}, {len(done.get('episodes') or [])} episode(s); "
                f"this one: {data}, {len(files)} episode(s))")
    differs = [f"{k} {source.get(k)!r} (this one: {v!r})" for k, v in (("task", task), ("camera", camera))
               if source.get(k) != v]
    return f"{data} with another {' and '.join(differs)}" if differs else None


def _damaged_files(root: Path, done: dict) -> str | None:
    """Which file the export wrote is missing or of another size than then (a truncated video, say), named;
    None when all are as written. An export written before the sizes were recorded counts as damaged."""
    sizes = done.get("sizes")
    if not isinstance(sizes, dict):
        return "written before the export recorded its files' sizes, so it cannot be checked"
    for rel, size in sorted(sizes.items()):
        path = root / rel
        if not path.is_file():
            return f"{path} is missing"
        if path.stat().st_size != size:
            return f"{path} is {path.stat().st_size} bytes, {size} when it was written"
    return None


def _read_provenance(root: Path) -> dict | None:
    try:
        return json.loads((root / PROVENANCE_PATH).read_text())
    except (OSError, ValueError):
        return None


def _summary(out: Path, provenance: dict, exported_now: int, start: float) -> ExportSummary:
    videos = sorted((out / "videos").rglob("*.mp4"))
    return ExportSummary(out=str(out), episodes=len(provenance["episodes"]), frames=int(provenance["frames"]),
                         exported_now=exported_now, seconds=round(time.perf_counter() - start, 2),
                         video_files=len(videos), video_bytes=sum(p.stat().st_size for p in videos))


# ---------------------------------------------------------------------------------------------------------
# Import


def is_lerobot_dataset(path: str | Path) -> bool:
    """True for a folder with ``meta/info.json`` (a LeRobotDataset), False for anything else."""
    return (Path(path) / INFO_PATH).is_file()


def looks_like_lerobot(path: str | Path) -> str | None:
    """For a folder with a LeRobotDataset's parts (meta/, data/chunk-*, videos/) but no ``meta/info.json``: what
    is wrong, to say instead of "no episode files"; None for anything else."""
    path = Path(path)
    parts = [name for name in ("meta", "data", "videos") if (path / name).is_dir()]
    if not parts or (path / INFO_PATH).is_file():
        return None
    return (f"no {INFO_PATH}: the folder has a LeRobotDataset's {', '.join(p + '/' for p in parts)} but not its "
            f"{INFO_PATH} (fps, features, paths), so it cannot be read as one (and it holds no episode_<i>.hdf5 "
            "files either)")


def read_info(root: str | Path) -> dict:
    """``meta/info.json`` of a v3 folder; a DatasetError naming the file for another version or a broken file."""
    path = Path(root) / INFO_PATH
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable JSON file: {exc}") from None
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise DatasetError(f"{path}: codebase_version is '{version}'; only LeRobotDataset v3 folders are read "
                           "(convert older ones with LeRobot's v30 conversion script)")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise DatasetError(f"{path}: missing key '{key}'")
    return info


def check_fits(root: str | Path, info: dict, keys: KeyMapping) -> tuple[int, int]:
    """DatasetError naming the field unless the dataset fits our policies; returns the image (H, W)."""
    path = Path(root) / INFO_PATH
    features = info["features"]
    if info["fps"] != FPS:
        raise DatasetError(f"{path}: 'fps' is {info['fps']}, but the policies act at {FPS} Hz "
                           f"(a control step of {C.CONTROL_DT} s); resample the dataset to {FPS} fps")
    for name, key, width in (("state", keys.state, C.STATE_DIM), ("action", keys.action, C.ACTION_DIM)):
        if key not in features:
            raise DatasetError(f"{path}: no feature '{key}' (for the policy's {name}; features: "
                               f"{sorted(features)}); map another with --lerobot-keys {name}=FEATURE")
        shape = list(features[key].get("shape", []))
        if shape != [width]:
            raise DatasetError(f"{path}: feature '{key}' has shape {shape}, but the policy's {name} is [{width}] "
                               f"(the ALOHA arms' 2 x (6 joints + gripper))")
    if keys.velocity and keys.velocity in features and list(features[keys.velocity].get("shape", [])) != [C.STATE_DIM]:
        raise DatasetError(f"{path}: feature '{keys.velocity}' has shape {features[keys.velocity].get('shape')}, "
                           f"the joint velocities are [{C.STATE_DIM}]; --lerobot-keys velocity=none skips it")
    if keys.image not in features:
        cameras = sorted(k for k, f in features.items() if f.get("dtype") in ("video", "image"))
        raise DatasetError(f"{path}: no feature '{keys.image}' (for the policy's image; cameras: {cameras}); "
                           "map another with --lerobot-keys image=FEATURE")
    feature = features[keys.image]
    shape = list(feature.get("shape", []))
    if feature.get("dtype") not in ("video", "image") or len(shape) != 3:
        raise DatasetError(f"{path}: feature '{keys.image}' is {feature.get('dtype')} of shape {shape}, not an "
                           "image or video of shape [H, W, 3]")
    names = feature.get("names") or ["height", "width", "channels"]
    if list(names)[:1] == ["channels"]:
        shape = shape[1:] + shape[:1]  # (C, H, W) as some converted datasets store it
    if shape[2] != 3:
        raise DatasetError(f"{path}: feature '{keys.image}' has {shape[2]} channels, the policy reads RGB (3)")
    return int(shape[0]), int(shape[1])


def _episodes_table(root: Path) -> list[dict]:
    import pyarrow.parquet as pq

    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise DatasetError(f"{root}: no meta/episodes/chunk-*/file-*.parquet")
    rows = []
    for path in paths:
        try:
            table = pq.read_table(path, columns=None)
        except Exception as exc:  # pyarrow raises its own types for a truncated or foreign file
            raise DatasetError(f"{path}: not a readable parquet file: {exc}") from None
        names = [n for n in table.column_names if not n.startswith("stats/")]
        rows.extend(table.select(names).to_pylist())
    return sorted(rows, key=lambda r: r[EPISODE_INDEX])


def _read_frames(root: Path, info: dict, keys: KeyMapping) -> dict[str, np.ndarray]:
    """The per-frame columns we read, over all data files, in ``index`` order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = sorted((root / "data").glob("*/*.parquet"))
    if not paths:
        raise DatasetError(f"{root}: no data/chunk-*/file-*.parquet")
    wanted = [keys.state, keys.action, EPISODE_INDEX, FRAME_INDEX, INDEX]
    image_is_png = info["features"][keys.image]["dtype"] == "image"
    optional = [k for k in (keys.velocity,) if k and k in info["features"]] + ([keys.image] if image_is_png else [])
    tables = []
    for path in paths:
        try:
            schema = pq.read_schema(path)
            missing = [k for k in wanted if k not in schema.names]
            if missing:
                raise DatasetError(f"{path}: missing column '{missing[0]}'")
            table = pq.read_table(path, columns=wanted + optional)
        except DatasetError:
            raise
        except Exception as exc:
            raise DatasetError(f"{path}: not a readable parquet file: {exc}") from None
        _check_finite(path, table, [k for k in (keys.state, keys.action, keys.velocity) if k in table.column_names])
        tables.append(table)
    table = pa.concat_tables(tables)
    out = {}
    for key in wanted + optional:
        column = table.column(key).combine_chunks()
        if key == keys.image:
            out[key] = np.array(column.field("bytes").to_pylist(), dtype=object)
        elif pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type):
            flat = column.flatten().to_numpy(zero_copy_only=False)
            out[key] = flat.reshape(len(column), -1)
        else:
            out[key] = column.to_numpy(zero_copy_only=False)
    order = np.argsort(out[INDEX], kind="stable")
    return {k: v[order] for k, v in out.items()}


def _check_finite(path: Path, table, columns: list[str]) -> None:
    """Every value of the numeric `columns` is finite, else a DatasetError naming the parquet file, the column
    and the first bad row (its episode and frame), before anything is decoded or cached."""
    import pyarrow as pa

    for key in columns:
        column = table.column(key).combine_chunks()
        nested = pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type)
        values = column.flatten().to_numpy(zero_copy_only=False) if nested else column.to_numpy(zero_copy_only=False)
        try:
            values = np.asarray(values, dtype=np.float64).reshape(len(column), -1)
        except (TypeError, ValueError):
            raise DatasetError(f"{path}: column '{key}' does not hold numbers") from None
        bad = ~np.isfinite(values)
        if bad.any():
            row, col = (int(v) for v in np.argwhere(bad)[0])
            episode = table.column(EPISODE_INDEX)[row].as_py()
            frame = table.column(FRAME_INDEX)[row].as_py()
            raise DatasetError(f"{path}: column '{key}' holds {int(bad.sum())} non-finite value(s) (NaN or Inf), the "
                               f"first at row {row} (episode {episode}, frame {frame}), index {col}")


def _decode_frames(path: Path) -> Iterator[tuple[int, np.ndarray]]:
    """(frame number at FPS from its timestamp, RGB frame) of every frame of a video, in order."""
    import av

    if not path.is_file():
        raise DatasetError(f"{path}: video file not found")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                yield round(float(frame.time) * FPS), frame.to_ndarray(format="rgb24")
    except av.error.FFmpegError as exc:
        raise DatasetError(f"{path}: video cannot be decoded (truncated or corrupt?): {exc}") from None


def read_lerobot(root: str | Path, keys: KeyMapping = KeyMapping(), progress: bool = True) -> Iterator[Episode]:
    """The episodes of a LeRobotDataset v3 folder, one at a time (frames decoded once, in file order), as our
    `Episode` (qpos = state, qvel = velocity or zeros, action, images['top'])."""
    root = Path(root)
    info = read_info(root)
    image_shape = check_fits(root, info, keys)
    episodes = _episodes_table(root)
    frames = _read_frames(root, info, keys)
    provenance = _read_provenance(root) or {}
    source_attrs = provenance.get("episodes", [])
    is_video = info["features"][keys.image]["dtype"] == "video"
    decoders: dict[Path, Iterator] = {}
    pending: dict[Path, tuple[int, np.ndarray] | None] = {}
    bounds = np.searchsorted(frames[INDEX], [[e["dataset_from_index"], e["dataset_to_index"]] for e in episodes])
    for n, ep in enumerate(tqdm(episodes, desc=f"decode {root.name}", unit="ep", disable=not progress)):
        lo, hi = bounds[n]
        length = int(ep["length"])
        where = f"{root}: episode {ep[EPISODE_INDEX]}"
        if hi - lo != length or not np.array_equal(frames[EPISODE_INDEX][lo:hi], np.full(length, ep[EPISODE_INDEX])):
            raise DatasetError(f"{where}: data rows {lo}..{hi} do not match its length {length} in meta/episodes")
        if is_video:
            video = root / info["video_path"].format(
                video_key=keys.image, chunk_index=ep[f"videos/{keys.image}/chunk_index"],
                file_index=ep[f"videos/{keys.image}/file_index"])
            start = round(ep[f"videos/{keys.image}/from_timestamp"] * FPS)
            images = _take_frames(video, decoders, pending, start, length, where)
        else:
            images = np.stack([_decode_png(b, where) for b in frames[keys.image][lo:hi]])
        if images.shape[1:] != (*image_shape, 3):
            raise DatasetError(f"{where}: frames of '{keys.image}' are {images.shape[1:]}, meta/info.json says "
                               f"{(*image_shape, 3)}")
        qpos = frames[keys.state][lo:hi].astype(np.float64)
        qvel = frames[keys.velocity][lo:hi].astype(np.float64) if keys.velocity in frames else np.zeros_like(qpos)
        attrs = {"lerobot": {"root": str(root), EPISODE_INDEX: int(ep[EPISODE_INDEX]), "tasks": ep.get("tasks")}}
        index = int(ep[EPISODE_INDEX])
        if index < len(source_attrs):
            attrs.update({k: v for k, v in source_attrs[index].items() if k != "file"})
        yield Episode(qpos, qvel, frames[keys.action][lo:hi].astype(np.float64), {"top": images}, attrs=attrs)


def _take_frames(video: Path, decoders: dict, pending: dict, start: int, length: int, where: str) -> np.ndarray:
    """Frames start..start+length of a video, decoding it forward once (episodes come in order within a file;
    one that does not is found by decoding the file again from its start)."""
    for attempt in range(2):
        if attempt or video not in decoders:
            decoders[video], pending[video] = _decode_frames(video), None
        out: list[np.ndarray] = []
        while len(out) < length:
            item = pending[video] or next(decoders[video], None)
            pending[video] = None
            if item is None:
                break
            number, frame = item
            want = start + len(out)
            if number < want:
                continue  # a frame of an earlier episode
            if number > want:
                pending[video] = item  # the next episode's, or a gap
                break
            out.append(frame)
        if len(out) == length:
            return np.stack(out)
        if out:
            raise DatasetError(f"{where}: {video} has no frame at {(start + len(out)) / FPS:.4f} s "
                               f"(frame {len(out)} of its {length})")
    raise DatasetError(f"{where}: {video} has no frame at its from_timestamp {start / FPS:.4f} s")


def _decode_png(data: bytes, where: str) -> np.ndarray:
    import imageio.v3 as iio

    try:
        image = iio.imread(data)
    except Exception as exc:
        raise DatasetError(f"{where}: an image cannot be decoded: {exc}") from None
    return image[..., :3] if image.ndim == 3 else np.repeat(image[..., None], 3, axis=-1)


def cache_root() -> Path:
    """Where decoded LeRobot datasets are kept: $CAUSAL_ACT_CACHE, else $XDG_CACHE_HOME/causal-act/lerobot."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "causal-act" / "lerobot"


def _dataset_fingerprint(root: Path, keys: KeyMapping) -> str:
    h = hashlib.sha256(json.dumps(keys.__dict__, sort_keys=True).encode())
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        st = path.stat()
        h.update(f"{path.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def training_cache(root: str | Path, keys: KeyMapping = KeyMapping(), cache: str | Path | None = None,
                   progress: bool = True) -> Path:
    """A folder of HDF5 episodes (our layout) decoded from the LeRobot dataset ``root``, made once and reused
    while the dataset's files and the key mapping are unchanged; written atomically (a killed decode leaves none)."""
    root = Path(root).resolve()
    read_info(root)
    folder = Path(cache or cache_root()) / f"{root.name}-{_dataset_fingerprint(root, keys)}"
    recover_dir(folder)
    if (folder / "complete.json").exists():
        return folder
    with atomic_dir(folder) as tmp:
        count = 0
        for count, ep in enumerate(read_lerobot(root, keys, progress=progress), start=1):
            write_episode(tmp / f"episode_{count - 1}.hdf5", ep)
        write_json_atomic(tmp / "complete.json", {"source": str(root), "keys": keys.__dict__, "episodes": count})
    return folder
