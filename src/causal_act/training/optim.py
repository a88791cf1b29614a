"""The optimizer of a policy's training: AdamW over two parameter groups, the backbone at `lr_backbone` and the
rest at `lr` (the policy's config holds both), as the trainer, the benchmarks and the LeRobot plugin build it."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


def optim_param_groups(policy: nn.Module) -> list[dict[str, Any]]:
    """AdamW parameter groups of a policy (`ACTPolicy` or a subclass): the network's backbone at
    `config.lr_backbone`, everything else at `config.lr`; frozen parameters in neither."""
    backbone, rest = [], []
    for name, p in policy.network.named_parameters():
        if p.requires_grad:
            (backbone if name.startswith("backbone.") else rest).append(p)
    groups: list[dict[str, Any]] = [{"params": rest, "lr": policy.config.lr}]
    if backbone:
        groups.append({"params": backbone, "lr": policy.config.lr_backbone})
    return groups


def make_optimizer(policy: nn.Module) -> torch.optim.AdamW:
    """The trainer's AdamW over `optim_param_groups`, with the config's betas and weight decay."""
    # foreach: the same arithmetic as torch's per-tensor loop (bit-identical weights after 14 cpu-preset steps)
    # in a few multi-tensor kernels, 1.35x faster on the optimizer step (bench/optimizer_step.py). Not
    # fused: 4x faster on the step, but other arithmetic (it broke the bit-exact resume test, docs/benchmarks.md).
    config = policy.config
    return torch.optim.AdamW(optim_param_groups(policy), lr=config.lr, betas=config.betas,
                             weight_decay=config.weight_decay, foreach=True)
