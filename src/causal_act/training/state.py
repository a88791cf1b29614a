"""Optimizer and RNG state as safetensors + JSON, so that a killed run resumes exactly (no pickles)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from causal_act.utils.io import atomic_path, write_json_atomic

OPTIMIZER_FILE = "optimizer.safetensors"
STATE_FILE = "trainer_state.json"


def save_training_state(directory: Path, optimizer: torch.optim.Optimizer, rng: np.random.Generator,
                        state: dict) -> None:
    from safetensors.torch import save_file

    sd = optimizer.state_dict()
    tensors, scalars = {}, {}
    for idx, entry in sd["state"].items():
        for name, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"state.{idx}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[name] = value
    tensors["rng.torch"] = torch.get_rng_state()
    with atomic_path(directory / OPTIMIZER_FILE) as tmp:
        save_file(tensors, str(tmp))
    write_json_atomic(directory / STATE_FILE, {
        **state,
        "optimizer": {"param_groups": sd["param_groups"], "scalars": scalars},
        "rng_numpy": rng.bit_generator.state,
    })


def load_training_state(directory: Path, optimizer: torch.optim.Optimizer, rng: np.random.Generator) -> dict:
    from safetensors.torch import load_file

    path = directory / STATE_FILE
    try:
        state = json.loads(path.read_text())
        tensors = load_file(str(directory / OPTIMIZER_FILE))
    except (OSError, ValueError) as exc:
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
    torch.set_rng_state(tensors["rng.torch"])
    rng.bit_generator.state = state.pop("rng_numpy")
    return state
