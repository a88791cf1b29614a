"""The presets: one record per preset holds everything it decides, and `PRESETS` is the one registry of them.

A `Preset` names the model (`act`: fields of `ACTConfig`; `graph`: the fields `CausalACTConfig` adds), the
training schedule, and what the study's --dry-run estimates use (seconds per training step and per episode)
and the precision a study trains at. Everything that differs by preset reads it from here:
`act_preset` / `causal_act_preset` (policies), `schedule_preset` (training), `study.costs` and `study.config`,
and the `--preset` options of `train`, `record` and `reproduce`. A new preset is one `Preset(...)` below.

This module imports neither torch nor any policy (the policies' configurations import it): its model fields are
plain values, turned into configs by the policies.

- ``"paper"``: Table 3 of the Causal-ACT paper (the ACT defaults): ~84 M parameters, 480 x 640 images, 2000
  epochs at a constant learning rate, the authors' graph settings.
- ``"cpu"``: the scaled-down preset chosen on development seeds of the training scene (docs/cpu_preset.md): a
  1.4 M-parameter model, 12,000 steps, Causal-ACT with one graph per sample; its study is results/cpu.
- ``"cpu-6k"``: the same model on the previous 6000-step schedule (its ACT learned the task, its Causal-ACT not).
- ``"cpu-3k"``: the first cpu preset (3000 steps of an 8.7 M-parameter model), kept so that the study in
  results/cpu-3k reproduces; its policies did not learn the task.
History of the choices: docs/journal/cpu_preset.md.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

from causal_act.sim.constants import CAMERA_SIZE  # no MuJoCo: the camera's size, the paper's image size


@dataclass(frozen=True)
class Schedule:
    """Training length and learning-rate schedule.

    epochs: ACT's epochs: one pass of batch-size samples over the training episodes, i.e.
        ceil(train_episodes / batch) optimizer steps (2000 epochs over 40 episodes at batch 8 = 10,000 steps).
        Ignored when ``steps`` is set.
    steps: optimizer steps (overrides epochs).
    lr_schedule: "constant" (ACT) or "cosine" (decay to ``min_lr_ratio`` of the base rate).
    warmup_steps: linear warm-up from 0 at the start.
    val_every / ckpt_every / log_every: steps between validation (and best-checkpoint), last-checkpoint, logs.
    snapshot_steps: steps at which to keep a copy of the weights (for learning curves on development seeds).
    """

    epochs: int | None = None
    steps: int | None = None
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0
    val_every: int = 250
    ckpt_every: int = 250
    log_every: int = 10
    snapshot_steps: tuple[int, ...] = ()

    def __post_init__(self):
        if self.epochs is None and self.steps is None:
            raise ValueError("a schedule needs 'epochs' or 'steps'")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got '{self.lr_schedule}'")

    def total_steps(self, train_episodes: int, batch_size: int) -> int:
        if self.steps is not None:
            return int(self.steps)
        return int(self.epochs * math.ceil(train_episodes / batch_size))

    def lr_factor(self, step: int, total: int) -> float:
        if self.warmup_steps and step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        if self.lr_schedule == "constant":
            return 1.0
        progress = (step - self.warmup_steps) / max(1, total - self.warmup_steps)
        return self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    def to_dict(self) -> dict:
        return asdict(self)


def _frozen(mapping: Mapping[str, Any]) -> Mapping[str, Any]:
    return MappingProxyType(dict(mapping))


@dataclass(frozen=True)
class Preset:
    """Everything a preset decides.

    name: what `--preset` takes.
    act: `ACTConfig` fields (those not named take ACTConfig's defaults, which are the paper's).
    graph: the graph fields `CausalACTConfig` adds to `act` for Causal-ACT.
    schedule: how long and how to train.
    train_seconds_per_step: an ACT training step on the study's 2-core CPU (one thread, beside another
        training), for --dry-run estimates and progress lines only (`study.plan.calibrate` rescales them).
    episode_seconds: one policy rollout (evaluation or search episode), the same use.
    study_precision: the precision every training of a study at this preset runs at (fixed per preset so that
        a study's models are trained alike on any machine; see `study.config.study_precision`).
    """

    name: str
    act: Mapping[str, Any]
    graph: Mapping[str, Any]
    schedule: Schedule
    train_seconds_per_step: float
    episode_seconds: float
    study_precision: str = "fp32"
    description: str = field(default="", compare=False)

    def __post_init__(self):
        object.__setattr__(self, "act", _frozen(self.act))
        object.__setattr__(self, "graph", _frozen(self.graph))


# ----------------------------------------------------------------------------------------------------------
# Model fields.
# ----------------------------------------------------------------------------------------------------------
# Table 3 of the Causal-ACT paper (= the ACT defaults). ImageNet weights are used when found locally
# (backbone_init is resolved when the model is built); otherwise the model falls back to scratch + GroupNorm.
_PAPER_ACT = dict(
    image_size=CAMERA_SIZE, backbone_layer="layer4", backbone_weights="auto", backbone_init=None, norm="frozen_bn",
    hidden_dim=512, n_heads=8, dim_feedforward=3200, n_encoder_layers=4, n_vae_encoder_layers=4, n_decoder_layers=7,
    use_all_decoder_layers=False, dropout=0.1, pre_norm=False, use_vae=True, latent_dim=32, kl_weight=10.0,
    chunk_size=100, loss="l1", lr=1e-5, lr_backbone=1e-5, weight_decay=1e-4, betas=(0.9, 0.999), batch_size=8,
)
# The first cpu preset (candidate B of docs/journal/cpu_preset.md, frozen at commit 023a064; the study in
# results/cpu-3k): the paper's model scaled down, with a from-scratch backbone (no ImageNet weights can be
# downloaded on such machines) and therefore GroupNorm. layer3 gives an 8 x 10 feature grid at 120 x 160;
# 2 CVAE-encoder layers pay for its 80 tokens. Its policies did not learn the task (ID transfer 0.17).
_CPU_3K_ACT = dict(
    _PAPER_ACT, image_size=(120, 160), backbone_layer="layer3", backbone_weights=None, backbone_init="scratch",
    norm="group_norm", hidden_dim=256, dim_feedforward=1024, n_vae_encoder_layers=2, n_decoder_layers=1,
    lr=1e-4, lr_backbone=1e-4,
)
# A step 4.6x cheaper than cpu-3k's (bench/train_speed.py), so that a 2-core CPU affords several times more
# steps (docs/journal/cpu_preset.md): a ResNet-10 at width 32 (torchvision's BasicBlocks, one per stage) to layer3
# (128 channels, the same 8 x 10 grid at 120 x 160), a 128-wide transformer with 2 encoder layers, and 50-step
# chunks (the policy looks again at t = 250, after the right arm reaches the hand-over point). cpu is this model;
# what changed from cpu-6k is the schedule and Causal-ACT's graph sampling (docs/journal/cpu_preset.md, section 8).
_CPU_6K_ACT = dict(
    _CPU_3K_ACT, backbone="resnet10", backbone_width=32, hidden_dim=128, dim_feedforward=512, n_encoder_layers=2,
    chunk_size=50, lr=2e-4, lr_backbone=2e-4,
)

# The paper / the authors' code: element graph (D x H' x W' = 512 x 15 x 20), graph tokens in the encoder, one
# Bernoulli(0.5) graph per minibatch. The cpu presets keep these (token graphs were no better on cpu-3k's
# development seeds, docs/results_cpu3k.md), except cpu's one graph per sample (de Haan's), with which Causal-ACT
# learned the reach (docs/journal/cpu_preset.md sections 7-8; not separated from the longer schedule).
_PAPER_GRAPH = dict(graph_granularity="element", graph_encoding="tokens", graph_sampling="per_batch", graph_p=0.5)

# ----------------------------------------------------------------------------------------------------------
# The registry.
# ----------------------------------------------------------------------------------------------------------
# Costs: one-thread trainings side by side, ACT 0.62 s and Causal-ACT 0.83 s a step at cpu (docs/journal/
# cpu_preset.md section 8); episodes from docs/benchmarks.md.
PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset(
        name="paper", act=_PAPER_ACT, graph=_PAPER_GRAPH,
        # The paper / ACT: 2000 epochs, constant learning rate.
        schedule=Schedule(epochs=2000, lr_schedule="constant", val_every=500, ckpt_every=500),
        train_seconds_per_step=9.6, episode_seconds=3.0,
        study_precision="auto",  # the paper preset runs on CUDA, where auto means bf16
        description="Table 3 of the paper: 83.9 M parameters, 480 x 640, 10,000 steps",
    ),
    Preset(
        name="cpu", act=_CPU_6K_ACT, graph=dict(_PAPER_GRAPH, graph_sampling="per_sample"),
        # 12,000 steps of the 4.6x cheaper model, the same shape (docs/journal/cpu_preset.md, sections 7-8); frozen
        # by section 8's rule (a 20,000-step Causal-ACT ended lower under random graphs, 0.72 vs 0.79).
        schedule=Schedule(steps=12000, lr_schedule="cosine", warmup_steps=500, min_lr_ratio=0.05,
                          val_every=500, ckpt_every=250, snapshot_steps=(3000, 6000, 9000)),
        train_seconds_per_step=0.6, episode_seconds=1.3,
        description="the cpu study's: 1.4 M parameters, 120 x 160, 12,000 steps",
    ),
    Preset(
        name="cpu-6k", act=_CPU_6K_ACT, graph=_PAPER_GRAPH,
        # The previous cpu preset: 6000 steps (its ACT learned, its Causal-ACT did not; sections 6-7).
        schedule=Schedule(steps=6000, lr_schedule="cosine", warmup_steps=500, min_lr_ratio=0.05,
                          val_every=500, ckpt_every=250, snapshot_steps=(1500, 3000, 4500)),
        train_seconds_per_step=0.4, episode_seconds=1.0,
        description="cpu's model on the previous 6000-step schedule",
    ),
    Preset(
        name="cpu-3k", act=_CPU_3K_ACT, graph=_PAPER_GRAPH,
        # Chosen on development seeds with its model (docs/journal/cpu_preset.md, section 0); results/cpu-3k.
        schedule=Schedule(steps=3000, lr_schedule="cosine", warmup_steps=100, min_lr_ratio=0.05,
                          val_every=250, ckpt_every=250, snapshot_steps=(1000, 2000)),
        train_seconds_per_step=1.14, episode_seconds=1.0,
        description="the first cpu preset (8.7 M parameters, 3000 steps; results/cpu-3k)",
    ),
)}
PRESET_NAMES = tuple(PRESETS)


def get_preset(name: str) -> Preset:
    """The record of a named preset; ValueError naming the valid ones."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown preset {name!r}; valid presets are {list(PRESETS)}") from None


def presets_help() -> str:
    """One line per preset for `--help`."""
    return "; ".join(f"{p.name}: {p.description}" if p.description else p.name for p in PRESETS.values())
