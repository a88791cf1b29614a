"""The ACT network (Zhao et al. 2023; LeRobot's `ACT`) on normalised inputs, pure torch.

Architecture (B = batch, S = chunk size, D = hidden_dim, L = latent_dim, h x w = feature grid):

    CVAE encoder (training only):   [CLS, qpos, a_1..a_S]  --transformer encoder-->  CLS  -> (mu, logvar) -> z
    observation encoder:            [z token, qpos token, image tokens (h*w)]  --transformer encoder--> memory
    decoder:                        S learned queries  --transformer decoder over memory-->  linear -> actions

Image tokens come from a ResNet-18 truncated after `layer4` (or `layer3`) (`backbone.py`), a 1x1 convolution to D
channels and a 2D sine position embedding (DETR). The latent and qpos tokens have learned position embeddings. As
in DETR/ACT, position embeddings are added to the queries and keys (never the values) of every attention layer
(`transformer.py`). The policy (`modeling.ACTPolicy`) normalises its inputs and un-normalises its outputs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from causal_act.policies.act.backbone import ResNetBackbone
from causal_act.policies.act.configuration import CUBE_POSE_DIM, ACTConfig
from causal_act.policies.act.transformer import (
    TransformerDecoder,
    TransformerEncoder,
    sine_position_embedding_2d,
    sinusoid_table_1d,
    xavier_init_,
)
from causal_act.policies.keys import ACTION, ACTION_IS_PAD, OBS_CUBE_POSE, OBS_IMAGE, OBS_QPOS


def as_float_tensor(mask: Any) -> Tensor:
    """A numpy or torch mask as a floating torch tensor (float32 unless it is floating already)."""
    m = mask if isinstance(mask, Tensor) else torch.as_tensor(np.asarray(mask))
    return m if m.is_floating_point() else m.float()


def check_feature_mask(mask: Tensor, full_shape: Sequence[int], name: str = "feature_mask", hint: str = "") -> None:
    """ValueError naming both shapes unless `mask` broadcasts to the feature map `full_shape` (B, D, H', W')."""
    full = tuple(int(v) for v in full_shape)
    try:
        ok = mask.ndim <= len(full) and torch.broadcast_shapes(mask.shape, full) == full
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(f"{name} of shape {tuple(mask.shape)} does not broadcast to the feature map {full}{hint}")


class ACT(nn.Module):
    """The ACT network (LeRobot's `ACT`): backbone, CVAE encoder, transformer and action head, on NORMALISED
    inputs. `ACTPolicy` wraps it with the normalisation, the loss, the optimizer groups and the backbone weights.

    `forward(obs, feature_mask)` takes a normalised observation batch: OBS_QPOS (B, state_dim) z-scored; for
    input_mode "image" OBS_IMAGE (B, 3, H, W) float, ImageNet-normalised; for "oracle" OBS_CUBE_POSE (B, 7)
    z-scored; ACTION (B, S, A) z-scored and ACTION_IS_PAD (B, S) when the CVAE encoder is to run. It returns
    the normalised action chunk and (mu, logvar). `feature_mask` (broadcastable to (B, D, H', W')) multiplies the
    projected image features.
    """

    def __init__(self, config: ACTConfig) -> None:
        super().__init__()
        self.config = config
        d = config.hidden_dim

        # --- CVAE encoder: [CLS, qpos, actions] -> (mu, logvar).
        if config.use_vae:
            self.vae_cls_embed = nn.Embedding(1, d)
            self.vae_qpos_proj = nn.Linear(config.state_dim, d)
            self.vae_action_proj = nn.Linear(config.action_dim, d)
            self.vae_encoder = TransformerEncoder(config, config.n_vae_encoder_layers)
            self.vae_latent_proj = nn.Linear(d, 2 * config.latent_dim)
            self.register_buffer(
                "vae_pos", sinusoid_table_1d(2 + config.chunk_size, d)[None], persistent=False
            )  # (1, 2 + S, D)

        # --- Observation tokens.
        self.latent_out_proj = nn.Linear(config.latent_dim, d)
        self.qpos_proj = nn.Linear(config.state_dim, d)
        if config.input_mode == "image":
            self.backbone = ResNetBackbone(config)
            self.input_proj = nn.Conv2d(self.backbone.out_channels, d, kernel_size=1)
            h, w = config.feature_grid()
            # Cached sine embedding of the image tokens, in token order (row-major over the grid).
            self.register_buffer(
                "image_pos", sine_position_embedding_2d(h, w, d).flatten(1).T.contiguous()[None], persistent=False
            )  # (1, h*w, D)
        elif config.input_mode == "oracle":
            self.cube_pose_proj = nn.Linear(CUBE_POSE_DIM, d)
        # Learned position embeddings of the non-image tokens: latent, qpos (+ cube pose for the oracle).
        n_extra = 3 if config.input_mode == "oracle" else 2
        self.token_pos_embed = nn.Embedding(n_extra, d)

        # --- Transformer and head.
        self.encoder = TransformerEncoder(config, config.n_encoder_layers)
        self.decoder = TransformerDecoder(config)
        self.query_embed = nn.Embedding(config.chunk_size, d)
        self.action_head = nn.Linear(d, config.action_dim)

        xavier_init_(self.encoder)
        xavier_init_(self.decoder)
        if config.use_vae:
            xavier_init_(self.vae_encoder)

    def _backbone_input(self, image: Tensor) -> Tensor:
        """A normalised image (B, 3, H, W) in the backbone's memory format (channels_last if its weights are)."""
        if self.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last):
            image = image.contiguous(memory_format=torch.channels_last)
        return image

    def image_features(self, image: Tensor, feature_mask: Tensor | None = None) -> Tensor:
        """Projected (and optionally masked) feature map (B, D, H', W') of a normalised image (B, 3, H, W)."""
        feats = self.input_proj(self.backbone(self._backbone_input(image)))  # (B, D, H', W')
        if feature_mask is not None:
            check_feature_mask(feature_mask, feats.shape)
            feats = feats * feature_mask.to(device=feats.device, dtype=feats.dtype)
        return feats

    def encode_latent(self, qpos: Tensor, actions: Tensor, is_pad: Tensor) -> tuple[Tensor, Tensor]:
        """CVAE posterior from normalised qpos (B, state_dim) and actions (B, S, A): mu, logvar (B, L)."""
        b = qpos.shape[0]
        cls = self.vae_cls_embed.weight[None].expand(b, -1, -1)  # (B, 1, D)
        qpos_tok = self.vae_qpos_proj(qpos)[:, None]  # (B, 1, D)
        action_tok = self.vae_action_proj(actions)  # (B, S, D)
        x = torch.cat([cls.to(qpos_tok.dtype), qpos_tok, action_tok.to(qpos_tok.dtype)], dim=1)  # (B, 2+S, D)
        key_padding_mask = torch.cat(
            [torch.zeros(b, 2, dtype=torch.bool, device=is_pad.device), is_pad.bool()], dim=1
        )  # (B, 2+S)
        out = self.vae_encoder(x, self.vae_pos, key_padding_mask, n_out=1)  # (B, 1, D): the CLS token only
        stats = self.vae_latent_proj(out[:, 0]).float()  # (B, 2L)
        mu, logvar = stats.chunk(2, dim=-1)  # (B, L) each
        return mu, logvar

    def build_encoder_input(
        self, obs: Mapping[str, Tensor], qpos: Tensor, latent_token: Tensor, feature_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Tokens (B, N, D) and position embeddings (1 or B, N, D) of the observation encoder, from a normalised
        observation batch. Subclasses (Causal-ACT) may extend this to append tokens."""
        if feature_mask is not None and self.config.input_mode != "image":
            raise ValueError(f"feature_mask given but input_mode={self.config.input_mode!r} has no image features")
        qpos_token = self.qpos_proj(qpos)  # (B, D)
        tokens = [latent_token[:, None], qpos_token[:, None]]  # each (B, 1, D)
        pos = [self.token_pos_embed.weight[None]]  # (1, 2 or 3, D)
        if self.config.input_mode == "oracle":
            tokens.append(self.cube_pose_proj(obs[OBS_CUBE_POSE])[:, None])  # (B, 1, D)
        elif self.config.input_mode == "image":
            feats = self.image_features(obs[OBS_IMAGE], feature_mask)  # (B, D, H', W')
            tokens.append(feats.flatten(2).transpose(1, 2))  # (B, H'*W', D)
            pos.append(self.image_pos)  # (1, H'*W', D)
        dtype = tokens[-1].dtype  # bf16 under autocast
        x = torch.cat([t.to(dtype) for t in tokens], dim=1)  # (B, N, D)
        return x, torch.cat(pos, dim=1)  # (B, N, D), (1, N, D)

    def forward(
        self, obs: Mapping[str, Tensor], feature_mask: Tensor | None = None
    ) -> tuple[Tensor, tuple[Tensor | None, Tensor | None]]:
        """Normalised action chunk (B, S, A) and (mu, logvar) (None, None without the CVAE encoder).

        The CVAE encoder runs when `config.use_vae` and `obs` holds ACTION; z is then sampled in train mode and
        is the posterior mean in eval mode. Without actions z = 0."""
        qpos = obs[OBS_QPOS]  # (B, state_dim)
        b = qpos.shape[0]
        mu = logvar = None
        if self.config.use_vae and ACTION in obs:
            actions = obs[ACTION]  # (B, S, A)
            is_pad = obs.get(ACTION_IS_PAD)
            if is_pad is None:
                is_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
            mu, logvar = self.encode_latent(qpos, actions, is_pad)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu  # (B, L)
        else:
            z = qpos.new_zeros(b, self.config.latent_dim)  # (B, L)
        latent_token = self.latent_out_proj(z)  # (B, D)

        tokens, pos = self.build_encoder_input(obs, qpos, latent_token, feature_mask)  # (B, N, D)
        memory = self.encoder(tokens, pos)  # (B, N, D)
        queries = torch.zeros(b, self.config.chunk_size, self.config.hidden_dim, device=memory.device,
                              dtype=memory.dtype)  # (B, S, D)
        hs = self.decoder(queries, memory, self.query_embed.weight[None], pos)  # (B, S, D)
        return self.action_head(hs), (mu, logvar)  # (B, S, A)

