"""causal-act: Causal-ACT on the simulated ALOHA cube-transfer task.

Importing the package registers the gymnasium environment ``causal_act/TransferCube-v0`` (as gym-aloha does),
cheaply: the entry point is a string, so neither MuJoCo nor torch is imported, and no GL context is made, until
``gym.make``. It first chooses MuJoCo's headless GL backend (``causal_act._gl``): every module of the package is
imported after this file, so none can import mujoco before MUJOCO_GL is set.
"""

from causal_act._gl import select_gl_backend

select_gl_backend()  # before anything imports mujoco: MuJoCo reads MUJOCO_GL once, at its import

__version__ = "0.1.0"

ENV_ID = "causal_act/TransferCube-v0"
_EPISODE_STEPS = 400  # causal_act.sim.constants.EPISODE_STEPS (not imported: causal_act.sim imports mujoco)


def register_env() -> None:
    """Register ``ENV_ID`` with gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry  # here: `import causal_act` stays cheap

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="causal_act.sim.env:TransferCubeEnv", max_episode_steps=_EPISODE_STEPS)


register_env()
