"""Rough costs of the study's stages on the 2-core CPU machine, only for --dry-run estimates and progress lines.

From docs/benchmarks.md and docs/cpu_preset.md; nothing is decided by them except which presets the study knows.
`plan.calibrate` scales them by what the study's finished stages took on the CPU at hand.
"""

from __future__ import annotations

RECORD_SECONDS_PER_EPISODE = 10.0  # renders at 480 x 640 every step
# cpu: one-thread trainings side by side, ACT 0.62 s and Causal-ACT 0.83 s a step
# (docs/journal/cpu_preset.md section 8).
TRAIN_SECONDS_PER_STEP = {"cpu": 0.6, "cpu-6k": 0.4, "cpu-3k": 1.14, "paper": 9.6}
# A policy's step against ACT's: Causal-ACT's 80 graph tokens double the encoder's sequence (0.83 / 0.62 s side
# by side, docs/journal/cpu_preset.md section 8; 1.46x alone on a 2-core AMD EPYC).
POLICY_STEP_FACTOR = {"causal_act": 1.4}
EPISODE_SECONDS = {"cpu": 1.3, "cpu-6k": 1.0, "cpu-3k": 1.0, "paper": 3.0}  # one policy rollout (eval or search)
TABLES_SECONDS = 5.0


def format_duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
