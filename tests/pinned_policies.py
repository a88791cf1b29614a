"""Pinned numbers of the policies: a few training steps' losses and two tiny checkpoints, from commit 98f7d75.

Only public API that every version of the policies has (`policy_config`, `make_policy`, `set_normalization`,
the trainer's optimizer, `compute_loss`, `predict_chunk`, `save_checkpoint`), so the same code ran with the code
before the policy network was split from its wrapper (issue 26) and runs with today's:

    PYTHONPATH=/path/to/98f7d75/src python tests/pinned_policies.py --losses        # print the pinned losses
    PYTHONPATH=/path/to/98f7d75/src python tests/pinned_policies.py --checkpoints tests/fixtures/pinned

tests/test_pinned.py holds the printed numbers and reads the checkpoints.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from causal_act.policies.factory import make_policy, policy_config
from causal_act.policies.keys import ACTION, ACTION_IS_PAD, OBS_IMAGE, OBS_QPOS

# The cpu preset's model and optimizer (ResNet-10 at width 32 to layer3, 128-wide transformer, lr 2e-4), at a
# small image and chunk so that a step takes milliseconds; Causal-ACT with the cpu preset's graph settings
# (element graph, one per sample), and the image-site configuration with a keep-probability range.
SMALL_CPU = {"image_size": (32, 48), "chunk_size": 10, "batch_size": 2}
LOSS_CASES = {
    "act_cpu": ("act", "cpu", SMALL_CPU),
    "causal_act_cpu": ("causal_act", "cpu", SMALL_CPU),
    "causal_act_image_site": ("causal_act", "cpu", {**SMALL_CPU, "graph_site": "image", "graph_granularity": "token",
                                                    "graph_encoding": "add", "graph_p": 0.3, "graph_p_max": 0.8}),
}
TRAIN_STEPS = 3

# Checkpoints small enough to commit (170 KB together).
TINY = {"image_size": (32, 32), "backbone": "resnet10", "backbone_width": 8, "backbone_weights": None,
        "backbone_init": "scratch", "norm": "group_norm", "hidden_dim": 16, "n_heads": 2, "dim_feedforward": 32,
        "n_encoder_layers": 1, "n_vae_encoder_layers": 1, "n_decoder_layers": 1, "chunk_size": 5, "latent_dim": 4}
# ACT without images (qpos only; two decoder layers, ACT's unused second one included) keeps the fixture small;
# Causal-ACT's checkpoint holds the image pathway both share.
CHECKPOINT_CASES = {
    "act_tiny": ("act", "cpu", {**TINY, "input_mode": "blind", "n_decoder_layers": 2}),
    "causal_act_tiny": ("causal_act", "cpu", {**TINY, "graph_granularity": "token", "graph_encoding": "tokens"}),
}


def stats(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {key: {"mean": torch.randn(14, generator=g) * 0.3, "std": torch.rand(14, generator=g) + 0.5}
            for key in (OBS_QPOS, ACTION)}


def batch(config, seed: int) -> dict:
    """Raw inputs, as the trainer's sampler gives them: uint8 images, qpos, an action chunk with padding."""
    g = torch.Generator().manual_seed(seed)
    b, s = config.batch_size, config.chunk_size
    is_pad = torch.zeros(b, s, dtype=torch.bool)
    is_pad[-1, s // 2:] = True
    return {OBS_QPOS: torch.randn(b, 14, generator=g), ACTION: torch.randn(b, s, 14, generator=g),
            ACTION_IS_PAD: is_pad,
            OBS_IMAGE: torch.randint(0, 256, (b, 3, *config.image_size), generator=g, dtype=torch.uint8)}


def make_optimizer(model):
    """The trainer's optimizer: `training.optim.make_optimizer` (issue 46), the policy's own before."""
    try:
        from causal_act.training.optim import make_optimizer as trainer_optimizer
    except ImportError:  # the code before issue 46
        return model.make_optimizer()
    return trainer_optimizer(model)


def build(policy: str, preset: str, overrides: dict, seed: int = 0):
    torch.manual_seed(seed)
    model = make_policy(policy, policy_config(policy, preset, overrides))
    model.set_normalization(stats(seed))
    return model


def train_losses(name: str) -> list[dict]:
    """The metrics of TRAIN_STEPS training steps (graphs drawn from torch's RNG, seeded per step as the trainer
    does), then of one validation loss (eval mode)."""
    policy, preset, overrides = LOSS_CASES[name]
    model = build(policy, preset, overrides)
    optimizer = make_optimizer(model)
    model.train()
    out = []
    for step in range(TRAIN_STEPS):
        torch.manual_seed(1000 + step)
        loss, metrics = model.compute_loss(batch(model.config, seed=step))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        out.append(metrics)
    model.eval()
    with torch.no_grad():
        out.append(model.compute_loss(batch(model.config, seed=99))[1])
    return out


def observation(config, seed: int = 7) -> dict:
    keys = (OBS_QPOS, OBS_IMAGE) if config.input_mode == "image" else (OBS_QPOS,)
    return {k: v for k, v in batch(config.replace(batch_size=2), seed).items() if k in keys}


def write_checkpoints(root: Path) -> None:
    from causal_act.policies.checkpoint import save_checkpoint

    for name, (policy, preset, overrides) in CHECKPOINT_CASES.items():
        model = build(policy, preset, overrides, seed=3)
        optimizer = make_optimizer(model)
        model.train()
        torch.manual_seed(5)
        loss, _ = model.compute_loss(batch(model.config, seed=1))  # one step: weights away from their init
        loss.backward()
        optimizer.step()
        model.eval()
        kwargs = {"graph": torch.ones(model.config.graph_shape())} if policy == "causal_act" else {}
        chunk = model.predict_chunk(observation(model.config), **kwargs)  # (2, S, 14)
        save_checkpoint(root / name, model, extra={"pinned": "commit 98f7d75, tests/pinned_policies.py"})
        (root / name / "expected_chunk.json").write_text(json.dumps(chunk.tolist()))


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--losses", action="store_true")
    parser.add_argument("--checkpoints", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.losses:
        print(json.dumps({name: train_losses(name) for name in LOSS_CASES}, indent=1))
    if args.checkpoints is not None:
        write_checkpoints(args.checkpoints)
