"""Policy checkpoints: a directory with model.safetensors (tensors) and config.json (everything else).

    <dir>/model.safetensors   the state dict (parameters and persistent buffers, incl. normalisation stats)
    <dir>/config.json         {"format_version", "policy_type", "config", "backbone_init", "normalization",
                               "image_normalization", "extra", "weights_sha256", "config_sha256"}

"image_normalization" says what the model does to the images it is given (scaling, ImageNet mean / std); how
those images are made (render size, downsampling, quality) is the training data's `ImagePipeline`, stored once,
in extra["dataset"]["image_pipeline"]. Checkpoints written before the rename name the former "image_pipeline";
they still load.

No pickles are written or read. Both files are written to a temporary file in the same directory and moved into
place with os.replace, so a crash never leaves a half-written file under the final name. config.json holds the
SHA-256 of model.safetensors ("weights_sha256") and the SHA-256 of its own content ("config_sha256", over the
canonical JSON of everything else in it, `config_digest`): loading refuses weights changed or damaged since (and
non-finite weights), a config.json edited since (an edited field changes what the model does without touching
the weights) and a config.json with a top-level key it does not know.

Checkpoints saved before a checksum existed still load: without "weights_sha256" (saved before 2ca30bd, whose
config.json names the image normalization "image_pipeline"), and without "config_sha256" (saved before issue 48;
they load with a one-line note that edits cannot be detected, except the shipped models of ``models/``, whose
config.json digests are pinned here, `PINNED_CONFIG_SHA256`). A config.json that writes "image_normalization"
(a key written only since the weights checksum) but lacks "weights_sha256" had it removed: refused.

A policy class usable here has: class attributes `policy_type` (str) and `config_class` (with to_dict /
from_dict), a constructor `(config, load_backbone_weights: bool)`, `.config` and `get_normalization()`, and
optionally a classmethod `upgrade_state_dict(state)` mapping the tensor names of older checkpoints to today's
(ACT's: those saved before its network became the `network` submodule, commit 98f7d75 and earlier, load
bit-for-bit; tests/test_pinned.py).
The policy types are those of `causal_act.policies.factory.POLICIES`.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.torch  # called through the module, so that a wrapped save_file is seen (tests do)
import torch
from safetensors import SafetensorError
from torch import nn

from causal_act.policies.factory import POLICIES, policy_class
from causal_act.utils.io import atomic_path, file_sha256

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
FORMAT_VERSION = 1
WEIGHTS_SHA256 = "weights_sha256"
CONFIG_SHA256 = "config_sha256"
META_KEYS = ("format_version", "policy_type", "config", "backbone_init", "normalization", "image_normalization",
             "extra", WEIGHTS_SHA256, CONFIG_SHA256)
LEGACY_META_KEYS = ("image_pipeline",)  # the former name of "image_normalization"; read, never written
# Written by every save since the weights checksum (2ca30bd; "image_normalization" came after it, df6106b): a
# config.json holding it without "weights_sha256" had its checksum removed.
SAVED_WITH_WEIGHTS_SHA256 = "image_normalization"
# config.json digests (`config_digest`) of checkpoints saved before "config_sha256", by their weights_sha256: the
# shipped models (models/act-cpu, models/causal-act-cpu), whose files stay as they were shipped.
PINNED_CONFIG_SHA256 = {
    "78a2ffa926f2d58c9137d97083f3824d3a6d90771271fe55c9df779a2f316039":
        "158f72ac8b7338dc61d04a538e9c1c2f21b6922d44ece758ab6fd9344e19f879",  # models/act-cpu
    "f29d51953f842f7b7d035808904dcc632ad305280060cb066c3be6f2e8c50dcd":
        "c1719917511538c4d5e02ab35f97b0b56829b5fd4eb57628c21dab4d1ccb04d2",  # models/causal-act-cpu
}


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read: missing or corrupt file, unknown policy, mismatched tensors."""


def _policy_class(policy_type: str) -> type:
    if policy_type not in POLICIES:
        raise CheckpointError(f"unknown policy_type {policy_type!r}; known: {sorted(POLICIES)}")
    return policy_class(policy_type)


def _jsonable(value: Any) -> Any:
    """Tensors / numpy arrays / numpy scalars / paths / tuples -> JSON types (recursively)."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    if hasattr(value, "tolist") and type(value).__module__.startswith("numpy"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def save_checkpoint(directory: str | Path, model: nn.Module, config: Any = None, extra: dict | None = None) -> Path:
    """Write `model` (state dict) and its config + metadata to `directory` (created if needed).

    Args:
        directory: the checkpoint directory.
        model: a policy (see the module docstring).
        config: the policy's config; defaults to `model.config`. It must be the model's (resolved) config.
        extra: JSON-serialisable metadata (training step, data set, seed, ...); returned by `load_checkpoint`.
    Returns the directory.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = model.config if config is None else config
    if config.to_dict() != model.config.to_dict():
        raise ValueError("save_checkpoint: config differs from model.config (pass the model's own config)")

    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    cfg = config.to_dict()
    meta = {
        "format_version": FORMAT_VERSION,
        "policy_type": model.policy_type,
        "config": cfg,
        "backbone_init": cfg.get("backbone_init"),
        "normalization": model.get_normalization(),
        "image_normalization": {
            "input": "uint8 (B, 3, H, W) in [0, 255] or float in [0, 1]; uint8 is divided by 255",
            "image_size": cfg.get("image_size"),
            "mean": [0.485, 0.456, 0.406],
            "std": [0.229, 0.224, 0.225],
            "used": cfg.get("input_mode") == "image",
        },
        "extra": _jsonable(extra or {}),
    }
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"save_checkpoint: metadata/extra is not JSON-serialisable: {exc}") from exc

    with atomic_path(directory / MODEL_FILE) as tmp:
        safetensors.torch.save_file(state, str(tmp), metadata={"format": "pt"})
        meta[WEIGHTS_SHA256] = file_sha256(tmp)
    meta[CONFIG_SHA256] = config_digest(meta)
    text = json.dumps(meta, indent=2, allow_nan=False)
    with atomic_path(directory / CONFIG_FILE) as tmp:
        tmp.write_text(text)
    return directory


def config_digest(meta: dict[str, Any]) -> str:
    """The SHA-256 of a config.json's content without its "config_sha256": of its canonical JSON (sorted keys, no
    spaces), so that re-indenting the file changes nothing and any edit of a value does."""
    content = {k: v for k, v in meta.items() if k != CONFIG_SHA256}
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
                          ).hexdigest()


def _note(message: str) -> None:
    print(message, file=sys.stderr)


def read_checkpoint_metadata(directory: str | Path) -> dict[str, Any]:
    """The parsed config.json of a checkpoint (CheckpointError naming the file if missing or corrupt)."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} is missing")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint file {path} is corrupt (not valid JSON): {exc}") from exc
    for key in ("policy_type", "config"):
        if not isinstance(meta, dict) or key not in meta:
            raise CheckpointError(f"checkpoint file {path} lacks the key {key!r}")
    unknown = sorted(set(meta) - set(META_KEYS) - set(LEGACY_META_KEYS))
    if unknown:
        raise CheckpointError(f"checkpoint file {path}: unknown top-level key(s) {unknown}; "
                              f"allowed: {list(META_KEYS)}")
    return meta


def load_checkpoint(directory: str | Path, map_location: str | torch.device = "cpu",
                    notes: bool = True) -> tuple[nn.Module, Any, dict]:
    """Rebuild a policy from `directory`. Returns (model in eval mode, config, extra).

    notes: print (to stderr) the one-line note on a checkpoint saved before the config checksum (a pool worker
    loading what its parent has loaded already passes False)."""
    model, config, meta, _ = read_checkpoint(directory, map_location, notes)
    return model, config, meta.get("extra", {})


def read_checkpoint(directory: str | Path, map_location: str | torch.device = "cpu",
                    notes: bool = True) -> tuple[nn.Module, Any, dict[str, Any], str]:
    """`load_checkpoint`, with what identifies the checkpoint read in the same pass: (model in eval mode, config,
    the whole parsed config.json, the SHA-256 of model.safetensors). config.json is read once and the weights
    hashed once (`causal_act.policies.loaded.LoadedPolicy` keeps both)."""
    directory = Path(directory)
    meta = read_checkpoint_metadata(directory)
    config_path = directory / CONFIG_FILE
    if WEIGHTS_SHA256 not in meta and SAVED_WITH_WEIGHTS_SHA256 in meta:
        raise CheckpointError(
            f"checkpoint file {config_path} lacks '{WEIGHTS_SHA256}' although it was saved with one (it writes "
            f"'{SAVED_WITH_WEIGHTS_SHA256}', a key of the checkpoints saved since the checksum): it was removed, "
            f"so nothing vouches for {directory / MODEL_FILE}; restore the original config.json")
    try:
        policy_cls = _policy_class(meta["policy_type"])
    except CheckpointError as exc:
        raise CheckpointError(f"checkpoint file {config_path}: {exc}") from None
    try:
        config = policy_cls.config_class.from_dict(meta["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint file {config_path}: invalid 'config': {exc}") from exc

    model_path = directory / MODEL_FILE
    if not model_path.is_file():
        raise CheckpointError(f"checkpoint file {model_path} is missing")
    expected_sha = meta.get(WEIGHTS_SHA256)
    weights_sha = file_sha256(model_path)
    if expected_sha is not None and weights_sha != expected_sha:
        raise CheckpointError(
            f"checkpoint file {model_path} does not match the checksum '{WEIGHTS_SHA256}' in {config_path}: "
            "the weights were changed or damaged after saving (or the two files come from different checkpoints)"
        )
    try:
        state = safetensors.torch.load_file(str(model_path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint file {model_path} is corrupt: {exc}") from exc
    for key, tensor in state.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            bad = int((~torch.isfinite(tensor)).sum())
            raise CheckpointError(f"checkpoint file {model_path}: key {key!r} holds {bad} non-finite value(s) "
                                  "(NaN or Inf); a diverged or damaged model cannot be used")

    model = policy_cls(config, load_backbone_weights=False)
    if hasattr(policy_cls, "upgrade_state_dict"):  # a checkpoint saved before the network was a submodule
        state = policy_cls.upgrade_state_dict(state)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing:
        raise CheckpointError(f"checkpoint file {model_path} lacks key(s) {missing[:10]} (of {len(missing)})")
    if unexpected:
        raise CheckpointError(
            f"checkpoint file {model_path} has unexpected key(s) {unexpected[:10]} (of {len(unexpected)})"
        )
    for key, tensor in state.items():
        if tensor.shape != expected[key].shape:
            raise CheckpointError(
                f"checkpoint file {model_path}: key {key!r} has shape {tuple(tensor.shape)}, "
                f"the model built from {config_path} expects {tuple(expected[key].shape)}"
            )
    model.load_state_dict(state, strict=True)
    _check_normalization_metadata(meta.get("normalization"), model, config_path)
    _check_config_digest(meta, config_path, notes)
    model.to(map_location)
    model.eval()
    return model, config, meta, weights_sha


def _check_config_digest(meta: dict[str, Any], config_path: Path, notes: bool) -> None:
    """config.json must be the one saved (its "config_sha256", or the pinned digest of a shipped model): an
    edited field (graph_site, chunk_size, extra ...) would change results without a word. Checked after every
    other check, so that a field that is invalid or disagrees with the weights is named by its own error."""
    actual = config_digest(meta)
    stored = meta.get(CONFIG_SHA256)
    if stored is None:
        stored = PINNED_CONFIG_SHA256.get(meta.get(WEIGHTS_SHA256))
        if stored is None:
            if notes and WEIGHTS_SHA256 in meta:
                _note(f"note: {config_path} has no '{CONFIG_SHA256}' (saved before the config checksum): edits to it "
                      "cannot be detected")
            elif notes:
                _note(f"note: {config_path} has neither '{WEIGHTS_SHA256}' nor '{CONFIG_SHA256}' (saved before the "
                      "checksums): changes to the weights or to config.json cannot be detected")
            return
        where = "the digest pinned for this shipped model (causal_act.policies.checkpoint.PINNED_CONFIG_SHA256)"
    else:
        where = f"its '{CONFIG_SHA256}'"
    if actual != stored:
        raise CheckpointError(
            f"checkpoint file {config_path} was edited after saving: its content (SHA-256 {actual[:16]}...) does "
            f"not match {where} ({str(stored)[:16]}...); an edited field changes what the model does. Restore the "
            "original config.json (git diff / git checkout for a shipped model), or train a new checkpoint")


def _check_normalization_metadata(stored: Any, model: nn.Module, config_path: Path) -> None:
    """config.json's 'normalization' must be finite numbers and the statistics the weights carry (the model
    normalizes with those: a config.json edited or from another checkpoint would describe another model)."""
    if stored is None or not hasattr(model, "get_normalization"):
        return
    actual = model.get_normalization()
    if not isinstance(stored, dict):
        raise CheckpointError(f"checkpoint file {config_path}: 'normalization' must be an object")
    for key, entry in stored.items():
        for stat, values in (entry.items() if isinstance(entry, dict) else ()):
            try:
                array = np.asarray(values, dtype=np.float64).ravel()
            except (TypeError, ValueError):
                raise CheckpointError(f"checkpoint file {config_path}: 'normalization' {key}.{stat} is not a "
                                      "list of numbers") from None
            bad = np.flatnonzero(~np.isfinite(array))
            if bad.size:
                raise CheckpointError(
                    f"checkpoint file {config_path}: 'normalization' {key}.{stat} holds {bad.size} non-finite "
                    f"value(s) (NaN or Inf), the first at index {bad[0]}; a checkpoint's statistics are finite")
            want = actual.get(key, {}).get(stat)
            if want is not None and (array.shape != (len(want),) or not np.allclose(array, want, rtol=1e-5,
                                                                                   atol=1e-7)):
                raise CheckpointError(
                    f"checkpoint file {config_path}: 'normalization' {key}.{stat} differs from the statistics "
                    f"stored with the weights in {config_path.with_name(MODEL_FILE)} (config.json edited, or "
                    "from another checkpoint)")
