"""What a ``--resume`` must agree with: the checkpoint to continue was trained by the same command.

A run resumed with another dataset (other episodes: a held-out episode would become training data), another
policy or another policy config would silently mix two trainings; each difference is named instead. The
dataset is compared by its content (scene, episode seeds, split, image pipeline), not its path, so a moved
study still resumes.
"""

from __future__ import annotations

import json
from pathlib import Path

from causal_act.policies.factory import canonical_policy

DATASET_PATH_KEY = "path"  # where the dataset was: not part of what it is


class ResumeMismatch(ValueError):
    """The checkpoint set to resume was trained by another command (dataset, policy or config)."""


def _plain(value):
    return json.loads(json.dumps(value))


def differences(trained: dict, wanted: dict, skip: tuple[str, ...] = ()) -> list[str]:
    trained, wanted = _plain(trained), _plain(wanted)
    return [f"{key} {trained.get(key)!r} (checkpoint) vs {wanted.get(key)!r} (this command)"
            for key in sorted(set(trained) | set(wanted)) if key not in skip and trained.get(key) != wanted.get(key)]


def resume_mismatches(policy_type: str, trained_config: dict, extra: dict, policy: str, policy_config: dict,
                      dataset: dict) -> list[str]:
    """What differs between a checkpoint (its policy_type, config and extra) and what a command would train."""
    problems = []
    if policy_type != canonical_policy(policy):
        problems.append(f"policy {policy_type!r} (checkpoint) vs {canonical_policy(policy)!r} (this command)")
    else:
        config = differences(trained_config, policy_config)
        if config:
            problems.append("policy config field(s) differ: " + "; ".join(config))
    if isinstance(extra.get("dataset"), dict):  # checkpoints of every trainer version record their dataset
        data = differences(extra["dataset"], dataset, skip=(DATASET_PATH_KEY,))
        if data:
            problems.append("dataset differs: " + "; ".join(data))
    return problems


def check_resume_matches(directory: Path, policy_type: str, trained_config: dict, extra: dict, policy: str,
                         policy_config: dict, dataset: dict) -> None:
    """ResumeMismatch naming every difference, before any weight is loaded into the new model."""
    problems = resume_mismatches(policy_type, trained_config, extra, policy, policy_config, dataset)
    if problems:
        raise ResumeMismatch(f"cannot resume from {directory}: " + "; ".join(problems) + ". Resume with the "
                             "same --data, --policy and --set options, or start a new run (another --out)")
