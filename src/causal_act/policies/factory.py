"""Build a policy by name and preset: the one place that knows which policy types exist."""

from __future__ import annotations

import dataclasses
from typing import Any

# Accepted names; "causal-act" is an alias of "causal_act" (the checkpoint's policy_type).
POLICY_TYPES = ("act", "causal_act", "causal-act")
_ALIASES = {"causal-act": "causal_act"}


def canonical_policy(policy: str) -> str:
    """The policy_type a name stands for ("causal-act" -> "causal_act"); ValueError for unknown names."""
    if policy not in POLICY_TYPES:
        raise ValueError(f"unknown policy '{policy}'; one of {list(POLICY_TYPES)}")
    return _ALIASES.get(policy, policy)


def _preset_and_class(policy: str, preset: str):
    policy = canonical_policy(policy)
    if policy == "act":
        from causal_act.policies.act.configuration import ACTConfig, act_preset

        return act_preset(preset), ACTConfig
    from causal_act.policies.causal_act.configuration import CausalACTConfig, causal_act_preset

    return causal_act_preset(preset), CausalACTConfig


def policy_config(policy: str, preset: str, overrides: dict[str, Any] | None = None):
    """The named preset's config with ``overrides`` applied (each override is validated by the config)."""
    overrides = dict(overrides or {})
    config, config_class = _preset_and_class(policy, preset)
    unknown = set(overrides) - {f.name for f in dataclasses.fields(config_class)}
    if unknown:
        raise ValueError(f"unknown option(s) for policy '{policy}': {sorted(unknown)}")
    return config.replace(**overrides)


def make_policy(policy: str, config):
    policy = canonical_policy(policy)
    if policy == "act":
        from causal_act.policies.act.modeling import ACTPolicy

        return ACTPolicy(config)
    from causal_act.policies.causal_act.modeling import CausalACTPolicy

    return CausalACTPolicy(config)
