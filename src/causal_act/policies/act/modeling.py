"""The ACT policy (`ACTPolicy`, Zhao et al. 2023): the network `ACT` (`network.py`) between the normalisation's
pre- and post-processing (`normalization.Normalizer`), and the loss. As LeRobot's, it only acts and scores:
`predict_chunk` acts, `compute_loss` is the training loss; the optimizer's parameter groups are the trainer's
(`training.optim`) and the erasing of training images is a transform of the data path (`data.erasing`).

All batch tensors given to the policy are RAW (un-normalised) values; `forward` returns NORMALISED action
predictions; `predict_chunk` returns un-normalised ones. The policy never imports the simulator.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from causal_act.policies.act.backbone import load_imagenet_weights, resolve_backbone
from causal_act.policies.act.configuration import ACTConfig
from causal_act.policies.act.network import ACT, as_float_tensor, check_feature_mask
from causal_act.policies.act.normalization import (
    STAT_NAMES,
    Normalizer,
    checkpoint_names_hook,
    from_checkpoint_names,
)
from causal_act.policies.factory import ACT_TYPE
from causal_act.policies.keys import ACTION, ACTION_IS_PAD

# Prefix of the network's tensors in a policy's state dict ("network.backbone.conv1.weight"); checkpoints saved
# before the network was its own module (commit 98f7d75 and earlier) name them without it.
NETWORK_PREFIX = "network."


class ACTPolicy(nn.Module):
    """ACT policy: the `ACT` network between its `normalizer`'s pre- and post-processing, and the loss.

    Args:
        config: the configuration; if `config.backbone_init` is None it is resolved here (see
            `resolve_backbone`) and the resolved config is kept in `self.config`.
        load_backbone_weights: load the ImageNet weights when `backbone_init == "imagenet"`. Pass False when
            the weights will come from a checkpoint anyway (`load_checkpoint` does).
    """

    policy_type = ACT_TYPE
    config_class = ACTConfig
    network_class = ACT
    # Whether the policy takes a causal graph (Causal-ACT's): asked as `type(policy).takes_graph` or through
    # `causal_act.policies.factory.takes_graph(policy_type)`, never by the policy's name.
    takes_graph = False

    def __init__(self, config: ACTConfig, load_backbone_weights: bool = True) -> None:
        super().__init__()
        self.config = config = resolve_backbone(config)
        self.normalizer = Normalizer(config)  # the statistics: saved under their own names ("qpos_mean")
        self.network = self.network_class(config)
        self._register_load_state_dict_pre_hook(self._upgrade_state_dict_hook)
        self.register_state_dict_post_hook(checkpoint_names_hook)
        if config.input_mode == "image" and config.backbone_init == "imagenet" and load_backbone_weights:
            load_imagenet_weights(self.network.backbone, config)

    @classmethod
    def upgrade_state_dict(cls, state: dict[str, Tensor], prefix: str = "") -> dict[str, Tensor]:
        """A state dict in today's names: a checkpoint saved before the network was the `network` submodule
        names its tensors without NETWORK_PREFIX ("backbone.conv1.weight"); they get it. The normalisation
        statistics keep their names. Tensors are not copied or changed; a current state dict is returned as is."""
        out = {}
        for key, value in state.items():
            name = key[len(prefix):] if key.startswith(prefix) else None
            if name is None or name in STAT_NAMES or name.startswith(NETWORK_PREFIX):
                out[key] = value
            else:
                out[prefix + NETWORK_PREFIX + name] = value
        return out

    def _upgrade_state_dict_hook(self, state_dict, prefix, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003
        upgraded = self.upgrade_state_dict(dict(state_dict), prefix)
        from_checkpoint_names(upgraded, prefix)  # "qpos_mean" is the normalizer's
        state_dict.clear()
        state_dict.update(upgraded)

    def set_normalization(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Set the z-score statistics (`Normalizer.set`: stats[key] = {"mean": (dim,), "std": (dim,)})."""
        self.normalizer.set(stats)

    def get_normalization(self) -> dict[str, dict[str, list[float]]]:
        """The statistics in `set_normalization`'s format, as lists for JSON."""
        return self.normalizer.get()

    def feature_shape(self) -> tuple[int, int, int]:
        """(D, H', W') of the projected image feature map (what `feature_mask` multiplies)."""
        if not self.config.uses_image:
            raise ValueError(f"input_mode={self.config.input_mode!r} has no image features")
        h, w = self.config.feature_grid()
        return self.config.hidden_dim, h, w

    def graph_mask(self, graph: Any) -> Tensor:
        """A caller's graph (numpy or torch) as the float `feature_mask` this policy multiplies into its feature
        map: checked once here (e.g. before any evaluation episode), its shape kept. ValueError if the policy
        reads no image or the graph does not broadcast to (1, D, H', W')."""
        if self.config.input_mode != "image":
            raise ValueError(f"a graph masks image features, but the policy's input_mode is {self.config.input_mode!r}")
        g = as_float_tensor(graph)
        check_feature_mask(g, (1, *self.feature_shape()), name="graph", hint=" of this policy")
        return g

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def forward(
        self, batch: Mapping[str, Tensor], feature_mask: Tensor | None = None
    ) -> tuple[Tensor, tuple[Tensor | None, Tensor | None]]:
        """A normalised action chunk (B, S, action_dim) and (mu, logvar) ((B, latent_dim) each, or (None, None)
        without the CVAE encoder) from a raw batch. The CVAE encoder runs when `config.use_vae` and the batch
        holds ACTION; z is then sampled in train mode and is the posterior mean in eval mode; else z = 0."""
        if feature_mask is not None and self.config.input_mode != "image":
            raise ValueError(f"feature_mask given but input_mode={self.config.input_mode!r} has no image features")
        return self.network(self.normalizer.preprocess(batch), feature_mask)

    def compute_loss(
        self, batch: Mapping[str, Tensor], feature_mask: Tensor | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """Reconstruction loss (L1 or MSE, mean over the non-padded entries of the chunk) + kl_weight * KL.

        KL is ACT's: summed over latent dims, averaged over the batch. Returns (loss, {"l1"|"mse", "kl", "loss"}).
        """
        if ACTION not in batch:
            raise KeyError(f"compute_loss needs batch[{ACTION!r}]")
        pred, (mu, logvar) = self.forward(batch, feature_mask)
        target = self.normalizer.normalize_actions(batch[ACTION])  # (B, S, A)
        is_pad = batch.get(ACTION_IS_PAD)
        if is_pad is None:
            valid = torch.ones(target.shape[:2], dtype=torch.float32, device=target.device)
        else:
            valid = (~is_pad.bool()).float()  # (B, S)
        diff = pred.float() - target  # (B, S, A)
        per_entry = diff.abs() if self.config.loss == "l1" else diff.square()
        n_valid = (valid.sum() * target.shape[-1]).clamp_min(1.0)
        recon = (per_entry * valid[..., None]).sum() / n_valid
        if mu is not None:
            kl = (-0.5 * (1 + logvar - mu.square() - logvar.exp())).sum(dim=-1).mean()
        else:
            kl = recon.new_zeros(())
        loss = recon + self.config.kl_weight * kl
        return loss, {self.config.loss: recon.item(), "kl": kl.item(), "loss": loss.item()}

    @torch.no_grad()
    def predict_chunk(self, batch: Mapping[str, Tensor], feature_mask: Tensor | None = None) -> Tensor:
        """Un-normalised action chunk (B, S, action_dim), float32, with z = 0 (actions in `batch` are ignored).

        Does not change train/eval mode: call `.eval()` first for inference without dropout."""
        obs = {k: v for k, v in batch.items() if k not in (ACTION, ACTION_IS_PAD)}
        pred, _ = self.forward(obs, feature_mask)
        return self.normalizer.postprocess(pred)  # (B, S, A)
