"""How long and how to train, per preset: each preset's `Schedule` is in its record (`causal_act.presets`)."""

from __future__ import annotations

from causal_act.presets import Schedule, get_preset

__all__ = ["Schedule", "schedule_preset"]


def schedule_preset(name: str) -> Schedule:
    return get_preset(name).schedule
