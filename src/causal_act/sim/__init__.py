"""Simulation: the ALOHA cube-transfer environment and its scenes. Never imports torch."""

# The GL backend (MUJOCO_GL) is chosen by causal_act/__init__.py, before any module here imports mujoco.
from causal_act.sim.env import ENV_ID, SimulationUnstable, TransferCubeEnv, register_env
from causal_act.sim.scene import Scene, load_scene

register_env()

__all__ = ["ENV_ID", "SimulationUnstable", "TransferCubeEnv", "Scene", "load_scene", "register_env"]
