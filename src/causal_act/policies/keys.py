"""Names of the entries of a policy batch.

Every producer (dataset, simulator wrapper) and consumer (policy, trainer, evaluator) of a batch uses these
constants, never string literals, so that a rename is a one-line change.

Shapes, with B the batch size and S the action chunk length:

- ``OBS_QPOS``: (B, 14) float, joint positions of both arms (6 joints + gripper each), raw (not normalized).
- ``OBS_IMAGE``: (B, 3, H, W), uint8 in [0, 255] or float in [0, 1]; the top camera.
- ``OBS_CUBE_POSE``: (B, 7) float, true cube pose (x, y, z, qw, qx, qy, qz); only for the oracle input mode.
- ``ACTION``: (B, S, 14) float, raw joint-position targets for the next S steps.
- ``ACTION_IS_PAD``: (B, S) bool, True where the chunk runs past the end of the episode (padding).
- ``GRAPH``: reserved for Causal-ACT (the binary causal graph that masks the image features).
"""

OBS_QPOS = "observation.qpos"
OBS_IMAGE = "observation.images.top"
OBS_CUBE_POSE = "observation.cube_pose"
ACTION = "action"
ACTION_IS_PAD = "action_is_pad"
GRAPH = "graph"

__all__ = ["OBS_QPOS", "OBS_IMAGE", "OBS_CUBE_POSE", "ACTION", "ACTION_IS_PAD", "GRAPH"]
