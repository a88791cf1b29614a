"""LeRobot plugin of causal-act: the policy type "causal_act" and the env type "causal_act".

Importing it (LeRobot's `register_third_party_plugins` does, for every installed "lerobot_policy_*" distribution)
registers `CausalACTConfig` with LeRobot's policy configs, `CausalActEnv` with its env configs, and the gym id of
our scenes. The factory then finds `CausalACTPolicy` in `modeling_causal_act` and
`make_causal_act_pre_post_processors` in `processor_causal_act` (LeRobot 0.4.4's policies/factory.py).
"""

from lerobot_policy_causal_act.configuration_causal_act import CausalACTConfig
from lerobot_policy_causal_act.env_causal_act import CausalActEnv, register_gym_env

register_gym_env()

__all__ = ["CausalACTConfig", "CausalActEnv"]
