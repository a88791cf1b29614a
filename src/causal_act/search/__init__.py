"""Search for Causal-ACT's causal graph (simulator-independent; the caller supplies the episode returns).

Graph files (`save_graph` / `load_graph`) live with the policy: `causal_act.policies.causal_act.graph_io`."""

from causal_act.search.intervention import TargetedInterventionSearch

__all__ = ["TargetedInterventionSearch"]
