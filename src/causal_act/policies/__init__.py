"""Policies (pure torch; nothing here imports the simulator).

- `causal_act.policies.keys`: names of the batch entries.
- `causal_act.policies.act`: the ACT policy (`ACTConfig`, `act_preset`, `ACTPolicy`).
- `causal_act.policies.checkpoint`: `save_checkpoint` / `load_checkpoint` for all policies.

This package module stays light (no torch import) so that data code can import the keys cheaply.
"""

from causal_act.policies.keys import ACTION, ACTION_IS_PAD, GRAPH, OBS_CUBE_POSE, OBS_IMAGE, OBS_QPOS

__all__ = ["ACTION", "ACTION_IS_PAD", "GRAPH", "OBS_CUBE_POSE", "OBS_IMAGE", "OBS_QPOS"]
