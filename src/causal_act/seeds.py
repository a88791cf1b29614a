"""Disjoint seed ranges: no evaluation ever runs on a seed a dataset, a choice or a search has seen.

A seed fixes an episode completely (cube pose and, in randomized scenes, the distractors), so keeping the
ranges apart is what makes held-out numbers held-out. The held-out *scene* is named here too: policies are
trained in ID_SCENE and tested out of distribution in OOD_SCENE, where every evaluation is logged with a reason.
"""

from __future__ import annotations

ID_SCENE = "distractors"  # the training scene of ACT and Causal-ACT
OOD_SCENE = "clean"  # the paper's out-of-distribution test scene
# The project's development shift (the training layout without its back strip of distractors): configurations
# are chosen on it besides the training scene's dev seeds, so that clean stays a test scene.
DEV_SHIFT_SCENE = "distractors-front"
# Scenes whose every use is logged with a reason (the OOD log): the test scene and the development shift, and
# every scene of the shift suite's final split (causal_act/sim/suite.py), a test split too.
LOGGED_SCENES = (OOD_SCENE, DEV_SHIFT_SCENE)
FINAL_SUITE_PREFIX = "suite-final-"


def is_test_scene(name: str) -> bool:
    """A scene nothing may be chosen on: `clean` and the shift suite's final split."""
    return name == OOD_SCENE or name.startswith(FINAL_SUITE_PREFIX)


def is_logged_scene(name: str) -> bool:
    """A scene whose every use goes to the OOD log with a reason."""
    return name in LOGGED_SCENES or is_test_scene(name)

SEED_RANGES = {
    "data": (0, 100_000),  # demonstrations
    "dev": (100_000, 200_000),  # development: every choice of preset, layout, encoding, granularity
    "search": (200_000, 300_000),  # the graph search's rollouts
    "eval": (300_000, 400_000),  # final evaluation
}


def seed_range(purpose: str) -> tuple[int, int]:
    if purpose not in SEED_RANGES:
        raise ValueError(f"unknown seed purpose '{purpose}'; one of {sorted(SEED_RANGES)}")
    return SEED_RANGES[purpose]


def purpose_of(seed: int) -> str:
    for name, (lo, hi) in SEED_RANGES.items():
        if lo <= seed < hi:
            return name
    return "other"
