"""Normalisation as a policy's processor: the z-score statistics it carries and its pre- and post-processing steps.

`Normalizer` (LeRobot's normalizer / unnormalizer processor steps in one module) holds the statistics as
buffers (inf until `set`), z-scores qpos, actions (and the oracle's cube pose), scales uint8 images to [0, 1] and
applies ImageNet's mean and std (`preprocess`), and turns the network's normalised actions back into raw ones
(`postprocess`). A policy holds one as its `normalizer` submodule; its statistics keep the names they had when they
were the policy's own buffers ("qpos_mean", not "normalizer.qpos_mean") in state dicts and checkpoints
(`to_checkpoint_names`, `from_checkpoint_names`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from causal_act.policies.act.configuration import CUBE_POSE_DIM, ACTConfig
from causal_act.policies.keys import ACTION, ACTION_IS_PAD, OBS_CUBE_POSE, OBS_IMAGE, OBS_QPOS

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Lower bound on the per-dimension std used for z-scoring (dimensions that never move, e.g. the cube's
# quaternion, would otherwise divide by ~0).
MIN_STD = 1e-2
# Name of a policy's normalizer submodule; its buffers are saved without it.
NORMALIZER = "normalizer"
STAT_NAMES = ("qpos_mean", "qpos_std", "action_mean", "action_std", "cube_pose_mean", "cube_pose_std")


def to_checkpoint_names(state: dict[str, Tensor], prefix: str = "") -> None:
    """Rename, in place and in order, a policy's "<prefix>normalizer.qpos_mean" to "<prefix>qpos_mean"."""
    inner = prefix + NORMALIZER + "."
    items = list(state.items())
    state.clear()
    state.update((prefix + k[len(inner):] if k.startswith(inner) else k, v) for k, v in items)


def from_checkpoint_names(state: dict[str, Tensor], prefix: str = "") -> None:
    """The inverse of `to_checkpoint_names`, in place: "<prefix>qpos_mean" becomes "<prefix>normalizer.qpos_mean"."""
    items = list(state.items())
    state.clear()
    for key, value in items:
        name = key[len(prefix):] if key.startswith(prefix) else None
        state[prefix + NORMALIZER + "." + name if name in STAT_NAMES else key] = value


def checkpoint_names_hook(module: nn.Module, state: dict[str, Tensor], prefix: str, local_metadata: Any) -> None:
    """A policy's state-dict post-hook (`nn.Module.register_state_dict_post_hook`): `to_checkpoint_names`."""
    to_checkpoint_names(state, prefix)


def z_score(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    return (x.float() - mean) / std


def to_unit_range(image: Tensor) -> Tensor:
    """A uint8 image in [0, 255] as float32 in [0, 1]; a float image as float32, as it is."""
    if image.dtype == torch.uint8:
        return image.float() / 255.0
    if image.is_floating_point():
        return image.float()
    raise ValueError(f"batch[{OBS_IMAGE!r}] must be uint8 or float; got {image.dtype}")


class Normalizer(nn.Module):
    """A policy's statistics (persistent buffers) and its pre- and post-processing (module docstring)."""

    def __init__(self, config: ACTConfig) -> None:
        super().__init__()
        self.config = config
        for name, dim in self._dims().items():  # inf = "not set yet"
            self.register_buffer(name + "_mean", torch.full((dim,), math.inf))
            self.register_buffer(name + "_std", torch.full((dim,), math.inf))
        if config.input_mode == "image":
            self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
            self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def _dims(self) -> dict[str, int]:
        dims = {"qpos": self.config.state_dim, "action": self.config.action_dim}
        return {**dims, "cube_pose": CUBE_POSE_DIM} if self.config.input_mode == "oracle" else dims

    def entries(self) -> dict[str, tuple[str, str, int]]:
        """batch key -> (mean buffer name, std buffer name, dim)."""
        keys = {"qpos": OBS_QPOS, "action": ACTION, "cube_pose": OBS_CUBE_POSE}
        return {keys[name]: (name + "_mean", name + "_std", dim) for name, dim in self._dims().items()}

    def set(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Set the z-score statistics: stats[key] = {"mean": (dim,), "std": (dim,)} for key in OBS_QPOS and
        ACTION (and OBS_CUBE_POSE for the oracle). Array-likes are accepted; std is clipped at >= 1e-2."""
        for key, (mean_name, std_name, dim) in self.entries().items():
            if key not in stats:
                raise KeyError(f"set_normalization: stats lack {key!r} (have {sorted(stats)})")
            entry = stats[key]
            for stat in ("mean", "std"):
                if stat not in entry:
                    raise KeyError(f"set_normalization: stats[{key!r}] lacks {stat!r}")
                value = torch.as_tensor(entry[stat], dtype=torch.float32).flatten()
                if value.shape != (dim,):
                    raise ValueError(
                        f"set_normalization: stats[{key!r}][{stat!r}] has shape {tuple(value.shape)}, expected ({dim},)"
                    )
                if not torch.isfinite(value).all():
                    raise ValueError(f"set_normalization: stats[{key!r}][{stat!r}] is not finite")
                if stat == "std":
                    value = value.clamp_min(MIN_STD)
                buf = getattr(self, mean_name if stat == "mean" else std_name)
                buf.copy_(value.to(buf.device))

    def get(self) -> dict[str, dict[str, list[float]]]:
        """The statistics in `set`'s format (std already clipped), as lists for JSON."""
        return {key: {"mean": getattr(self, m).tolist(), "std": getattr(self, s).tolist()}
                for key, (m, s, _) in self.entries().items()}

    def _check_set(self) -> None:
        if torch.isinf(self.qpos_mean).any() or torch.isinf(self.action_mean).any():
            raise RuntimeError("ACTPolicy normalization statistics are not set; call set_normalization(stats)")

    def normalize_actions(self, actions: Tensor) -> Tensor:
        """Raw actions (B, S, A) z-scored (the network's targets), checked against the chunk's shape."""
        actions = z_score(actions, self.action_mean, self.action_std)
        expected = (self.config.chunk_size, self.config.action_dim)
        if actions.ndim != 3 or tuple(actions.shape[1:]) != expected:
            raise ValueError(f"batch[{ACTION!r}] must be (B, {expected[0]}, {expected[1]}); got {tuple(actions.shape)}")
        return actions

    def unnormalize_actions(self, actions: Tensor) -> Tensor:
        return actions.float() * self.action_std + self.action_mean

    def scale_image(self, image: Tensor) -> Tensor:
        """A batch's image (B, 3, H, W), uint8 or float, checked and as float in [0, 1]."""
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"batch[{OBS_IMAGE!r}] must be (B, 3, H, W); got shape {tuple(image.shape)}")
        if tuple(image.shape[-2:]) != tuple(self.config.image_size):
            raise ValueError(
                f"batch[{OBS_IMAGE!r}] is {tuple(image.shape[-2:])} but the config's image_size is "
                f"{tuple(self.config.image_size)}"
            )
        return to_unit_range(image)

    def preprocess(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The network's inputs from a raw batch: qpos (and actions, cube pose) z-scored, the image scaled and
        ImageNet-normalised, each checked; ACTION_IS_PAD passed on. Keys the policy does not read are dropped."""
        self._check_set()
        if OBS_QPOS not in batch:
            raise KeyError(f"batch lacks {OBS_QPOS!r}")
        qpos = z_score(batch[OBS_QPOS], self.qpos_mean, self.qpos_std)  # (B, state_dim)
        if qpos.ndim != 2 or qpos.shape[1] != self.config.state_dim:
            raise ValueError(f"batch[{OBS_QPOS!r}] must be (B, {self.config.state_dim}); got {tuple(qpos.shape)}")
        obs = {OBS_QPOS: qpos}
        if self.config.use_vae and ACTION in batch:
            obs[ACTION] = self.normalize_actions(batch[ACTION])  # (B, S, A)
            if batch.get(ACTION_IS_PAD) is not None:
                obs[ACTION_IS_PAD] = batch[ACTION_IS_PAD]
        if self.config.input_mode == "oracle":
            if OBS_CUBE_POSE not in batch:
                raise KeyError(f"input_mode='oracle' needs batch[{OBS_CUBE_POSE!r}]")
            obs[OBS_CUBE_POSE] = z_score(batch[OBS_CUBE_POSE], self.cube_pose_mean, self.cube_pose_std)  # (B, 7)
        elif self.config.input_mode == "image":
            if OBS_IMAGE not in batch:
                raise KeyError(f"input_mode='image' needs batch[{OBS_IMAGE!r}]")
            obs[OBS_IMAGE] = (self.scale_image(batch[OBS_IMAGE]) - self.image_mean) / self.image_std  # (B, 3, H, W)
        return obs

    def postprocess(self, actions: Tensor) -> Tensor:
        """The network's normalised action chunk (B, S, A) in raw action units, float32."""
        return self.unnormalize_actions(actions)
