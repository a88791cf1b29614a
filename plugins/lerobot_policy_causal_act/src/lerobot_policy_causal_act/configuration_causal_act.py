"""`CausalACTConfig`: LeRobot's `PreTrainedConfig` plus causal-act's `PluginSettings` (the fields are documented
there, in causal_act/interop/lerobot_policy.py). `--policy.type=causal_act`."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig

from causal_act.interop.lerobot_policy import (
    PLUGIN_TYPE,
    POLICIES,
    PluginError,
    PluginSettings,
    features_of,
    resolved_chunk_size,
    settings_of,
)
from causal_act.presets import get_preset


@PreTrainedConfig.register_subclass(PLUGIN_TYPE)
@dataclass
class CausalACTConfig(PreTrainedConfig, PluginSettings):
    """Causal-ACT (or ACT) of causal-act for LeRobot: our preset's network with LeRobot's features."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.policy not in POLICIES:
            raise PluginError(f"--policy.policy must be one of {list(POLICIES)}; got {self.policy!r}")
        get_preset(self.preset)  # a ValueError naming the presets
        chunk = resolved_chunk_size(settings_of(self))
        if self.n_action_steps is not None and not 1 <= self.n_action_steps <= chunk:
            raise PluginError(f"--policy.n_action_steps must be in 1..{chunk} (the chunk size); "
                              f"got {self.n_action_steps}")
        if self.n_obs_steps != 1:
            raise PluginError(f"--policy.n_obs_steps must be 1 (one observation a query); got {self.n_obs_steps}")

    # The network's optimisation settings: those of our config (its preset's unless overridden).
    def _network(self) -> dict:
        import json

        from causal_act.presets import get_preset

        if self.network_config:
            return json.loads(self.network_config)
        return dict(get_preset(self.preset).act)

    def get_optimizer_preset(self) -> AdamWConfig:
        net = self._network()
        return AdamWConfig(lr=float(net.get("lr", 1e-5)), weight_decay=float(net.get("weight_decay", 1e-4)),
                           betas=tuple(net.get("betas", (0.9, 0.999))))

    def get_scheduler_preset(self) -> None:
        return None  # a constant learning rate, as LeRobot's ACT (our presets' warm-up / cosine: not carried over)

    def validate_features(self) -> None:
        features_of(self.input_features or {}, self.output_features or {})

    @property
    def chunk(self) -> int:
        return resolved_chunk_size(settings_of(self))

    @property
    def action_steps(self) -> int:
        return self.n_action_steps or self.chunk

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk))

    @property
    def reward_delta_indices(self) -> None:
        return None
