"""Search for Causal-ACT's causal graph (simulator-independent; the caller supplies the episode returns)."""

from causal_act.search.intervention import TargetedInterventionSearch, load_graph, save_graph

__all__ = ["TargetedInterventionSearch", "load_graph", "save_graph"]
