"""Our checkpoints written in other tools' formats: an ONNX file (`export_onnx`) and a LeRobot policy folder
(`export_lerobot_policy`). Apart from `onnx.py` and `lerobot_policy.py`, which read those formats back and which the
evaluation imports, because an export loads a checkpoint and resolves its graph through the evaluation's code."""

from __future__ import annotations

import io
import json
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from causal_act.evaluation.graphs import resolve_graphs
from causal_act.interop.lerobot_policy import (
    CONFIG_FILE,
    LEROBOT_ACTION,
    LEROBOT_IMAGES,
    LEROBOT_STATE,
    MODEL_FILE,
    MODEL_PREFIX,
    PLUGIN_TYPE,
    POSTPROCESSOR_FILE,
    PREPROCESSOR_FILE,
    Features,
    LeRobotExport,
    PluginError,
    PluginSettings,
    plugin_config_json,
    processor_json,
)
from causal_act.interop.onnx import (
    METADATA_KEY,
    OPSET,
    OUTPUT,
    OnnxExport,
    QueryModule,
    _require,
    example_inputs,
    verify_onnx,
)
from causal_act.policies.causal_act.graph import pack_graph
from causal_act.policies.causal_act.graph_io import BEST_GRAPH_FILE, save_graph
from causal_act.policies.loaded import load_policy
from causal_act.utils.io import atomic_dir, atomic_path, file_sha256


def export_onnx(ckpt: str | Path, out: str | Path, graph: str | None = None,
                check_inputs: dict[str, np.ndarray] | None = None) -> OnnxExport:
    """Write `ckpt`'s policy (under `graph`: best | full | FILE.npy, required for a causal_act policy) to `out`.

    The written file is checked against torch on `check_inputs` (default: two random observations) before it is
    moved into place; the largest absolute difference is returned."""
    onnx = _require("onnx")
    start = time.perf_counter()
    loaded = load_policy(ckpt)
    policy, config = loaded.model, loaded.config
    if not isinstance(policy, nn.Module):
        raise ValueError(f"{ckpt} is an ONNX file already; export one of our checkpoints or a LeRobot plugin folder")
    if policy.takes_graph and graph is None:
        raise ValueError("a causal_act policy needs --graph best|full|FILE.npy: the graph is fixed in the ONNX file")
    if graph is not None and graph.startswith("random"):
        raise ValueError("--graph random:N gives several graphs; export one: best, full or FILE.npy")
    mask, graph_info = None, None
    if graph is not None:
        (name, g), = resolve_graphs(graph, loaded)
        mask = policy.graph_mask(g)  # (1, D, H', W')
        graph_info = {"name": name, "shape": list(np.shape(g)), "kept": int(np.asarray(g).sum()),
                      "bits": int(np.asarray(g).size)}
    module = QueryModule(policy, mask).eval()
    example = example_inputs(config, batch=2)
    args = tuple(torch.from_numpy(v) for v in example.values())
    names = list(example)
    dynamic = {name: {0: "batch"} for name in names}
    meta = {"format_version": 1, "policy_type": policy.policy_type, "config": config.to_dict(),
            "extra": loaded.extra, "graph": graph_info, "weights_sha256": file_sha256(loaded.ckpt_dir /
                                                                                      "model.safetensors"),
            "source": str(loaded.ckpt_dir), "inputs": names, "output": OUTPUT, "torch": torch.__version__}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        with torch.no_grad():
            # TorchScript tracing: the policy's checks (finite statistics, shapes) run once, on the example, and
            # leave no trace in the graph (torch.export refuses their data-dependent branches)
            buffer = io.BytesIO()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(module, args, buffer, input_names=names, output_names=[OUTPUT],
                                  dynamic_axes={**dynamic, OUTPUT: {0: "batch"}}, opset_version=OPSET, dynamo=False)
        model = onnx.load_from_string(buffer.getvalue())
        entry = model.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, json.dumps(meta, allow_nan=False)
        onnx.save_model(model, str(tmp))
        onnx.checker.check_model(str(tmp))
        diff = verify_onnx(tmp, policy, mask, check_inputs or example)
    return OnnxExport(out, diff, time.perf_counter() - start, out.stat().st_size)


def export_lerobot_policy(ckpt: str | Path, out: str | Path, graph: str | None = None) -> LeRobotExport:
    """One of our checkpoints (a run folder, checkpoint directory or models/NAME) as a LeRobot plugin folder:
    config.json, model.safetensors (our state dict under ``model.``), the processors, and the graph
    (graph_best.npy, for `causal-act eval --graph best`) when `graph` is given."""
    import safetensors.torch

    start = time.perf_counter()
    loaded = load_policy(ckpt)
    policy, config = loaded.model, loaded.config
    if not isinstance(policy, torch.nn.Module):
        raise PluginError(f"{ckpt}: only our own checkpoints are exported as LeRobot policies")
    packed = None
    if graph is not None:
        if graph.startswith("random"):
            raise PluginError("--graph random:N gives several graphs; export one: best, full or FILE.npy")
        (name, g), = resolve_graphs(graph, loaded)
        if np.shape(g) != tuple(config.graph_shape()):
            raise PluginError(f"--graph {graph}: a LeRobot policy keeps a compact graph of shape "
                              f"{config.graph_shape()}; got {np.shape(g)}")
        packed = pack_graph(g)
    h, w = config.image_size
    features = Features(LEROBOT_STATE, config.state_dim, LEROBOT_ACTION, config.action_dim,
                        (LEROBOT_IMAGES + "top",), (3, h, w))
    settings = PluginSettings(policy=policy.policy_type, preset=str(loaded.extra.get("preset") or "cpu"),
                              chunk_size=config.chunk_size, n_action_steps=config.chunk_size,
                              inference_graph=packed, network_config=json.dumps(config.to_dict()),
                              causal_act_extra=json.dumps(loaded.extra, default=str))
    state = {MODEL_PREFIX + k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    pre, post = processor_json()
    out = Path(out)
    with atomic_dir(out) as tmp:
        safetensors.torch.save_file(state, str(tmp / MODEL_FILE), metadata={"format": "pt"})
        (tmp / CONFIG_FILE).write_text(json.dumps(plugin_config_json(settings, features), indent=4) + "\n")
        (tmp / PREPROCESSOR_FILE).write_text(json.dumps(pre, indent=2) + "\n")
        (tmp / POSTPROCESSOR_FILE).write_text(json.dumps(post, indent=2) + "\n")
        if packed is not None:
            save_graph(tmp / BEST_GRAPH_FILE, g, {"granularity": config.graph_granularity, "source": str(ckpt),
                                                 "ckpt_sha256": loaded.weights_sha, "exported_as": name})
    return LeRobotExport(out, PLUGIN_TYPE, time.perf_counter() - start)
