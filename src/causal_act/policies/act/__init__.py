"""ACT: Action Chunking Transformer policy (Zhao et al. 2023), pure torch: the network `ACT`, the policy `ACTPolicy`."""

from causal_act.policies.act.backbone import FrozenBatchNorm2d, resolve_backbone
from causal_act.policies.act.configuration import ACTConfig, act_preset
from causal_act.policies.act.modeling import ACTPolicy
from causal_act.policies.act.network import ACT
from causal_act.presets import PRESET_NAMES

__all__ = ["ACT", "ACTConfig", "ACTPolicy", "FrozenBatchNorm2d", "PRESET_NAMES", "act_preset", "resolve_backbone"]
