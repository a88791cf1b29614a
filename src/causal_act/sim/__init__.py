"""Simulation: the ALOHA cube-transfer environment and its scenes. Never imports torch.

Importing this package imports nothing heavy: `constants` and `scene` load without MuJoCo (the command line's
``--help`` reads them); the environment's names below import MuJoCo on first use.
"""

# The GL backend (MUJOCO_GL) is chosen by causal_act/__init__.py, before any module here imports mujoco.
from importlib import import_module

_WHERE = {"ENV_ID": "causal_act", "register_env": "causal_act", "SimulationUnstable": "causal_act.sim.env",
          "TransferCubeEnv": "causal_act.sim.env", "Scene": "causal_act.sim.scene",
          "load_scene": "causal_act.sim.scene"}

__all__ = ["ENV_ID", "SimulationUnstable", "TransferCubeEnv", "Scene", "load_scene", "register_env"]


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'causal_act.sim' has no attribute '{name}'")
