"""Demonstration episodes as HDF5 files in ACT's layout, plus what we know about how they were made.

Layout (ACT's keys first; readers of ACT's sim datasets work on our files):
    /observations/qpos            (T, 14) float64
    /observations/qvel            (T, 14) float64
    /observations/images/top      (T, H, W, 3) uint8, one chunk per frame, lossless gzip
    /action                       (T, 14) float64
    /observations/cube_pose       (T, 7)  true cube pose (ours: the state oracle and diagnostics use it)
    /sim/qpos, /sim/qvel          (T, nq), (T, nv) full MuJoCo state (ours: exact re-rendering)
    attrs: sim=True, format, scene (JSON), seed, max_reward, success, image_pipeline (JSON), versions (JSON)
Observation t is what the policy saw before it took action t.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from causal_act.sim.constants import ACTION_DIM, STATE_DIM
from causal_act.utils.io import atomic_path

FORMAT = "causal-act/episode-v1"
QPOS, QVEL, ACTION = "/observations/qpos", "/observations/qvel", "/action"
IMAGES = "/observations/images"
CUBE_POSE = "/observations/cube_pose"
SIM_QPOS, SIM_QVEL = "/sim/qpos", "/sim/qvel"
GZIP_LEVEL = 4  # lossless; rendered frames compress well and level 4 keeps recording fast


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message names the file and the key."""


@dataclass
class Episode:
    qpos: np.ndarray  # (T, 14)
    qvel: np.ndarray  # (T, 14)
    action: np.ndarray  # (T, 14)
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (T, H, W, 3) uint8
    cube_pose: np.ndarray | None = None  # (T, 7)
    sim_qpos: np.ndarray | None = None
    sim_qvel: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)  # JSON attributes already decoded

    @property
    def num_steps(self) -> int:
        return len(self.action)


def write_episode(path: str | Path, episode: Episode) -> None:
    """Write atomically: the file appears under its name only once complete."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["sim"] = True
        f.attrs["format"] = FORMAT
        for key, value in episode.attrs.items():
            f.attrs[key] = json.dumps(value) if isinstance(value, (dict, list)) else value
        f.create_dataset(QPOS, data=episode.qpos)
        f.create_dataset(QVEL, data=episode.qvel)
        f.create_dataset(ACTION, data=episode.action)
        for cam, frames in episode.images.items():
            _, h, w, c = frames.shape
            f.create_dataset(
                f"{IMAGES}/{cam}", data=frames, chunks=(1, h, w, c), compression="gzip",
                compression_opts=GZIP_LEVEL, shuffle=False,
            )
        if episode.cube_pose is not None:
            f.create_dataset(CUBE_POSE, data=episode.cube_pose)
        if episode.sim_qpos is not None:
            f.create_dataset(SIM_QPOS, data=episode.sim_qpos)
            f.create_dataset(SIM_QVEL, data=episode.sim_qvel)


_JSON_ATTRS = ("scene", "distractors", "image_pipeline", "versions", "expert", "machine")


def read_attrs(path: str | Path) -> dict:
    """Attributes only (fast): used to resume recordings and to check seed overlaps."""
    with open_episode(path) as f:
        return _decode_attrs(path, f)


def read_episode(path: str | Path, cameras: tuple[str, ...] | None = None, load_images: bool = True) -> Episode:
    """Read and validate one episode (ours or ACT's). ``cameras=None`` loads every camera present."""
    path = Path(path)
    with open_episode(path) as f:
        for key in (QPOS, QVEL, ACTION):
            if key not in f:
                raise DatasetError(f"{path}: missing key '{key}'")
        qpos, qvel, action = (_read(path, f, k) for k in (QPOS, QVEL, ACTION))
        steps = len(action)
        if steps == 0:
            raise DatasetError(f"{path}: key '{ACTION}' has no steps (a zero-length episode cannot be trained on)")
        for key, arr, width in ((QPOS, qpos, STATE_DIM), (QVEL, qvel, STATE_DIM), (ACTION, action, ACTION_DIM)):
            if arr.ndim != 2 or arr.shape != (steps, width):
                raise DatasetError(f"{path}: key '{key}' has shape {arr.shape}, expected ({steps}, {width})")
            _check_finite(path, key, arr)
        images = {}
        if load_images:
            present = list(f[IMAGES].keys()) if IMAGES in f else []
            wanted = present if cameras is None else list(cameras)
            for cam in wanted:
                key = f"{IMAGES}/{cam}"
                if key not in f:
                    raise DatasetError(f"{path}: missing key '{key}' (cameras present: {present})")
                frames = _read(path, f, key)
                if frames.ndim != 4 or frames.shape[0] != steps or frames.shape[3] != 3 or frames.dtype != np.uint8:
                    raise DatasetError(
                        f"{path}: key '{key}' has shape {frames.shape} {frames.dtype}, "
                        f"expected ({steps}, H, W, 3) uint8"
                    )
                images[cam] = frames
        optional = {k: (_read(path, f, k) if k in f else None) for k in (CUBE_POSE, SIM_QPOS, SIM_QVEL)}
        for key in (CUBE_POSE, SIM_QPOS, SIM_QVEL):
            if optional[key] is not None and len(optional[key]) != steps:
                raise DatasetError(f"{path}: key '{key}' has {len(optional[key])} steps, expected {steps}")
        if optional[CUBE_POSE] is not None:
            _check_finite(path, CUBE_POSE, optional[CUBE_POSE])
        attrs = _decode_attrs(path, f)
    return Episode(qpos, qvel, action, images, optional[CUBE_POSE], optional[SIM_QPOS], optional[SIM_QVEL], attrs)


def episode_files(directory: str | Path) -> list[Path]:
    """Episode files of a dataset folder in index order (``episode_<i>.hdf5``, ACT's naming)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DatasetError(f"dataset folder not found: {directory}")
    files = [p for p in directory.glob("episode_*.hdf5") if p.stem.split("_")[-1].isdigit()]
    return sorted(files, key=lambda p: int(p.stem.split("_")[-1]))


def open_episode(path: str | Path) -> h5py.File:
    """The episode file opened for reading; a DatasetError naming the file if it is missing or not HDF5."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {exc}") from None


def _read(path: Path, f: h5py.File, key: str) -> np.ndarray:
    try:
        return f[key][()]
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"{path}: key '{key}' cannot be read (truncated or corrupt?): {exc}") from None


def _check_finite(path: Path, key: str, arr: np.ndarray) -> None:
    """Numbers only, and no NaN or Inf: one would silently poison the normalization, the losses or a rollout."""
    if arr.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: key '{key}' holds {arr.dtype} values, expected numbers")
    bad = ~np.isfinite(arr)
    if bad.any():
        first = np.argwhere(bad)[0]
        where = f"step {int(first[0])}" + (f", column {int(first[1])}" if len(first) > 1 else "")
        raise DatasetError(f"{path}: key '{key}' holds {int(bad.sum())} non-finite value(s) (NaN or Inf), "
                           f"the first at {where}")


def _decode_attrs(path, f: h5py.File) -> dict:
    attrs = {}
    for key, value in f.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        if key in _JSON_ATTRS and isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                raise DatasetError(f"{path}: attribute '{key}' is not valid JSON") from None
        elif isinstance(value, np.generic):
            value = value.item()
        attrs[key] = value
    return attrs
