"""The Causal-ACT policy (`CausalACTPolicy`): ACT's policy over the `CausalACT` network (`network.py`, where how g
enters the model is told), and the one home of graph handling: shapes, drawing training graphs, expanding, checks.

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

`graph` is keyword-only because ACT's `compute_loss` calls `self.forward(batch, feature_mask)` positionally:
keeping ACT's positional signature means a positional second argument always means an element-level mask.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

from causal_act.policies.act.modeling import ACTPolicy
from causal_act.policies.act.network import as_float_tensor, check_feature_mask
from causal_act.policies.causal_act.configuration import CausalACTConfig
from causal_act.policies.causal_act.graph import expand_graph, full_graph, split_batch, training_graph
from causal_act.policies.causal_act.network import CausalACT
from causal_act.policies.factory import CAUSAL_ACT_TYPE
from causal_act.policies.keys import GRAPH, OBS_QPOS

# Seed of the graphs drawn for eval-mode `compute_loss` calls without a graph (validation).
VALIDATION_GRAPH_SEED = 0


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
        return training_graph(self.graph_shape(), self.config.graph_p, self.config.graph_p_max,
                              batch_size if sampling == "per_sample" else None, generator, self._anchor,
                              self.config.graph_anchor_mode)

    def expand_graph(self, graph: Any, batch_size: int | None = None) -> Tensor:
        """Element-level float mask (1 or B, D, H', W') on the model's device of a compact graph.

        batch_size: if given, a per-sample graph must have exactly this many graphs."""
        g = graph if isinstance(graph, Tensor) else torch.as_tensor(np.asarray(graph))
        n, _ = split_batch(g, self.graph_shape(), name=f"graph ({self.config.graph_granularity} granularity)")
        if n is not None and batch_size is not None and n not in (1, batch_size):
            raise ValueError(f"graph holds {n} per-sample graphs but the batch has {batch_size} samples")
        g = g.to(self.normalizer.qpos_mean.device)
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
        m = m.to(device=self.normalizer.qpos_mean.device)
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
