"""Causal-ACT (Chen et al. 2025): ACT whose projected image features are multiplied by a binary causal graph g,
and which is also given g: pi(a | x * g, g, qpos, z).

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

Graph sources, in every entry point (`forward`, `compute_loss`, `predict_chunk`), at most one of:
    graph=         the compact graph (keyword-only): `config.graph_shape()` (shared by the batch) or
                   (B, *graph_shape) (one per sample); torch or numpy, 0/1 values.
    feature_mask=  an already expanded element graph, broadcastable to (B, D, H', W') (what the evaluation
                   runner passes; also the positional second argument, as in ACT).
    batch[GRAPH]   a compact graph stored in the batch (e.g. one per sample from a data loader).
If none is given, `compute_loss` draws one: in train mode from torch's global RNG per `graph_sampling` (so a
seeded training step is reproducible and resumable); in eval mode (validation) one graph per sample from a
generator with a fixed seed, so validation losses are comparable across steps. `forward` and `predict_chunk`
require a graph; inference uses z = 0 as in ACT.

The network (`CausalACT`, ACT's network plus the graph's projection) takes only the expanded mask; the policy
(`CausalACTPolicy`) is the one home of graph handling: shapes, drawing training graphs, expanding, checking.

`graph` is keyword-only because ACT's `compute_loss` calls `self.forward(batch, feature_mask)` positionally:
keeping ACT's positional signature means a positional second argument always means an element-level mask.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from causal_act.policies.act.modeling import ACT, ACTPolicy, as_float_tensor, check_feature_mask
from causal_act.policies.causal_act.configuration import CausalACTConfig
from causal_act.policies.causal_act.graph import (
    expand_graph,
    full_graph,
    parse_granularity,
    patch_grid,
    sample_graph,
    split_batch,
)
from causal_act.policies.factory import CAUSAL_ACT_TYPE
from causal_act.policies.keys import GRAPH, OBS_QPOS

# Seed of the graphs drawn for eval-mode `compute_loss` calls without a graph (validation).
VALIDATION_GRAPH_SEED = 0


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


class CausalACTPolicy(ACTPolicy):
    """Causal-ACT policy: the `CausalACT` network, ACT's pre- and post-processing, and the graphs (their shapes,
    training draws, expansion and checks). See the module docstring for how the graph enters the model.

    Args:
        config: a `CausalACTConfig` (input_mode must be "image").
        load_backbone_weights: as for `ACTPolicy`.
    """

    policy_type = CAUSAL_ACT_TYPE
    config_class = CausalACTConfig
    network_class = CausalACT
    takes_graph = True

    def __init__(self, config: CausalACTConfig, load_backbone_weights: bool = True) -> None:
        if not isinstance(config, CausalACTConfig):
            raise TypeError(f"CausalACTPolicy needs a CausalACTConfig; got {type(config).__name__}")
        super().__init__(config, load_backbone_weights=load_backbone_weights)
        self.config: CausalACTConfig
        anchor = config.anchor_graph()  # unpacked once, not on every training step
        self._anchor = None if anchor is None else torch.from_numpy(anchor).float()  # (*graph_shape)

    # ------------------------------------------------------------------------------------------------------
    # Graphs.
    # ------------------------------------------------------------------------------------------------------
    def graph_shape(self) -> tuple[int, ...]:
        """Shape of one compact graph at the configured granularity."""
        return self.config.graph_shape()

    def full_graph(self) -> Tensor:
        """The all-ones compact graph (keeps every feature)."""
        return full_graph(self.graph_shape())

    def sample_graph(self, batch_size: int, generator: torch.Generator | None = None,
                     sampling: str | None = None) -> Tensor:
        """A random compact training graph (CPU, float32): `graph_shape` for "per_batch", (B, *graph_shape)
        for "per_sample" (`sampling` defaults to the config's). generator None = torch's global RNG."""
        sampling = self.config.graph_sampling if sampling is None else sampling
        if sampling not in ("per_batch", "per_sample"):
            raise ValueError(f"sampling must be 'per_batch' or 'per_sample'; got {sampling!r}")
        batch = batch_size if sampling == "per_sample" else None
        lo, hi = self.config.graph_p, self.config.graph_p_max
        if hi is None:
            g = sample_graph(self.graph_shape(), lo, generator, batch=batch)
        else:  # each graph first draws its own keep probability from [lo, hi]
            n = 1 if batch is None else batch
            p = lo + (hi - lo) * torch.rand(n, generator=generator)  # (n,)
            u = torch.rand((n, *self.graph_shape()), generator=generator)  # (n, *graph_shape)
            g = (u < p.view(n, *([1] * len(self.graph_shape())))).float()
            g = g if batch is not None else g[0]
        if self._anchor is not None and self.config.graph_anchor_mode == "within":  # a random part of the anchor
            g = torch.minimum(g, self._anchor)
        elif self._anchor is not None:  # "union": the anchor's bits are kept by every graph
            g = torch.maximum(g, self._anchor)
        return g

    def expand_graph(self, graph: Any, batch_size: int | None = None) -> Tensor:
        """Element-level float mask (1 or B, D, H', W') on the model's device of a compact graph.

        batch_size: if given, a per-sample graph must have exactly this many graphs."""
        g = graph if isinstance(graph, Tensor) else torch.as_tensor(np.asarray(graph))
        n, _ = split_batch(g, self.graph_shape(), name=f"graph ({self.config.graph_granularity} granularity)")
        if n is not None and batch_size is not None and n not in (1, batch_size):
            raise ValueError(f"graph holds {n} per-sample graphs but the batch has {batch_size} samples")
        g = g.to(self.qpos_mean.device)
        return expand_graph(g, self.config.graph_granularity, self.feature_shape())  # (1 or B, D, H', W')

    def graph_mask(self, graph: Any) -> Tensor:
        """A caller's graph as the float mask `feature_mask` takes: a compact graph of this policy's granularity
        (`graph_shape()`) expanded to (1, D, H', W'), or an already expanded mask (checked by ACT, shape kept).

        The compact shape is tried first: a channel graph (D,) would otherwise broadcast along W'."""
        g = as_float_tensor(graph)
        compact = tuple(self.graph_shape())
        if tuple(g.shape) == compact:
            return self.expand_graph(g)  # (1, D, H', W')
        try:
            return super().graph_mask(g)
        except ValueError:
            raise ValueError(
                f"graph of shape {tuple(g.shape)} fits neither this policy's compact graph shape {compact} "
                f"({self.config.graph_granularity!r} granularity) nor its feature map {(1, *self.feature_shape())}"
            ) from None

    def _check_feature_mask(self, mask: Any, batch_size: int) -> Tensor:
        m = as_float_tensor(mask)
        full = (batch_size, *self.feature_shape())
        check_feature_mask(m, full, hint=f" (expected (1 or B, D, H', W') = (1 or {batch_size}, "
                                         f"{', '.join(map(str, full[1:]))}))")
        m = m.reshape((1,) * (4 - m.ndim) + tuple(m.shape))  # (B' or 1, D or 1, H' or 1, W' or 1)
        m = m.to(device=self.qpos_mean.device)
        # Full size so that the graph tokens always see a D-vector per cell.
        return m.expand(m.shape[0], *full[1:])  # (B' or 1, D, H', W')

    def resolve_mask(
        self, batch: Mapping[str, Tensor], graph: Any = None, feature_mask: Any = None
    ) -> Tensor | None:
        """The expanded (1 or B, D, H', W') mask from whichever graph source is given, or None if none is."""
        if OBS_QPOS not in batch:
            raise KeyError(f"batch lacks {OBS_QPOS!r}")
        b = batch[OBS_QPOS].shape[0]
        sources = [name for name, v in (("graph", graph), ("feature_mask", feature_mask),
                                        (f"batch[{GRAPH!r}]", batch.get(GRAPH))) if v is not None]
        if len(sources) > 1:
            raise ValueError(f"give the graph only once; got {' and '.join(sources)}")
        if graph is None and feature_mask is None and batch.get(GRAPH) is not None:
            graph = batch[GRAPH]
        if graph is not None:
            return self.expand_graph(graph, batch_size=b)
        if feature_mask is not None:
            return self._check_feature_mask(feature_mask, b)
        return None

    def _require_mask(self, where: str, batch, graph, feature_mask) -> Tensor:
        mask = self.resolve_mask(batch, graph, feature_mask)
        if mask is None:
            raise ValueError(
                f"CausalACTPolicy.{where} needs a causal graph: pass graph= (compact, shape {self.graph_shape()} "
                f"at {self.config.graph_granularity!r} granularity, e.g. the searched g* or policy.full_graph()), "
                f"feature_mask= (expanded, (1, {', '.join(map(str, self.feature_shape()))})) or batch[{GRAPH!r}]"
            )
        return mask

    # ------------------------------------------------------------------------------------------------------
    # Forward.
    # ------------------------------------------------------------------------------------------------------
    def forward(
        self, batch: Mapping[str, Tensor], feature_mask: Any = None, *, graph: Any = None
    ) -> tuple[Tensor, tuple[Tensor | None, Tensor | None]]:
        """ACT's forward under a graph (required; see the module docstring for the sources)."""
        mask = self._require_mask("forward", batch, graph, feature_mask)
        obs = {k: v for k, v in batch.items() if k != GRAPH}
        return super().forward(obs, mask)

    def compute_loss(
        self, batch: Mapping[str, Tensor], feature_mask: Any = None, *, graph: Any = None
    ) -> tuple[Tensor, dict[str, float]]:
        """ACT's loss under the given graph, or under a random one when none is given (module docstring)."""
        mask = self.resolve_mask(batch, graph, feature_mask)
        if mask is None:
            b = batch[OBS_QPOS].shape[0]
            if self.training:
                g = self.sample_graph(b)  # torch's global RNG: seeded per step by the trainer
            else:
                gen = torch.Generator().manual_seed(VALIDATION_GRAPH_SEED)
                g = self.sample_graph(b, generator=gen, sampling="per_sample")  # (B, *graph_shape)
            mask = self.expand_graph(g, batch_size=b)
        obs = {k: v for k, v in batch.items() if k != GRAPH}
        return super().compute_loss(obs, mask)

    @torch.no_grad()
    def predict_chunk(self, batch: Mapping[str, Tensor], feature_mask: Any = None, *, graph: Any = None) -> Tensor:
        """Un-normalised action chunk (B, S, action_dim) under the graph (required), z = 0."""
        mask = self._require_mask("predict_chunk", batch, graph, feature_mask)
        obs = {k: v for k, v in batch.items() if k != GRAPH}
        return super().predict_chunk(obs, mask)
