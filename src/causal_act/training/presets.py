"""How long and how to train, per preset (the model's own sizes are in each policy's configuration)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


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


SCHEDULES = {
    # The paper / ACT: 2000 epochs, constant learning rate.
    "paper": Schedule(epochs=2000, lr_schedule="constant", val_every=500, ckpt_every=500),
    # The cpu preset (docs/journal/cpu_preset.md, sections 7-8): 12,000 steps of the 4.6x cheaper model, the same shape;
    # frozen by section 8's rule (a 20,000-step Causal-ACT ended lower under random graphs, 0.72 vs 0.79).
    "cpu": Schedule(steps=12000, lr_schedule="cosine", warmup_steps=500, min_lr_ratio=0.05,
                    val_every=500, ckpt_every=250, snapshot_steps=(3000, 6000, 9000)),
    # The previous cpu preset: 6000 steps (its ACT learned, its Causal-ACT did not; sections 6-7).
    "cpu-6k": Schedule(steps=6000, lr_schedule="cosine", warmup_steps=500, min_lr_ratio=0.05,
                       val_every=500, ckpt_every=250, snapshot_steps=(1500, 3000, 4500)),
    # The first cpu preset, chosen on development seeds with its model (docs/journal/cpu_preset.md, section 0);
    # results/cpu-3k.
    "cpu-3k": Schedule(steps=3000, lr_schedule="cosine", warmup_steps=100, min_lr_ratio=0.05,
                       val_every=250, ckpt_every=250, snapshot_steps=(1000, 2000)),
}


def schedule_preset(name: str) -> Schedule:
    if name not in SCHEDULES:
        raise ValueError(f"unknown preset '{name}'; one of {sorted(SCHEDULES)}")
    return SCHEDULES[name]
