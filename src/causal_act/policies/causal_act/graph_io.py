"""Graph files: a binary graph as <name>.npy (uint8) + a <name>.json sidecar, and the name the search's g* gets.

The search writes graphs (`save_graph`), evaluation and the study read them (`load_graph`, `as_graph_array`);
this module is the one place that knows the format, next to the policy that applies the graphs. A graph's
shape and granularity are described in `graph.py`; checking it against a policy and expanding it is the
policy's job (`ACTPolicy.graph_mask` / `CausalACTPolicy.graph_mask`).

Sidecar: {"shape": [...], "kept_fraction": float, "meta": {...}}. Recommended meta keys: "granularity" and
"feature_shape" (so that a reader can expand the graph), "source" (e.g. the search trace), "checkpoint".
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from causal_act.policies.causal_act.graph import check_binary
from causal_act.utils.io import atomic_path, json_default

BEST_GRAPH_FILE = "graph_best.npy"  # the searched g*, in the run folder (where `eval --graph best` looks)
SIDECAR_SUFFIX = ".json"
SIDE_SHAPE = "shape"
SIDE_KEPT_FRACTION = "kept_fraction"
SIDE_META = "meta"


def save_graph(path: str | Path, graph: Any, meta: dict[str, Any] | None = None) -> Path:
    """Write a binary graph to `path` (.npy, uint8) and `meta` + its shape to the .json sidecar beside it.

    Both files are written atomically; see the module docstring for the recommended meta keys."""
    path = Path(path)
    if path.suffix != ".npy":
        raise ValueError(f"save_graph: the graph file must end in .npy; got {path}")
    g = graph.detach().cpu().numpy() if hasattr(graph, "detach") else np.asarray(graph)
    check_binary(g, "save_graph: graph")
    g = g.astype(np.uint8)
    side = {SIDE_SHAPE: list(g.shape), SIDE_KEPT_FRACTION: float(g.mean()) if g.size else 0.0,
            SIDE_META: meta or {}}
    try:
        text = json.dumps(side, indent=2, allow_nan=False, default=json_default)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"save_graph: meta is not JSON-serialisable: {exc}") from exc
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:  # a file object: np.save would append .npy to a path
            np.save(f, g, allow_pickle=False)
    with atomic_path(path.with_suffix(SIDECAR_SUFFIX)) as tmp:
        tmp.write_text(text + "\n")
    return path


def load_graph(path: str | Path, expected_shape: Sequence[int] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Read a graph written by `save_graph`: (uint8 array, meta). The sidecar is optional (meta = {} without).

    expected_shape: if given, a graph of another shape is a ValueError naming both shapes."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"graph file not found: {path}")
    try:
        g = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise ValueError(f"graph file {path} is not a .npy array: {exc}") from None
    if not isinstance(g, np.ndarray):  # np.load opens a .npz archive (whatever its name) as a mapping of arrays
        names = list(g.files)
        g.close()
        raise ValueError(f"graph file {path} is an .npz archive (of the array(s) {names}), not a .npy array: save "
                         "one array with numpy.save (e.g. numpy.save('g.npy', archive['graph']))")
    if g.dtype.kind not in "biuf":
        raise ValueError(f"graph file {path} holds {g.dtype} values; a graph is an array of 0/1 numbers")
    check_binary(g, f"graph file {path}")
    meta: dict[str, Any] = {}
    side_path = path.with_suffix(SIDECAR_SUFFIX)
    if side_path.is_file():
        try:
            side = json.loads(side_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"graph sidecar {side_path} is not valid JSON: {exc}") from None
        if tuple(side.get(SIDE_SHAPE, g.shape)) != g.shape:
            raise ValueError(f"graph file {path} holds shape {g.shape} but its sidecar {side_path} says "
                             f"{tuple(side[SIDE_SHAPE])}")
        meta = side.get(SIDE_META, {})
    if expected_shape is not None and g.shape != tuple(int(v) for v in expected_shape):
        granularity = f" ({meta['granularity']} granularity)" if "granularity" in meta else ""
        raise ValueError(f"graph file {path} has shape {g.shape}{granularity}; expected {tuple(expected_shape)}")
    return g.astype(np.uint8), meta


def as_graph_array(graph: Any) -> np.ndarray | None:
    """None, an array, a torch tensor or a path to a .npy graph file (read by `load_graph`) -> float32 array."""
    if graph is None:
        return None
    if isinstance(graph, (str, Path)):
        graph, _ = load_graph(graph)
    if hasattr(graph, "detach"):  # a torch tensor
        graph = graph.detach().cpu().numpy()
    return np.asarray(graph, dtype=np.float32)


def describe_graph(graph: np.ndarray | None, name: str | None = None) -> dict[str, Any] | None:
    """What results record about a graph: name, shape, kept fraction and a short hash of its values."""
    if graph is None:
        return None
    return {
        "name": name or "array",
        "shape": list(graph.shape),
        "kept_fraction": round(float(graph.mean()), 6),
        "sha256": hashlib.sha256(np.ascontiguousarray(graph).tobytes()).hexdigest()[:16],
    }


