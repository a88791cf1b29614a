"""Build a policy by name and preset: the one place that knows which policy types exist.

`POLICIES` maps each policy_type (what a checkpoint records) to where its class and its presets live, as
"package.module:name" strings imported on first use, so that this module imports neither torch nor any policy.
Training (`policy_config`, `make_policy`) and checkpoint loading (`policy_class`) both read it; a new policy
type is one `register_policy` call.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any


@dataclasses.dataclass(frozen=True)
class PolicyEntry:
    """Where a policy type lives: its class ("module:Class") and its preset function ("module:function").

    The class has class attributes `policy_type` and `config_class` and a constructor
    `(config, load_backbone_weights: bool = True)`; the preset function maps a preset name to a fresh config."""

    policy: str
    preset: str


ACT_TYPE = "act"  # the policy_type of `ACTPolicy`
CAUSAL_ACT_TYPE = "causal_act"  # the policy_type of `CausalACTPolicy`
POLICIES: dict[str, PolicyEntry] = {
    ACT_TYPE: PolicyEntry(policy="causal_act.policies.act.modeling:ACTPolicy",
                          preset="causal_act.policies.act.configuration:act_preset"),
    CAUSAL_ACT_TYPE: PolicyEntry(policy="causal_act.policies.causal_act.modeling:CausalACTPolicy",
                                 preset="causal_act.policies.causal_act.configuration:causal_act_preset"),
}
# Other accepted names; "causal-act" is an alias of "causal_act" (the checkpoint's policy_type).
_ALIASES = {"causal-act": CAUSAL_ACT_TYPE}
POLICY_TYPES = (*POLICIES, *_ALIASES)


def register_policy(policy_type: str, policy: str, preset: str) -> None:
    """Make training and `load_checkpoint` know a policy type (targets as "package.module:name")."""
    global POLICY_TYPES
    POLICIES[policy_type] = PolicyEntry(policy=policy, preset=preset)
    POLICY_TYPES = (*POLICIES, *_ALIASES)


def canonical_policy(policy: str) -> str:
    """The policy_type a name stands for ("causal-act" -> "causal_act"); ValueError for unknown names."""
    if policy not in POLICY_TYPES:
        raise ValueError(f"unknown policy '{policy}'; one of {list(POLICY_TYPES)}")
    return _ALIASES.get(policy, policy)


def _resolve(target: str) -> Any:
    module_name, name = target.split(":")
    return getattr(importlib.import_module(module_name), name)


def policy_class(policy: str) -> type:
    """The class of a policy type or alias (its module is imported now). ValueError for unknown names."""
    return _resolve(POLICIES[canonical_policy(policy)].policy)


def policy_config(policy: str, preset: str, overrides: dict[str, Any] | None = None):
    """The named preset's config with ``overrides`` applied (each override is validated by the config)."""
    overrides = dict(overrides or {})
    config = _resolve(POLICIES[canonical_policy(policy)].preset)(preset)
    unknown = set(overrides) - {f.name for f in dataclasses.fields(config)}
    if unknown:
        raise ValueError(f"unknown option(s) for policy '{policy}': {sorted(unknown)}")
    return config.replace(**overrides)


def takes_graph(policy: str) -> bool:
    """Whether a policy type (or alias) takes a causal graph: its class's `takes_graph` (imports its module)."""
    return bool(getattr(policy_class(policy), "takes_graph", False))


def policy_config_class(policy: str) -> type:
    """The config dataclass of a policy type (or alias)."""
    return policy_class(policy).config_class


def make_policy(policy: str, config):
    """A new policy of type `policy` built from `config` (backbone weights loaded as the config says)."""
    return policy_class(policy)(config)
