"""A policy as one ONNX graph (`causal-act export --format onnx`) and that graph run by onnxruntime.

    export_onnx("models/causal-act-cpu", "out/causal_act.onnx", graph="best")
    model, config, extra = load_onnx_policy("out/causal_act.onnx")   # what `causal-act eval --ckpt X.onnx` runs

The exported graph is the whole query of the policy, with its causal graph fixed (Causal-ACT's g is a constant of
the file, not an input): inputs ``state`` (B, state_dim) float32, raw joint positions, and ``image`` (B, 3, H, W)
uint8, the top camera (absent for a policy that reads no image); output ``action_chunk`` (B, chunk_size,
action_dim) float32, raw joint targets, with z = 0 as at inference. Normalisation (z-scores, ImageNet mean/std) is
inside. The batch size is free. The file's metadata ("causal_act") holds the policy's type, config and training
metadata (its image pipeline and seeds, so that `causal-act eval` renders the same images and checks its seeds),
the graph it was exported with, and the SHA-256 of the checkpoint's weights.

`verify_onnx` runs both on given observations and returns the largest absolute difference of the chunks.
onnx / onnxruntime are the optional extra ``causal-act[onnx]``. The export traces the policy with torch's
TorchScript-based exporter (``dynamo=False``: no onnxscript needed; `torch.export` refuses the policy's checks of
its statistics and shapes, which are data-dependent branches that tracing runs once, on the example).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from causal_act.policies.keys import OBS_IMAGE, OBS_QPOS

METADATA_KEY = "causal_act"
STATE_INPUT, IMAGE_INPUT, OUTPUT = "state", "image", "action_chunk"
OPSET = 18


def _require(module: str):
    try:
        return __import__(module)
    except ImportError:
        raise RuntimeError(f"{module} is not installed: pip install 'causal-act[onnx]'") from None


class QueryModule(nn.Module):
    """One query of a policy under a fixed graph: (state, image) -> raw action chunk (B, S, A), z = 0."""

    def __init__(self, policy: nn.Module, feature_mask: torch.Tensor | None):
        super().__init__()
        self.policy = policy
        self.uses_image = policy.config.input_mode == "image"
        self.register_buffer("feature_mask", feature_mask, persistent=False)

    def forward(self, state: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        batch = {OBS_QPOS: state}
        if self.uses_image:
            batch[OBS_IMAGE] = image
        pred, _ = self.policy.forward(batch, self.feature_mask)  # normalised (B, S, A); no actions: z = 0
        return self.policy.normalizer.postprocess(pred)  # (B, S, A) raw


@dataclass(frozen=True)
class OnnxExport:
    path: Path
    max_abs_diff: float  # onnxruntime against torch on the check observations
    seconds: float
    bytes: int


def example_inputs(config, batch: int = 1, seed: int = 0) -> dict[str, np.ndarray]:
    """Random observations of a policy's input shapes (state about the arms' range, image uint8)."""
    rng = np.random.default_rng(seed)
    inputs = {STATE_INPUT: rng.normal(0.0, 0.5, (batch, config.state_dim)).astype(np.float32)}
    if config.input_mode == "image":
        h, w = config.image_size
        inputs[IMAGE_INPUT] = rng.integers(0, 256, (batch, 3, h, w), dtype=np.uint8)
    return inputs


def torch_chunk(policy: nn.Module, feature_mask, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """The policy's raw chunk (B, S, A) in torch for ONNX-style inputs."""
    batch = {OBS_QPOS: torch.from_numpy(inputs[STATE_INPUT])}
    if IMAGE_INPUT in inputs:
        batch[OBS_IMAGE] = torch.from_numpy(inputs[IMAGE_INPUT])
    with torch.inference_mode():
        return policy.predict_chunk(batch, feature_mask=feature_mask).numpy()


def session(path: str | Path, threads: int | None = None):
    """An onnxruntime CPU session of `path` (threads: intra-op threads, None = onnxruntime's default)."""
    ort = _require("onnxruntime")
    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def verify_onnx(path: str | Path, policy: nn.Module, feature_mask, inputs: dict[str, np.ndarray]) -> float:
    """Largest |onnxruntime - torch| over the action chunks of `inputs`."""
    got = session(path).run([OUTPUT], inputs)[0]
    want = torch_chunk(policy, feature_mask, inputs)
    if got.shape != want.shape:
        raise RuntimeError(f"{path}: onnxruntime gives chunks of shape {got.shape}, torch {want.shape}")
    return float(np.abs(got - want).max())


def read_onnx_metadata(path: str | Path) -> dict[str, Any]:
    """The "causal_act" metadata of an exported file (ValueError naming the file if it has none)."""
    onnx = _require("onnx")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ONNX file not found: {path}")
    model = onnx.load(str(path), load_external_data=False)
    for entry in model.metadata_props:
        if entry.key == METADATA_KEY:
            return json.loads(entry.value)
    raise ValueError(f"{path} has no '{METADATA_KEY}' metadata: not written by `causal-act export --format onnx`")


@dataclass(frozen=True)
class OnnxConfig:
    """What the evaluation reads of a policy's config (`PolicyRunner`, the image pipeline check)."""

    chunk_size: int
    input_mode: str
    image_size: tuple[int, int]
    state_dim: int
    action_dim: int


class OnnxPolicy:
    """An exported file run by onnxruntime with the interface `PolicyRunner` uses: `config`, `predict_chunk`.

    Its graph is fixed in the file, so it takes none (`takes_graph` False, `--graph` refused)."""

    takes_graph = False

    def __init__(self, path: str | Path, threads: int | None = None):
        self.path = Path(path)
        self.meta = read_onnx_metadata(self.path)
        self.policy_type = f"onnx:{self.meta['policy_type']}"
        c = self.meta["config"]
        self.config = OnnxConfig(int(c["chunk_size"]), c["input_mode"], tuple(c["image_size"]), int(c["state_dim"]),
                                 int(c["action_dim"]))
        self.session = session(self.path, threads if threads is not None else torch.get_num_threads())

    def eval(self) -> "OnnxPolicy":
        return self

    def graph_mask(self, graph):
        raise ValueError(f"{self.path}: the graph of an ONNX export is fixed in the file "
                         f"({(self.meta.get('graph') or {}).get('name')}); evaluate it without --graph")

    def predict_chunk(self, batch: dict, feature_mask=None) -> torch.Tensor:
        if feature_mask is not None:
            self.graph_mask(feature_mask)
        inputs = {STATE_INPUT: batch[OBS_QPOS].detach().cpu().float().numpy()}
        if self.config.input_mode == "image":
            image = batch[OBS_IMAGE].detach().cpu()
            if image.dtype != torch.uint8:
                image = (image.float() * 255).round().clamp(0, 255).to(torch.uint8)
            inputs[IMAGE_INPUT] = np.ascontiguousarray(image.numpy())
        return torch.from_numpy(self.session.run([OUTPUT], inputs)[0])


def load_onnx_policy(path: str | Path) -> tuple[OnnxPolicy, OnnxConfig, dict]:
    """(OnnxPolicy, its config, the exported checkpoint's training metadata)."""
    policy = OnnxPolicy(path)
    return policy, policy.config, policy.meta.get("extra") or {}
