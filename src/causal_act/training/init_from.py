"""``train --init-from CKPT``: start a training from a trained checkpoint's weights (fine-tuning).

The one use the project makes of it: Causal-ACT at the image site fine-tuned from the ACT of the same data and
seed (docs/causal_act.md). The network the two share must be the same: every weight of the source has a weight
of the same name and shape in the new model, the config fields both have agree (the optimizer's and the
regularizers' fields may differ), and the source was trained on the same data (its normalization statistics are
this run's). Weights only the new model has (Causal-ACT's graph projection) start at zero, so that at step 0 the
new model under the full graph computes exactly what the source computes.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from causal_act.policies.checkpoint import WEIGHTS_SHA256, load_checkpoint, read_checkpoint_metadata
from causal_act.training.resume import differences

# Config fields a fine-tuning may change: how it is optimized and regularized (Causal-ACT's: which training graphs
# it draws, at which granularity: a graph's granularity changes no weight's shape), not what the network is.
TRAINING_FIELDS = ("lr", "lr_backbone", "weight_decay", "betas", "batch_size", "dropout", "kl_weight",
                   "image_erasing", "image_erasing_size", "static_erasing", "static_paste", "static_paste_margin",
                   "brightness_jitter", "graph_granularity", "graph_sampling", "graph_p", "graph_p_max",
                   "graph_anchor", "graph_anchor_mode")
NORMALIZATION_TOLERANCE = 1e-6


class InitFromMismatch(ValueError):
    """The checkpoint given to --init-from cannot start this training."""


def init_from_checkpoint(model: nn.Module, source: Path) -> dict:
    """Load ``source``'s weights into ``model`` (whose normalization is already this run's); zero the weights
    only ``model`` has. Returns what run.json records: the source, its weights' checksum and the new weights."""
    source = Path(source)
    where = f"--init-from {source}"
    trained, trained_config, extra = load_checkpoint(source)  # CheckpointError names the file when it is unreadable
    common = set(trained_config.to_dict()) & set(model.config.to_dict())
    config = differences({k: v for k, v in trained_config.to_dict().items() if k in common},
                         {k: v for k, v in model.config.to_dict().items() if k in common},
                         skip=TRAINING_FIELDS)
    if config:
        raise InitFromMismatch(f"{where}: the network differs from the one to train: " + "; ".join(config))

    target, state = model.state_dict(), trained.state_dict()
    unexpected = sorted(set(state) - set(target))
    shapes = sorted(k for k in set(state) & set(target) if state[k].shape != target[k].shape)
    if unexpected or shapes:
        raise InitFromMismatch(f"{where}: weights the new model does not have {unexpected[:5]}, or of another "
                               f"shape {shapes[:5]}")
    ours, theirs = model.get_normalization(), trained.get_normalization()
    for key in sorted(ours):
        for stat in ("mean", "std"):
            if not torch.allclose(torch.tensor(theirs[key][stat]), torch.tensor(ours[key][stat]),
                                  atol=NORMALIZATION_TOLERANCE):
                raise InitFromMismatch(
                    f"{where}: its normalization ({key} {stat}) is not this run's: it was trained on other "
                    "episodes (fine-tune on the dataset and split it was trained on)")
    new = sorted(set(target) - set(state))
    merged = {**target, **state}
    for key in new:
        merged[key] = torch.zeros_like(target[key])
    model.load_state_dict(merged, strict=True)
    return {"path": str(source), WEIGHTS_SHA256: read_checkpoint_metadata(source).get(WEIGHTS_SHA256),
            "step": extra.get("step"), "zeroed": new}
