"""Causal-ACT: ACT with a binary causal graph over its image features (Chen et al. 2025), pure torch."""

from causal_act.policies.causal_act.configuration import CausalACTConfig, causal_act_preset
from causal_act.policies.causal_act.graph import (
    expand_graph,
    full_graph,
    graph_shape,
    graph_to_cells,
    sample_graph,
)
from causal_act.policies.causal_act.modeling import CausalACTPolicy
from causal_act.policies.causal_act.network import CausalACT
from causal_act.presets import PRESET_NAMES

__all__ = [
    "CausalACT",
    "CausalACTConfig",
    "CausalACTPolicy",
    "PRESET_NAMES",
    "causal_act_preset",
    "expand_graph",
    "full_graph",
    "graph_shape",
    "graph_to_cells",
    "sample_graph",
]
