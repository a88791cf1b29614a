"""The policies shipped in the repository's ``models/`` folder, and where commands run on them write.

``models/act-cpu`` (ACT, the frozen ``cpu`` preset) and ``models/causal-act-cpu`` (Causal-ACT, ``cpu`` preset,
with its searched graph ``graph_best.npy`` + ``graph_best.json``) are ordinary checkpoint folders (config.json
with the weights' SHA-256, model.safetensors) plus a model card (README.md), so that ``causal-act eval --ckpt
models/act-cpu --scene clean`` works from a fresh clone without training.

The rule that keeps them read-only: a checkpoint folder directly inside a folder named ``models`` is a shipped
model, content of the repository. Its default outputs (``eval``, ``sensitivity``, ``search``) go to
``outputs/models/<name>/`` beside that ``models/`` folder, laid out as in a run folder (``eval/...``,
``search_<scene>/``, ...), and never inside it; ``--graph best`` still reads the graph shipped in the model folder.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from causal_act.policies.loaded import resolve_checkpoint, run_folder

MODELS_DIR = Path("models")  # relative to the repository's root, where the commands are run
SHIPPED_OUTPUTS = Path("outputs") / "models"  # beside models/: ignored by git


@dataclass(frozen=True)
class ShippedPolicy:
    """One shipped model: its label in tables and pictures, its folder name in models/, the graph it is
    evaluated under (None for ACT) and the row of the committed study it compares with (in
    results/<study>/table1.json or extras.json; study None: the model's preset's folder)."""

    label: str
    folder: str
    graph: str | None
    study_row: str
    study: str | None = None

    def path(self, models_dir: str | Path = MODELS_DIR) -> Path:
        return Path(models_dir) / self.folder


SHIPPED_POLICIES = (
    ShippedPolicy("ACT", "act-cpu", None, "ACT"),
    # Issue 27's configuration chosen on development seeds (round 10); its study rows are in results/cpu_ft.
    ShippedPolicy("Causal-ACT", "causal-act-cpu", "best", "Causal-ACT, static objects erased (searched graph)",
                  "cpu_ft"),
)


def is_shipped_model(ckpt: str | Path) -> bool:
    """Whether ``ckpt`` (a checkpoint directory or a run folder) is a shipped model: a checkpoint folder
    directly inside a folder named ``models``."""
    return resolve_checkpoint(ckpt).resolve().parent.name == MODELS_DIR.name


def outputs_folder(ckpt: str | Path) -> Path:
    """Where a checkpoint's default outputs go: its run folder (`run_folder`), or for a shipped model
    ``outputs/models/<name>`` beside its ``models/`` folder (relative to the current folder when below it)."""
    if not is_shipped_model(ckpt):
        return run_folder(ckpt)
    model = resolve_checkpoint(ckpt).resolve()
    out = model.parent.parent / SHIPPED_OUTPUTS / model.name
    here = Path.cwd().resolve()
    return Path(os.path.relpath(out, here)) if out.is_relative_to(here) else out
