"""Simulation: the ALOHA cube-transfer environment and its scenes. Never imports torch."""

from causal_act.sim.rendering import select_gl_backend

select_gl_backend()  # must run before the first `import mujoco`

from causal_act.sim.env import ENV_ID, TransferCubeEnv, register_env  # noqa: E402
from causal_act.sim.scene import Scene, load_scene  # noqa: E402

register_env()

__all__ = ["ENV_ID", "TransferCubeEnv", "Scene", "load_scene", "register_env"]
