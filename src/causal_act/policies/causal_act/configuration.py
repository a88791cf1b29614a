"""Configuration of the Causal-ACT policy: ACT plus the causal graph that masks its image features.

`CausalACTConfig` extends `ACTConfig` with the graph fields (see its docstring). Presets come from
`causal_act_preset(name)`: the ACT preset of the same name plus the preset's graph settings, both held by the
preset's record in `causal_act.presets` (the paper's: element graph, graph tokens in the encoder, one
Bernoulli(0.5) graph per minibatch; the cpu preset's: the same with one graph per sample).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from causal_act.policies.act.configuration import ACTConfig, _is_number, act_preset
from causal_act.policies.causal_act.graph import GRANULARITIES, graph_shape, parse_granularity, unpack_graph
from causal_act.presets import get_preset

GRAPH_ENCODINGS = ("tokens", "add", "none")
GRAPH_SAMPLINGS = ("per_batch", "per_sample")
GRAPH_SITES = ("features", "image")
GRAPH_ANCHOR_MODES = ("union", "within")
# Granularities whose bits each switch off whole cells (what an image-site graph can mask).
CELL_GRANULARITY_KINDS = ("token", "grid", "patch")


@dataclass
class CausalACTConfig(ACTConfig):
    """Hyperparameters of a Causal-ACT policy: all of `ACTConfig`'s, plus:

    Causal graph:
        graph_granularity: what one bit of the graph g switches off in the (D, H', W') projected feature map.
            "element" (the paper: one bit per entry, D*H'*W' bits), "token" (one bit per spatial cell, H'*W'),
            "channel" (one bit per feature channel, D), or "grid:RxC" (one bit per block of an R x C partition
            of the H' x W' grid; needs R <= H', C <= W'; see `graph.py` for the split rule). Coarser graphs
            have far fewer bits, so the targeted-intervention search can identify them from 50 episodes.
            "patch:RxC" (image site only): one bit per patch of an R x C grid of image patches finer than the
            cells (R = a H', C = b W', e.g. "patch:16x20" = 2 x 2 patches a cell of the cpu preset's 8 x 10),
            so that a graph can keep part of a cell's pixels (the arms' path) and drop the rest (a small object
            beside it); a cell's features count as kept when any of its patches is.
        graph_encoding: how the model is told g (the paper's pi(a | x*g, g, ...)).
            "tokens": g, expanded to element level, gives H'*W' extra encoder tokens: the D-bit column of g
            at each cell goes through a Linear(D -> D); the token's position embedding is that cell's 2D sine
            embedding plus a learned "graph token" embedding. "add": the same Linear(D -> D) of each cell's
            column is added to that cell's (masked) image token, i.e. a linear map of [x*g, g] concatenated along
            the feature axis as in de Haan et al., with no extra tokens (the encoder keeps ACT's length, so a
            step costs about ACT's). "none": g only masks the features (an ablation).
        graph_sampling: how training draws graphs when none is given. "per_batch" (one graph shared by the
            minibatch, the authors' code) or "per_sample" (one per sample, de Haan et al. 2019).
        graph_p: probability that a bit of a training graph is 1 (kept), in [0, 1). 0.5 in the paper. 0 with
            an anchor: every training graph is the anchor (without one: the whole image dropped).
        graph_p_max: None (every training graph keeps each bit with probability graph_p), or the upper end of
            a range: each training graph (each sample's with "per_sample") first draws its own keep
            probability uniformly from [graph_p, graph_p_max], so the model sees sparse and dense graphs.
        graph_anchor: None, or a compact graph (`graph.pack_graph` text; `train --graph-anchor G.npy` sets it)
            whose kept bits every training graph keeps: training graphs are anchor OR random. Set to a searched
            g*, it adapts a trained model to g* and to the graphs around it (g* itself at graph_p = 0), so
            that the graph it is run under at test time is one it has seen (issue 27's "anchored" stage).
        graph_anchor_mode: how the anchor shapes the training graphs. "union": anchor OR random (above).
            "within": anchor AND random, so every training graph is a random part of the anchor (each of its
            bits kept at the graph's keep probability, no other bit ever): the model learns to act on g*
            with any of its cells missing, so that it does not lean on what one kept cell shows.
        graph_site: where g acts. "features" (the paper): on the projected feature map after the backbone.
            "image": each cell's bit also blanks that cell's patch of the image before the backbone (the
            patch of pixels that maps onto the cell: 15 x 16 pixels for an 8 x 10 grid at 120 x 160; blanked
            = the ImageNet mean colour, 0 after normalisation), so a dropped cell cannot leak into its
            neighbours through the backbone's receptive field. Needs a "token", "grid:RxC" or "patch:RxC"
            granularity.
    """

    graph_granularity: str = "element"
    graph_encoding: str = "tokens"
    graph_sampling: str = "per_batch"
    graph_p: float = 0.5
    graph_p_max: float | None = None
    graph_anchor: str | None = None
    graph_anchor_mode: str = "union"
    graph_site: str = "features"

    def validate(self) -> None:
        super().validate()
        if self.input_mode != "image":
            raise ValueError(
                f"CausalACTConfig.input_mode must be 'image' (the graph masks image features); got {self.input_mode!r}"
            )
        try:
            parse_granularity(self.graph_granularity)
            graph_shape(self.graph_granularity, self.feature_shape())
        except ValueError as exc:
            raise ValueError(
                f"CausalACTConfig.graph_granularity: {exc} (valid forms: {list(GRANULARITIES)})"
            ) from None
        for name, choices in (("graph_encoding", GRAPH_ENCODINGS), ("graph_sampling", GRAPH_SAMPLINGS),
                              ("graph_site", GRAPH_SITES), ("graph_anchor_mode", GRAPH_ANCHOR_MODES)):
            if getattr(self, name) not in choices:
                raise ValueError(f"CausalACTConfig.{name} must be one of {list(choices)}; got {getattr(self, name)!r}")
        if not _is_number(self.graph_p) or not 0.0 <= self.graph_p < 1.0:
            raise ValueError(f"CausalACTConfig.graph_p must be a number in [0, 1); got {self.graph_p!r}")
        if self.graph_p_max is not None and (
            not _is_number(self.graph_p_max) or not self.graph_p < self.graph_p_max <= 1.0
        ):
            raise ValueError(
                f"CausalACTConfig.graph_p_max must be None or a number in (graph_p, 1] = ({self.graph_p}, 1]; "
                f"got {self.graph_p_max!r}"
            )
        if self.graph_anchor is not None:
            self.anchor_graph()  # a ValueError naming the field if it is not a packed graph of graph_shape()
        elif self.graph_anchor_mode != "union":
            raise ValueError(f"CausalACTConfig.graph_anchor_mode={self.graph_anchor_mode!r} needs a graph_anchor")
        if self.graph_site == "image" and parse_granularity(self.graph_granularity)[0] not in CELL_GRANULARITY_KINDS:
            raise ValueError(
                "CausalACTConfig.graph_site='image' blanks whole image patches, so graph_granularity must be "
                f"'token', 'grid:RxC' or 'patch:RxC'; got {self.graph_granularity!r}"
            )
        if self.graph_site != "image" and parse_granularity(self.graph_granularity)[0] == "patch":
            raise ValueError(f"CausalACTConfig.graph_granularity={self.graph_granularity!r} blanks image patches "
                             "finer than the feature cells, so it needs graph_site='image'")

    def feature_shape(self) -> tuple[int, int, int]:
        """(D, H', W') of the projected feature map that g masks."""
        h, w = self.feature_grid()
        return self.hidden_dim, h, w

    def graph_shape(self) -> tuple[int, ...]:
        """Shape of one compact graph at `graph_granularity`."""
        return graph_shape(self.graph_granularity, self.feature_shape())

    def anchor_graph(self) -> np.ndarray | None:
        """The compact anchor graph (uint8, `graph_shape()`) every training graph keeps, or None."""
        if self.graph_anchor is None:
            return None
        if not isinstance(self.graph_anchor, str):
            raise ValueError("CausalACTConfig.graph_anchor must be None or a packed graph (graph.pack_graph text); "
                             f"got {type(self.graph_anchor).__name__}")
        try:
            return unpack_graph(self.graph_anchor, self.graph_shape())
        except ValueError as exc:
            raise ValueError(f"CausalACTConfig.graph_anchor: {exc}") from None

    @classmethod
    def from_act_config(cls, act: ACTConfig, **graph_fields: Any) -> "CausalACTConfig":
        """A Causal-ACT config with `act`'s fields and the given graph fields (the rest take defaults)."""
        return cls(**act.to_dict(), **graph_fields)


def causal_act_preset(name: str) -> CausalACTConfig:
    """A fresh `CausalACTConfig`: ACT's preset `name` plus its graph settings (both from `causal_act.presets`)."""
    return CausalACTConfig.from_act_config(act_preset(name), **get_preset(name).graph)
