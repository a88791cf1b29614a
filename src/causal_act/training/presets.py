"""How long and how to train, per preset: each preset's `Schedule` is in its record (`causal_act.presets`)."""

from __future__ import annotations

from causal_act.presets import PRESETS, Schedule

__all__ = ["Schedule", "schedule_preset"]


def schedule_preset(name: str) -> Schedule:
    if name not in PRESETS:
        raise ValueError(f"unknown preset '{name}'; one of {sorted(PRESETS)}")
    return PRESETS[name].schedule
