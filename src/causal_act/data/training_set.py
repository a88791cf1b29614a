"""Demonstrations as training samples: (qpos_t, image_t, action chunk t..t+S) with padding past the end.

The whole dataset is held in memory at training size when it fits (a 50-episode 120 x 160 dataset is 1.2 GB
of uint8 frames); otherwise frames are read from the HDF5 files on demand (one chunk per frame).
Sampling follows ACT: an episode uniformly, then a timestep uniformly within it.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from causal_act.data.hdf5 import CUBE_POSE, IMAGES, DatasetError, episode_files, open_episode, read_episode
from causal_act.data.lerobot import KeyMapping, is_lerobot_dataset, looks_like_lerobot, training_cache
from causal_act.policies import keys as K

STD_FLOOR = 1e-2  # ACT clips the normalization std here so constant joints do not blow up


@dataclass
class Demonstrations:
    files: list[Path]
    qpos: list[np.ndarray]  # per episode (T, 14)
    action: list[np.ndarray]  # per episode (T, 14)
    cube_pose: list[np.ndarray | None]
    images: list[np.ndarray] | None  # per episode (T, H, W, 3) uint8, or None when read lazily
    attrs: list[dict]
    camera: str = "top"
    image_shape: tuple[int, int] | None = None  # (H, W)
    _handles: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.files)

    @property
    def seeds(self) -> list[int]:
        return [int(a["seed"]) for a in self.attrs if "seed" in a]

    @property
    def image_pipeline(self) -> dict | None:
        return self.attrs[0].get("image_pipeline") if self.attrs else None

    @property
    def scene(self) -> dict | None:
        return self.attrs[0].get("scene") if self.attrs else None

    def frame(self, episode: int, t: int) -> np.ndarray:
        if self.images is not None:
            return self.images[episode][t]
        handle = self._handles.get(episode)
        if handle is None:
            handle = self._handles[episode] = open_episode(self.files[episode])
        key = f"{IMAGES}/{self.camera}"
        try:
            return handle[key][t]
        except (OSError, KeyError, ValueError) as exc:
            raise DatasetError(f"{self.files[episode]}: key '{key}' frame {t} cannot be read "
                               f"(truncated or corrupt?): {exc}") from None


def load_demonstrations(directory: str | Path, camera: str = "top", load_images: bool = True,
                        in_memory: bool | None = None, lerobot_keys: str | None = None) -> Demonstrations:
    """Read and validate every episode of a dataset folder; all must share one image pipeline and size.

    A LeRobotDataset v3 folder (``meta/info.json``) is read through its training cache: its videos decoded once
    into HDF5 episodes (`causal_act.data.lerobot.training_cache`; ``lerobot_keys`` maps its features)."""
    if is_lerobot_dataset(directory):
        source = Path(directory)
        cache = training_cache(directory, KeyMapping.parse(lerobot_keys))
        try:
            return load_demonstrations(cache, camera, load_images, in_memory)
        except DatasetError as exc:  # a cache that does not read back is dropped: the next run decodes anew
            shutil.rmtree(cache, ignore_errors=True)
            raise DatasetError(f"{source}: its decoded training cache is refused ({exc}); the cache was removed"
                               ) from None
    files = episode_files(directory)
    if not files:
        hint = looks_like_lerobot(directory)
        raise DatasetError(f"{directory}: {hint}" if hint else f"{directory}: no episode_<i>.hdf5 files")
    qpos, action, cube, attrs, images = [], [], [], [], []
    image_shape = None
    if in_memory is None and load_images:
        in_memory = _fits_in_memory(files, camera)
    for path in files:
        eager = bool(load_images and in_memory)  # images read now (else per frame, by `Demonstrations.frame`)
        ep = read_episode(path, cameras=(camera,) if eager else (), load_images=eager)
        if load_images and not in_memory:
            with open_episode(path) as f:
                key = f"{IMAGES}/{camera}"
                if key not in f:
                    raise DatasetError(f"{path}: missing key '{key}'")
                shape = f[key].shape[1:3]
        elif load_images:
            shape = ep.images[camera].shape[1:3]
            images.append(ep.images[camera])
        else:
            shape = None
        if shape is not None:
            if image_shape is None:
                image_shape = tuple(shape)
            elif tuple(shape) != image_shape:
                raise DatasetError(f"{path}: images are {tuple(shape)}, other episodes {image_shape}")
        if attrs and ep.attrs.get("image_pipeline") != attrs[0].get("image_pipeline"):
            raise DatasetError(f"{path}: image pipeline {ep.attrs.get('image_pipeline')} differs from {files[0]}")
        qpos.append(ep.qpos.astype(np.float32))
        action.append(ep.action.astype(np.float32))
        cube.append(None if ep.cube_pose is None else ep.cube_pose.astype(np.float32))
        attrs.append(ep.attrs)
    return Demonstrations(files, qpos, action, cube, images if (load_images and in_memory) else None, attrs,
                          camera, image_shape)


def _fits_in_memory(files: list[Path], camera: str) -> bool:
    total = 0
    for path in files:
        with open_episode(path) as f:  # the reader's error, naming the file, for a truncated or foreign file
            key = f"{IMAGES}/{camera}"
            if key in f:
                total += int(np.prod(f[key].shape))
    try:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return True
    return total < 0.5 * available


def split_episodes(n: int, val_fraction: float = 0.2, seed: int = 0) -> tuple[list[int], list[int]]:
    """ACT's 80/20 split by episode, shuffled by a fixed seed (independent of the training seed)."""
    if n < 2:
        return list(range(n)), list(range(n))  # too few to hold any out: validate on the training episodes
    order = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(val_fraction * n)))
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


def normalization_stats(demos: Demonstrations, episodes: list[int]) -> dict[str, dict[str, list[float]]]:
    """z-score statistics of qpos and actions over the training episodes (std floored at 1e-2)."""
    qpos = np.concatenate([demos.qpos[i] for i in episodes])
    action = np.concatenate([demos.action[i] for i in episodes])
    stats = {
        K.OBS_QPOS: {"mean": qpos.mean(0), "std": np.maximum(qpos.std(0), STD_FLOOR)},
        K.ACTION: {"mean": action.mean(0), "std": np.maximum(action.std(0), STD_FLOOR)},
    }
    cubes = [demos.cube_pose[i] for i in episodes if demos.cube_pose[i] is not None]
    if len(cubes) == len(episodes):
        cube = np.concatenate(cubes)
        stats[K.OBS_CUBE_POSE] = {"mean": cube.mean(0), "std": np.maximum(cube.std(0), STD_FLOOR)}
    return {k: {s: v.astype(float).tolist() for s, v in d.items()} for k, d in stats.items()}


def require_cube_pose(demos: Demonstrations, episodes: list[int] | None = None) -> None:
    """DatasetError naming the dataset, an episode file and the key unless every episode (of `episodes`, default
    all) stores the true cube pose, which the state-oracle policy reads."""
    episodes = list(range(len(demos))) if episodes is None else list(episodes)
    missing = [demos.files[i] for i in episodes if demos.cube_pose[i] is None]
    if missing:
        raise DatasetError(
            f"dataset {missing[0].parent}: the state-oracle policy (input_mode='oracle') needs '{CUBE_POSE}', "
            f"which {len(missing)} of its {len(episodes)} episode file(s) lack (e.g. {missing[0].name})"
        )


class ChunkSampler:
    """Batches of training samples from a subset of episodes.

    Images come as (B, 3, H, W) uint8 in the memory format of the model they feed: ``channels_last`` (the default)
    is a view of the stacked (B, H, W, 3) frames, no copy; otherwise a contiguous copy. A convolution runs in
    channels_last when its input is, so a contiguous model fed the view would still run channels_last kernels.
    """

    def __init__(self, demos: Demonstrations, episodes: list[int], chunk_size: int, use_images: bool = True,
                 use_cube_pose: bool = False, channels_last: bool = True):
        if not episodes:
            raise ValueError("no episodes to sample from")
        self.demos, self.episodes, self.chunk = demos, list(episodes), chunk_size
        self.use_images, self.use_cube_pose, self.channels_last = use_images, use_cube_pose, channels_last
        if use_cube_pose:
            require_cube_pose(demos, self.episodes)

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> list[tuple[int, int]]:
        eps = rng.choice(self.episodes, size=batch_size)
        return [(int(e), int(rng.integers(len(self.demos.action[e])))) for e in eps]

    def fixed_indices(self, every: int = 10) -> list[tuple[int, int]]:
        """A deterministic validation set: every ``every``-th timestep of each episode."""
        return [(e, t) for e in self.episodes for t in range(0, len(self.demos.action[e]), every)]

    def batch(self, indices: list[tuple[int, int]]) -> dict[str, torch.Tensor]:
        d, S = self.demos, self.chunk
        B = len(indices)
        actions = np.zeros((B, S, d.action[0].shape[1]), np.float32)
        is_pad = np.ones((B, S), bool)
        qpos = np.stack([d.qpos[e][t] for e, t in indices])  # (B, 14)
        for b, (e, t) in enumerate(indices):
            chunk = d.action[e][t : t + S]  # (<=S, 14)
            actions[b, : len(chunk)] = chunk
            is_pad[b, : len(chunk)] = False
        out = {K.OBS_QPOS: torch.from_numpy(qpos), K.ACTION: torch.from_numpy(actions),
               K.ACTION_IS_PAD: torch.from_numpy(is_pad)}
        if self.use_images:
            frames = np.stack([d.frame(e, t) for e, t in indices])  # (B, H, W, 3) uint8
            image = torch.from_numpy(frames).permute(0, 3, 1, 2)  # (B, 3, H, W) uint8, channels_last in memory
            out[K.OBS_IMAGE] = image if self.channels_last else image.contiguous()
        if self.use_cube_pose:
            out[K.OBS_CUBE_POSE] = torch.from_numpy(np.stack([d.cube_pose[e][t] for e, t in indices]))
        return out
