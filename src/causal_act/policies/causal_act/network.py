"""The Causal-ACT network (Chen et al. 2025): ACT whose projected image features are multiplied by a binary causal
graph g, and which is also given g: pi(a | x * g, g, qpos, z).

How g enters the model (B = batch, D = hidden_dim, H' x W' = feature grid):

1. The compact graph (any granularity, see `graph.py`) is expanded to an element-level float mask
   (B or 1, D, H', W') and multiplied into the feature map right after ACT's 1x1 input projection
   (ACT's `feature_mask` machinery), so a 0 bit removes that entry from every downstream computation.
2. With ``graph_encoding="tokens"`` the expanded mask also gives H'*W' extra encoder tokens (the transformer
   form of de Haan's [x*g, g], as in the authors' code): token (i, j) = Linear(D -> D) of the mask's D-bit
   column at cell (i, j); its position embedding = the cell's 2D sine embedding (the same one its image token
   has, so the model can pair a graph token with the image token it masks) + one learned "graph token"
   embedding (so the two kinds of token are distinguishable). Coarse granularities are expanded to element
   level first, so the architecture and parameter count do not depend on the granularity (a token graph
   gives columns of all-0 or all-1). The decoder cross-attends to the graph tokens as to any other memory.
   The authors instead fed the raw bit columns as the tokens and as their position embeddings; the
   projection + cell position used here costs D*D + 2D parameters (263 k at D = 512).
   With ``graph_encoding="add"`` the same projection of cell (i, j)'s column is added to the image token of
   that cell instead (a linear map of [x*g, g] concatenated along the feature axis, de Haan's form): no extra
   tokens, so the encoder keeps ACT's length.
   With ``graph_encoding="none"`` g only masks (an ablation).
3. With ``graph_site="image"`` (token or grid granularity) each cell's bit also blanks the cell's patch of the
   image before the backbone (`image_features`): the features of the kept cells are then computed from kept
   pixels only, so what a dropped cell shows (a distractor, say) cannot reach them through the backbone's
   receptive field, which at cpu scale covers most of the image. With a "patch:RxC" granularity the bits blank
   patches finer than the cells (read back from the expanded mask's channel groups, `graph.patch_grid`), a
   cell's features are kept when any of its patches is, and the encoding sees each cell's patch bits.

The policy (`modeling.CausalACTPolicy`) gives the network the expanded graph only; it draws, expands and checks
graphs.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from causal_act.policies.act.network import ACT, check_feature_mask
from causal_act.policies.causal_act.configuration import CausalACTConfig
from causal_act.policies.causal_act.graph import parse_granularity, patch_grid


class CausalACT(ACT):
    """The Causal-ACT network: ACT's, whose image features are masked by an expanded graph (B' or 1, D, H', W')
    and which is told the graph as `graph_encoding` says (module docstring). Inputs are normalised, as for ACT."""

    def __init__(self, config: CausalACTConfig) -> None:
        super().__init__(config)
        self.config: CausalACTConfig
        d = config.hidden_dim
        self._patch_graph = parse_granularity(config.graph_granularity)[0] == "patch"  # parsed once, not per step
        if config.graph_encoding in ("tokens", "add"):
            self.graph_proj = nn.Linear(d, d)
        if config.graph_encoding == "tokens":
            self.graph_token_embed = nn.Embedding(1, d)

    def image_features(self, image: Tensor, feature_mask: Tensor | None = None) -> Tensor:
        """ACT's masked feature map (B, D, H', W'); with ``graph_site="image"`` the image patch of every dropped
        cell is blanked before the backbone too, so nothing of it reaches the kept cells."""
        if self.config.graph_site != "image" or feature_mask is None:
            return super().image_features(image, feature_mask)
        x = image  # (B, 3, H, W), normalised: 0 is the ImageNet mean colour
        mask = feature_mask.to(device=x.device, dtype=x.dtype)
        if self._patch_graph:
            patches = patch_grid(mask, self.config.graph_granularity)  # (B' or 1, 1, R, C): one bit per patch
            mask = mask.amax(dim=1, keepdim=True)  # (B' or 1, 1, H', W'): a cell is kept if any patch is
        else:
            patches = mask[:, :1]  # (B' or 1, 1, H', W'): one bit per cell
        pixels = nn.functional.interpolate(patches, size=x.shape[-2:], mode="nearest")  # (B' or 1, 1, H, W)
        x = x * pixels  # (B, 3, H, W)
        feats = self.input_proj(self.backbone(self._backbone_input(x)))  # (B, D, H', W')
        check_feature_mask(feature_mask, feats.shape)
        return feats * mask.to(dtype=feats.dtype)

    def build_encoder_input(
        self, obs: Mapping[str, Tensor], qpos: Tensor, latent_token: Tensor, feature_mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """ACT's tokens (with the image features masked), told g as graph_encoding says (module docstring)."""
        if feature_mask is None:
            raise ValueError("CausalACT.build_encoder_input needs the expanded graph (feature_mask)")
        x, pos = super().build_encoder_input(obs, qpos, latent_token, feature_mask)  # (B, N, D), (1, N, D)
        if self.config.graph_encoding == "none":
            return x, pos
        cols = feature_mask.flatten(2).transpose(1, 2)  # (B' or 1, H'*W', D): the D-bit column of each cell
        tokens = self.graph_proj(cols.float()).to(x.dtype).expand(x.shape[0], -1, -1)  # (B, H'*W', D)
        if self.config.graph_encoding == "add":  # the image tokens are the last H'*W' of x
            n = tokens.shape[1]
            return torch.cat([x[:, :-n], x[:, -n:] + tokens], dim=1), pos  # (B, N, D), (1, N, D)
        # Same cell position as the image token it masks, plus a marker that this is a graph token.
        graph_pos = self.image_pos + self.graph_token_embed.weight[None]  # (1, H'*W', D)
        return torch.cat([x, tokens], dim=1), torch.cat([pos, graph_pos.to(pos.dtype)], dim=1)
