"""Our policies in other tools' formats: ONNX (`onnx`) and LeRobot's policy folders (`lerobot_policy`).

`load_any(path)` reads any checkpoint `causal-act eval` / `search` accept: one of ours, a LeRobot
`pretrained_model/` folder of the `lerobot_policy_causal_act` plugin, or an exported `.onnx` file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

ONNX_SUFFIX = ".onnx"


def is_onnx(path: str | Path) -> bool:
    """Whether `path` names an ONNX file (by its suffix)."""
    return Path(path).suffix == ONNX_SUFFIX


def is_lerobot_policy(path: str | Path) -> bool:
    """Whether `path` is a LeRobot policy folder (its config.json has LeRobot's "type", not our "policy_type")."""
    config = Path(path) / "config.json"
    if not config.is_file():
        return False
    try:
        meta = json.loads(config.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and "type" in meta and "policy_type" not in meta


def load_any(path: str | Path) -> tuple[Any, Any, dict]:
    """(model in eval mode, config, extra) of one of our checkpoints, a LeRobot plugin folder or an ONNX file."""
    if is_onnx(path):
        from causal_act.interop.onnx import load_onnx_policy

        return load_onnx_policy(path)
    if is_lerobot_policy(path):
        from causal_act.interop.lerobot_policy import load_lerobot_policy

        return load_lerobot_policy(path)
    from causal_act.policies.checkpoint import load_checkpoint

    return load_checkpoint(path)
