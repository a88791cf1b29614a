"""Optimizer state as safetensors + JSON, so that a killed run resumes exactly (no pickles).

Randomness needs no saving: the trainer derives every step's random streams from (seed, rank, step).
trainer_state.json holds the SHA-256 of optimizer.safetensors, checked on load.
"""

from __future__ import annotations

import json
from pathlib import Path

import safetensors.torch  # called through the module, so that a wrapped save_file is seen (tests do)
import torch
from safetensors import SafetensorError

from causal_act.utils.io import atomic_path, file_sha256, write_json_atomic

OPTIMIZER_FILE = "optimizer.safetensors"
STATE_FILE = "trainer_state.json"
OPTIMIZER_SHA256 = "optimizer_sha256"


def save_training_state(directory: Path, optimizer: torch.optim.Optimizer, state: dict) -> None:
    sd = optimizer.state_dict()
    tensors, scalars = {}, {}
    for idx, entry in sd["state"].items():
        for name, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"state.{idx}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[name] = value
    with atomic_path(directory / OPTIMIZER_FILE) as tmp:
        safetensors.torch.save_file(tensors, str(tmp))
        checksum = file_sha256(tmp)
    write_json_atomic(directory / STATE_FILE, {
        **state,
        "optimizer": {"param_groups": sd["param_groups"], "scalars": scalars},
        OPTIMIZER_SHA256: checksum,
    })


def load_training_state(directory: Path, optimizer: torch.optim.Optimizer) -> dict:
    path = directory / STATE_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RuntimeError(f"cannot resume from {directory}: {path} is missing or not valid JSON: {exc}") from exc
    try:
        expected = state.pop(OPTIMIZER_SHA256, None)
        if expected is not None and file_sha256(directory / OPTIMIZER_FILE) != expected:
            raise ValueError(f"{directory / OPTIMIZER_FILE} does not match the checksum '{OPTIMIZER_SHA256}' in "
                             f"{path} (changed or damaged after saving)")
        tensors = safetensors.torch.load_file(str(directory / OPTIMIZER_FILE))
    except (OSError, ValueError, SafetensorError) as exc:
        raise RuntimeError(f"cannot resume from {directory}: {exc}") from exc
    opt = state.pop("optimizer")
    entries: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith("state."):
            _, idx, name = key.split(".", 2)
            entries.setdefault(int(idx), {})[name] = value
    for idx, extra in opt["scalars"].items():
        entries.setdefault(int(idx), {}).update(extra)
    optimizer.load_state_dict({"state": entries, "param_groups": opt["param_groups"]})
    return state
