"""Build a policy by name and preset: the one place that knows which policy types exist."""

from __future__ import annotations

from typing import Any

POLICY_TYPES = ("act",)


def policy_config(policy: str, preset: str, overrides: dict[str, Any] | None = None):
    """The named preset's config with ``overrides`` applied (each override is validated by the config)."""
    overrides = dict(overrides or {})
    if policy == "act":
        from causal_act.policies.act.configuration import ACTConfig, act_preset

        config = act_preset(preset)
        unknown = set(overrides) - {f.name for f in __import__("dataclasses").fields(ACTConfig)}
        if unknown:
            raise ValueError(f"unknown option(s) for policy 'act': {sorted(unknown)}")
        return config.replace(**overrides)
    raise ValueError(f"unknown policy '{policy}'; one of {list(POLICY_TYPES)}")


def make_policy(policy: str, config):
    if policy == "act":
        from causal_act.policies.act.modeling import ACTPolicy

        return ACTPolicy(config)
    raise ValueError(f"unknown policy '{policy}'; one of {list(POLICY_TYPES)}")
