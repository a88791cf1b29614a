"""A checkpoint read once: the policy, its config and metadata, its identity and the images it was trained on.

    policy = load_policy("runs/act")          # a run folder (its best/), a checkpoint directory, a LeRobot
                                              # plugin folder or an exported .onnx file
    policy.weights_sha, policy.config_sha     # what resumed results must share
    policy.image_pipeline()                   # the ImagePipeline of its training data

Every rollout job (`causal_act.evaluation.evaluate`, `.graphs`, `.sensitivity`, `causal_act.search.run`, the
study's stages) takes a `LoadedPolicy`: a command loads its checkpoint once, and a job that runs in this process
reuses this copy. One load reads config.json once and hashes model.safetensors once (`read_checkpoint`).

No MuJoCo here (the image pipeline is `causal_act.sim.pipeline`'s dataclass, which imports no simulator).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from causal_act.interop import is_lerobot_policy, is_onnx, load_any
from causal_act.policies.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    load_checkpoint,
    read_checkpoint,
    read_checkpoint_metadata,
)
from causal_act.sim.pipeline import ImagePipeline
from causal_act.utils.io import file_sha256, settings_key

LEROBOT_LAST = Path("checkpoints") / "last" / "pretrained_model"  # in a lerobot-train output folder
SHA_DIGITS = 16  # a checkpoint's weights are named by the first 16 hex digits of their SHA-256


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory or ONNX file, a run folder (whose best/ checkpoint is used), or a lerobot-train
    output folder (its checkpoints/last/pretrained_model)."""
    path = Path(path)
    if (path / CONFIG_FILE).exists() or (path / MODEL_FILE).exists() or (is_onnx(path) and path.is_file()):
        return path
    if (path / "best").is_dir():
        return path / "best"
    if (path / LEROBOT_LAST).is_dir():  # a lerobot-train output folder: its last checkpoint
        return path / LEROBOT_LAST
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    raise FileNotFoundError(
        f"{path} is neither a checkpoint directory (with {CONFIG_FILE} and {MODEL_FILE}) nor a run folder "
        "with a best/ checkpoint"
    )


def run_folder(ckpt: str | Path) -> Path:
    """Where a checkpoint's default outputs go: the run folder RUN for RUN, RUN/best or RUN/last; else the
    checkpoint directory itself."""
    ckpt = Path(ckpt)
    if is_onnx(ckpt):  # an exported file: a folder beside it, named after it
        return ckpt.with_name(f"{ckpt.stem}-onnx")
    return ckpt.parent if ckpt.name in ("best", "last") else ckpt


def checkpoint_identity(ckpt_dir: str | Path) -> tuple[str, str]:
    """(weights hash, config hash) of a checkpoint directory or ONNX file, without loading it: the SHA-256 of
    model.safetensors and a settings key of the whole config.json (normalization and extra included), so that no
    change of either resumes old results. `load_policy` gets the same pair from its one read."""
    ckpt_dir = Path(ckpt_dir)
    if is_onnx(ckpt_dir):  # the whole file is the model; its metadata holds the config
        from causal_act.interop.onnx import read_onnx_metadata

        return file_sha256(ckpt_dir)[:SHA_DIGITS], settings_key(read_onnx_metadata(ckpt_dir))
    if is_lerobot_policy(ckpt_dir):
        meta = json.loads((ckpt_dir / CONFIG_FILE).read_text())
    else:
        meta = read_checkpoint_metadata(ckpt_dir)
    return file_sha256(ckpt_dir / MODEL_FILE)[:SHA_DIGITS], settings_key(meta)


def load_model(path: str | Path, notes: bool = True):
    """(model, config, extra) of one of our checkpoints (`notes`: say what an older one lacks), or of an ONNX
    export or a LeRobot plugin folder (`causal_act.interop.load_any`)."""
    if is_onnx(path) or is_lerobot_policy(path):
        return load_any(path)
    return load_checkpoint(path, notes=notes)


@dataclass(frozen=True)
class LoadedPolicy:
    """A checkpoint read once: what every rollout job (evaluation, search, sensitivity) needs of it.

        policy = LoadedPolicy.load("runs/act")    # or load_policy("runs/act")
    """

    ckpt_dir: Path  # the checkpoint directory (RUN/best for a run folder), or the .onnx file
    run_dir: Path  # where the checkpoint's default outputs go (`run_folder`)
    model: nn.Module  # the policy, in eval mode
    config: Any  # its config (ACTConfig / CausalACTConfig)
    extra: dict  # its training metadata (step, seed, dataset)
    weights_sha: str  # `checkpoint_identity`: the weights' and the whole config.json's hashes, which resumed
    config_sha: str  # results must share

    @classmethod
    def load(cls, ckpt: str | Path) -> "LoadedPolicy":
        """Read a checkpoint directory, run folder (its best/), LeRobot plugin folder or ONNX file once."""
        ckpt_dir = resolve_checkpoint(ckpt)
        run_dir = run_folder(ckpt_dir)
        if is_onnx(ckpt_dir) or is_lerobot_policy(ckpt_dir):
            model, config, extra = load_any(ckpt_dir)  # fails early, with the file named, on a bad checkpoint
            return cls(ckpt_dir, run_dir, model, config, extra, *checkpoint_identity(ckpt_dir))
        model, config, meta, weights_sha = read_checkpoint(ckpt_dir)  # config.json read once, weights hashed once
        return cls(ckpt_dir, run_dir, model, config, meta.get("extra", {}), weights_sha[:SHA_DIGITS],
                   settings_key(meta))

    @property
    def identity(self) -> tuple[str, str]:
        """(weights hash, config hash): what results of this checkpoint carry (`checkpoint_identity`)."""
        return self.weights_sha, self.config_sha

    @property
    def takes_graph(self) -> bool:
        return self.model.takes_graph

    def image_pipeline(self, requested=None, fallback: dict | None = None) -> ImagePipeline:
        """The ImagePipeline to roll the policy out with: the one of its training data.

        `requested` (an ImagePipeline or a dict of some of its fields, None entries ignored) is what the user asked
        for; any field that differs from the checkpoint's is an error. A checkpoint without pipeline metadata uses
        `fallback` (a whole stored pipeline, e.g. a dataset's) or else `requested`; for an image policy one of the
        three is required. The pipeline must make the images the policy reads.
        """
        config = self.config
        if isinstance(requested, ImagePipeline):
            requested = requested.to_dict()
        requested = {k: v for k, v in (requested or {}).items() if v is not None}
        stored = (self.extra.get("dataset") or {}).get("image_pipeline") or fallback
        if stored is not None:
            pipeline = ImagePipeline.from_dict(stored)
            have = pipeline.to_dict()
            plain = {k: list(v) if isinstance(v, tuple) else v for k, v in requested.items()}  # as JSON loads them
            diffs = [f"{k}: {v} vs {have.get(k)}" for k, v in plain.items() if v != have.get(k)]
            if diffs:
                raise ValueError(
                    f"the requested image pipeline {requested} differs from the checkpoint's training pipeline "
                    f"{have} ({'; '.join(diffs)}); a policy must see images made exactly as in training"
                )
        elif requested:
            pipeline = ImagePipeline(requested.get("image_size", config.image_size), requested.get("render_size"),
                                     requested.get("quality", "fast"))
        elif config.input_mode == "image":
            raise ValueError(
                "the checkpoint's metadata has no extra['dataset']['image_pipeline'], so the images its policy was "
                "trained on are unknown; give the pipeline explicitly (image size, render size, quality)"
            )
        else:  # blind / oracle policies read no image: the pipeline only shapes the videos
            pipeline = ImagePipeline(tuple(config.image_size))
        if config.input_mode == "image" and tuple(pipeline.image_size) != tuple(config.image_size):
            raise ValueError(f"the image pipeline {pipeline.to_dict()} makes {pipeline.image_size} images but the "
                             f"policy reads {tuple(config.image_size)}")
        return pipeline


load_policy = LoadedPolicy.load  # the usual spelling: policy = load_policy("runs/act")
