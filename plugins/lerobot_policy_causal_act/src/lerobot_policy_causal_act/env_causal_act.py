"""causal-act's scenes in lerobot-eval: `--env.type=causal_act --env.scene=distractors|clean|randomized:K|FILE.json`.

`CausalActEnv` (LeRobot's `EnvConfig`) makes, through `gym.make`, `LeRobotTransferCube`: our `TransferCubeEnv`
with LeRobot's observation keys (``pixels/top`` -> observation.images.top, ``agent_pos`` -> observation.state,
as LeRobot's ALOHA env). The images are made by the image pipeline of the policy's training data (120 x 160
rendered at 480 x 640 and area-downsampled, the cpu preset's, by default): set `observation_height` /
`observation_width` / `render_height` / `render_width` / `quality` as `causal-act record` made them. An episode is
400 steps; it ends early once the cube is transferred (`is_success`, what `causal-act eval` counts as transferred).
The same seed gives the same cube pose (and scene) as `causal-act eval --seed-start`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from causal_act.sim import constants as C

PACKAGE = "lerobot_policy_causal_act"
TASK = "TransferCube-v0"
GYM_ID = f"{PACKAGE}/{TASK}"


class LeRobotTransferCube(gym.Env):
    """`TransferCubeEnv` with LeRobot's observations: {"pixels": {"top": (H, W, 3) uint8}, "agent_pos": (14,)}."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / C.CONTROL_DT)}

    def __init__(self, scene: str = "distractors", image_size=(120, 160), render_size=(480, 640),
                 quality: str = "fast", render_mode: str = "rgb_array"):
        from causal_act.data.lerobot import TASK as TASK_TEXT
        from causal_act.sim import TransferCubeEnv

        self.env = TransferCubeEnv(scene, image_size=tuple(image_size),
                                   render_size=None if render_size is None else tuple(render_size),
                                   render_quality=quality, cameras=(C.TOP_CAMERA,))
        self.render_mode = render_mode
        h, w = self.env.pipeline.image_size
        self.observation_space = spaces.Dict({
            "pixels": spaces.Dict({"top": spaces.Box(0, 255, (h, w, 3), np.uint8)}),
            "agent_pos": spaces.Box(-np.inf, np.inf, (C.STATE_DIM,), np.float64),
        })
        self.action_space = self.env.action_space
        self.task = self.task_description = TASK_TEXT
        self._last = None

    def _obs(self, obs: dict) -> dict:
        self._last = obs["images"][C.TOP_CAMERA]
        return {"pixels": {"top": self._last}, "agent_pos": obs["qpos"]}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed, options=options)
        return self._obs(obs), info

    def step(self, action):
        obs, reward, _, truncated, info = self.env.step(action)
        return self._obs(obs), reward, bool(info["is_success"]), truncated, info

    def render(self):
        return self._last

    def close(self):
        self.env.close()


def register_gym_env() -> None:
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point=f"{PACKAGE}.env_causal_act:LeRobotTransferCube",
                     max_episode_steps=C.EPISODE_STEPS)


@EnvConfig.register_subclass("causal_act")
@dataclass
class CausalActEnv(EnvConfig):
    """`--env.type=causal_act`: our ALOHA cube transfer in a scene of causal-act."""

    task: str | None = TASK
    fps: int = round(1 / C.CONTROL_DT)  # 50
    episode_length: int = C.EPISODE_STEPS  # 400
    scene: str = "distractors"
    observation_height: int = 120
    observation_width: int = 160
    render_height: int | None = 480
    render_width: int | None = 640
    quality: str = "fast"
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(C.ACTION_DIM,))})
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels/top": f"{OBS_IMAGES}.top"})

    def __post_init__(self):
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(C.STATE_DIM,))
        self.features["pixels/top"] = PolicyFeature(type=FeatureType.VISUAL,
                                                    shape=(self.observation_height, self.observation_width, 3))

    @property
    def package_name(self) -> str:
        return PACKAGE

    @property
    def gym_kwargs(self) -> dict:
        render = None if self.render_height is None else (self.render_height, self.render_width)
        return {"scene": self.scene, "image_size": (self.observation_height, self.observation_width),
                "render_size": render, "quality": self.quality, "render_mode": self.render_mode,
                "max_episode_steps": self.episode_length}
