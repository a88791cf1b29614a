"""`causal-act export --format onnx` and `causal-act eval --ckpt X.onnx`: the shipped models as ONNX files.

Needs onnx and onnxruntime (the `[onnx]` extra, in `[test]`); skipped without them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx", reason="the [onnx] extra (onnx, onnxruntime) is not installed")
pytest.importorskip("onnxruntime", reason="the [onnx] extra (onnx, onnxruntime) is not installed")

from causal_act.cli.main import main  # noqa: E402
from causal_act.evaluation.episode import make_env  # noqa: E402
from causal_act.evaluation.graphs import resolve_graphs  # noqa: E402
from causal_act.interop.onnx import (  # noqa: E402
    IMAGE_INPUT,
    STATE_INPUT,
    OnnxPolicy,
    read_onnx_metadata,
    session,
    torch_chunk,
)
from causal_act.policies.loaded import load_policy  # noqa: E402
from causal_act.sim import constants as C  # noqa: E402
from causal_act.sim.scene import load_scene  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
MODELS = Path(__file__).resolve().parents[1] / "models"


def recorded_frames(loaded, n: int = 3) -> dict[str, np.ndarray]:
    """Observations the policy meets: the first frame (and state) of n seeds in the training scene, rendered
    by the checkpoint's own image pipeline."""
    env = make_env(load_scene("distractors"), loaded.image_pipeline())
    states, images = [], []
    try:
        for seed in range(300_000, 300_000 + n):
            obs, _ = env.reset(seed=seed)
            states.append(obs["qpos"].astype(np.float32))
            images.append(env.render_camera(C.TOP_CAMERA).transpose(2, 0, 1))
    finally:
        env.close()
    return {STATE_INPUT: np.stack(states), IMAGE_INPUT: np.ascontiguousarray(np.stack(images))}


@pytest.mark.parametrize("name, graph", [("causal-act-cpu", "best"), ("act-cpu", None)])
def test_onnx_export_matches_torch_on_rendered_frames(name, graph, tmp_path, capsys):
    out = tmp_path / f"{name}.onnx"
    argv = ["export", "--format", "onnx", "--ckpt", str(MODELS / name), "--out", str(out)]
    assert main(argv + (["--graph", graph] if graph else [])) == 0
    assert "onnxruntime vs torch" in capsys.readouterr().out
    meta = read_onnx_metadata(out)
    loaded = load_policy(MODELS / name)
    assert meta["policy_type"] == loaded.model.policy_type and meta["config"] == loaded.config.to_dict()
    assert meta["extra"]["dataset"]["image_pipeline"] == loaded.extra["dataset"]["image_pipeline"]
    mask = None
    if graph:
        assert meta["graph"]["name"] == "best"
        mask = loaded.model.graph_mask(resolve_graphs(graph, loaded)[0][1])
    inputs = recorded_frames(loaded)
    got = session(out, threads=1).run(["action_chunk"], inputs)[0]
    want = torch_chunk(loaded.model, mask, inputs)
    assert got.shape == (3, loaded.config.chunk_size, loaded.config.action_dim)
    assert np.abs(got - want).max() < 1e-4
    # the batch size is free: one observation gives the first row's chunk
    one = session(out, threads=1).run(["action_chunk"], {k: v[:1] for k, v in inputs.items()})[0]
    assert np.abs(one[0] - want[0]).max() < 1e-4


def test_onnx_export_needs_one_fixed_graph_for_causal_act(tmp_path, capsys):
    base = ["export", "--format", "onnx", "--ckpt", str(MODELS / "causal-act-cpu"), "--out", str(tmp_path / "m.onnx")]
    assert main(base) == 2
    assert "needs --graph" in capsys.readouterr().err
    assert main(base + ["--graph", "random:3"]) == 2
    assert "export one" in capsys.readouterr().err
    assert main(["export", "--format", "onnx", "--data", str(tmp_path), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "give --ckpt" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()
    act = tmp_path / "act.onnx"
    assert main(["export", "--format", "onnx", "--ckpt", str(MODELS / "act-cpu"), "--out", str(act)]) == 0
    assert main(["export", "--format", "onnx", "--ckpt", str(act), "--out", str(tmp_path / "again.onnx")]) == 2
    assert "ONNX file already" in capsys.readouterr().err


def test_eval_runs_the_onnx_file_and_refuses_a_graph(tmp_path, capsys):
    out = tmp_path / "causal_act.onnx"
    assert main(["export", "--format", "onnx", "--ckpt", str(MODELS / "causal-act-cpu"), "--graph", "best",
                 "--out", str(out)]) == 0
    policy = OnnxPolicy(out, threads=1)
    assert policy.config.chunk_size == 50 and not policy.takes_graph
    argv = ["eval", "--ckpt", str(out), "--scene", "distractors", "--episodes", "2", "--workers", "1",
            "--videos", "0"]
    assert main(argv + ["--out", str(tmp_path / "ev")]) == 0
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert summary["n"] == 2 and summary["policy_type"] == "onnx:causal_act"
    # the same seeds with the checkpoint in torch: the same episodes (the chunks agree to 1e-4)
    assert main(["eval", "--ckpt", str(MODELS / "causal-act-cpu"), "--graph", "best", "--scene", "distractors",
                 "--episodes", "2", "--workers", "1", "--videos", "0", "--out", str(tmp_path / "ev_torch")]) == 0
    torch_summary = json.loads((tmp_path / "ev_torch" / "summary.json").read_text())
    assert summary["transferred"] == torch_summary["transferred"]
    assert main(argv + ["--graph", "full", "--out", str(tmp_path / "ev2")]) == 2
    assert "onnx:causal_act" in capsys.readouterr().err  # its graph is fixed in the file
