"""Rough costs of the study's stages on the 2-core CPU machine, only for --dry-run estimates and progress lines.

From docs/benchmarks.md and docs/cpu_preset.md; nothing is decided by them. The per-preset costs are views of the
preset records (`causal_act.presets`). `plan.calibrate` scales them by what the study's finished stages took on
the CPU at hand.
"""

from __future__ import annotations

from causal_act.policies.factory import CAUSAL_ACT_TYPE
from causal_act.presets import PRESETS

RECORD_SECONDS_PER_EPISODE = 10.0  # renders at 480 x 640 every step
# An ACT training step, per preset (the record's train_seconds_per_step).
TRAIN_SECONDS_PER_STEP = {name: p.train_seconds_per_step for name, p in PRESETS.items()}
# A policy's step against ACT's: Causal-ACT's 80 graph tokens double the encoder's sequence (0.83 / 0.62 s side
# by side, docs/journal/cpu_preset.md section 8; 1.46x alone on a 2-core AMD EPYC).
POLICY_STEP_FACTOR = {CAUSAL_ACT_TYPE: 1.4}
EPISODE_SECONDS = {name: p.episode_seconds for name, p in PRESETS.items()}  # one policy rollout (eval or search)
TABLES_SECONDS = 5.0
GRAPH_SECONDS = 30.0  # a fixed graph: a random draw, or the demonstrations' frames read once


def format_duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
