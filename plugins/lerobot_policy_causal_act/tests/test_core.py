"""The plugin's LeRobot-free core (causal_act.interop.lerobot_policy), with causal-act alone: features of any
dataset, the network's config, batches, static objects from a LeRobot dataset's frames, and the folder round trip
of a shipped model (`causal-act export --format lerobot-policy`, then `causal-act eval` on the folder).

What needs LeRobot itself (the registration, `from_pretrained`, lerobot-train / lerobot-eval) is in
test_with_lerobot.py (skipped without LeRobot) and in the bench, bench/lerobot_plugin.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from causal_act.cli.main import main
from causal_act.data import lerobot as L
from causal_act.data.hdf5 import Episode, write_episode
from causal_act.evaluation.graphs import resolve_graphs
from causal_act.interop import is_lerobot_policy
from causal_act.interop.exports import export_lerobot_policy
from causal_act.interop.lerobot_policy import (
    MODEL_PREFIX,
    Features,
    PluginError,
    PluginSettings,
    extra_from_dataset,
    features_of,
    inference_graph,
    load_lerobot_policy,
    make_network_policy,
    network_batch,
    network_config,
    settings_of,
    static_objects_from_lerobot,
)
from causal_act.policies.causal_act.graph import pack_graph
from causal_act.policies.checkpoint import CheckpointError
from causal_act.policies.keys import ACTION, OBS_IMAGE, OBS_QPOS
from causal_act.policies.loaded import load_policy

MODELS = Path(__file__).resolve().parents[3] / "models"
H, W = 60, 80


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def feats(cameras=("observation.images.top",), state=14, action=14, shape=(3, 120, 160)):
    inputs = {"observation.state": {"type": "STATE", "shape": [state]}}
    inputs.update({k: {"type": "VISUAL", "shape": list(shape)} for k in cameras})
    return inputs, {"action": {"type": "ACTION", "shape": [action]}}


def test_features_of_any_cameras_and_sizes():
    f = features_of(*feats(("observation.images.left", "observation.images.right"), state=6, action=7))
    assert f == Features("observation.state", 6, "action", 7,
                         ("observation.images.left", "observation.images.right"), (3, 120, 160))
    assert f.image_size == (120, 320)  # side by side
    inputs, outputs = feats()
    with pytest.raises(PluginError, match="observation.state"):
        features_of({k: v for k, v in inputs.items() if k != "observation.state"}, outputs)
    with pytest.raises(PluginError, match="one shape"):
        two = dict(inputs, **{"observation.images.wrist": {"type": "VISUAL", "shape": [3, 60, 80]}})
        features_of(two, outputs)
    with pytest.raises(PluginError, match="no VISUAL"):
        features_of({"observation.state": inputs["observation.state"]}, outputs)


def test_network_config_is_the_preset_with_the_datasets_features_and_the_overrides(tmp_path):
    f = features_of(*feats(("observation.images.a", "observation.images.b"), state=6, action=7))
    config = network_config(PluginSettings(graph_granularity="token", static_erasing=0.5, chunk_size=20), f)
    assert (config.image_size, config.state_dim, config.action_dim) == ((120, 320), 6, 7)
    assert (config.graph_granularity, config.static_erasing, config.chunk_size) == ("token", 0.5, 20)
    assert config.hidden_dim == 128  # the cpu preset's
    graph = np.zeros(config.graph_shape(), np.uint8)
    graph[2:4, 3:5] = 1
    np.save(tmp_path / "g.npy", graph)
    anchored = network_config(PluginSettings(graph_granularity="token", graph_file=str(tmp_path / "g.npy")), f)
    assert anchored.graph_anchor == pack_graph(graph)
    np.testing.assert_array_equal(inference_graph(PluginSettings(), anchored), graph)  # it acts under its anchor
    assert inference_graph(PluginSettings(inference_graph="full"), anchored).all()
    with pytest.raises(PluginError, match="takes no graph"):
        network_config(PluginSettings(policy="act", graph_p=0.3), f)
    with pytest.raises(PluginError, match="JSON object"):
        network_config(PluginSettings(model_overrides="[1]"), f)
    with pytest.raises(PluginError, match="do not make"):
        network_config(PluginSettings(model_overrides='{"hidden_dim": 30}'), f)
    act = network_config(PluginSettings(policy="act", static_erasing=0.8), f)
    assert type(act).__name__ == "ACTConfig" and act.static_erasing == 0.8
    assert inference_graph(PluginSettings(policy="act"), act) is None


def test_a_policy_from_dataset_stats_trains_and_predicts_on_lerobot_batches():
    f = features_of(*feats(("observation.images.a", "observation.images.b"), shape=(3, 64, 64)))
    config = network_config(PluginSettings(chunk_size=10, graph_granularity="token"), f)
    stats = {"observation.state": {"mean": np.zeros(14), "std": np.ones(14)},
             "action": {"mean": np.full(14, 0.1), "std": np.full(14, 2.0)}}
    policy = make_network_policy(config, stats, f)
    assert torch.allclose(policy.normalizer.action_mean, torch.full((14,), 0.1))
    batch = {"observation.state": torch.randn(2, 14), "observation.images.a": torch.rand(2, 3, 64, 64),
             "observation.images.b": torch.rand(2, 3, 64, 64), "action": torch.randn(2, 10, 14),
             "action_is_pad": torch.zeros(2, 10, dtype=torch.bool), "task": ["x", "y"]}
    ours = network_batch(batch, f)
    assert ours[OBS_IMAGE].shape == (2, 3, 64, 128) and set(ours) == {OBS_QPOS, OBS_IMAGE, ACTION, "action_is_pad"}
    assert torch.equal(ours[OBS_IMAGE][..., 64:], batch["observation.images.b"])
    policy.train()
    loss, info = policy.compute_loss(ours)
    loss.backward()
    assert np.isfinite(loss.item()) and "kl" in info
    policy.eval()
    chunk = policy.predict_chunk(ours, feature_mask=policy.graph_mask(inference_graph(PluginSettings(), config)))
    assert chunk.shape == (2, 10, 14)
    with pytest.raises(PluginError, match="lacks"):
        network_batch({"observation.state": batch["observation.state"]}, f)


def _synthetic_dataset(root: Path) -> Path:
    """A small LeRobot dataset (our export) whose frames show a still square and a moving block."""
    rec = root / "rec"
    rec.mkdir()
    yy, xx = np.mgrid[0:H, 0:W]
    for seed, steps in enumerate((40, 30)):
        frames = np.zeros((steps, H, W, 3), np.uint8)
        frames[..., 0], frames[..., 1], frames[..., 2] = xx, yy, 90
        frames[:, 40:46, 60:66] = (250, 20, 250)  # a static object, in every frame
        for i in range(steps):
            frames[i, 5:15, 2 * i % 50:2 * i % 50 + 10] = (240, 240, 30)  # the moving block
        qpos = np.tile(np.linspace(0, 1, steps)[:, None], (1, 14))
        attrs = {"seed": 1000 + seed, "success": True, "scene": {"name": "synthetic"},
                 "image_pipeline": {"image_size": [H, W], "render_size": None, "quality": "fast"}}
        write_episode(rec / f"episode_{seed}.hdf5", Episode(qpos, qpos * 0, qpos, {"top": frames}, attrs=attrs))
    out = root / "lerobot"
    L.export_lerobot(rec, out, progress=False)
    return out


def test_static_objects_and_metadata_come_from_the_datasets_own_frames(tmp_path):
    root = _synthetic_dataset(tmp_path)
    f = features_of(*feats(shape=(3, H, W)))
    objects = static_objects_from_lerobot(root, f, episodes=2, every=5)
    assert objects.labels.shape == (H, W) and objects.count >= 1
    assert objects.labels[42, 62] > 0 and objects.labels[25, 10] == 0  # the square, not the table
    extra = extra_from_dataset(root)
    assert extra["dataset"]["seeds"] == [1000, 1001]
    assert extra["dataset"]["image_pipeline"]["image_size"] == [H, W]
    assert extra_from_dataset(tmp_path) == {}


def test_shipped_model_round_trip_gives_the_same_actions(tmp_path):
    out = tmp_path / "pretrained_model"
    export_lerobot_policy(MODELS / "causal-act-cpu", out, graph="best")
    assert is_lerobot_policy(out) and not is_lerobot_policy(MODELS / "causal-act-cpu")
    meta = json.loads((out / "config.json").read_text())
    assert meta["type"] == "causal_act" and meta["input_features"]["observation.images.top"]["shape"] == [3, 120, 160]
    original = load_policy(MODELS / "causal-act-cpu")
    model, config, extra = load_lerobot_policy(out)
    assert config.to_dict() == original.config.to_dict()
    assert extra["dataset"]["image_pipeline"] == original.extra["dataset"]["image_pipeline"]
    own = original.model.state_dict()
    assert set(model.state_dict()) == set(own)
    import safetensors.torch
    stored = safetensors.torch.load_file(str(out / "model.safetensors"))
    assert set(stored) == {MODEL_PREFIX + k for k in own}
    graph = resolve_graphs("best", original)[0][1]
    np.testing.assert_array_equal(inference_graph(settings_of(meta), config), graph)
    torch.manual_seed(0)
    batch = {OBS_QPOS: torch.randn(3, 14) * 0.3, OBS_IMAGE: torch.randint(0, 256, (3, 3, 120, 160), dtype=torch.uint8)}
    want = original.model.predict_chunk(batch, feature_mask=original.model.graph_mask(graph))
    got = model.predict_chunk(batch, feature_mask=model.graph_mask(graph))
    assert (got - want).abs().max().item() <= 1e-5


def test_eval_and_search_read_the_folder(tmp_path, capsys):
    out = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"  # where lerobot-train saves it
    assert main(["export", "--format", "lerobot-policy", "--ckpt", str(MODELS / "causal-act-cpu"), "--graph", "best",
                 "--out", str(out)]) == 0
    # the lerobot-train output folder stands for its last checkpoint
    assert main(["eval", "--ckpt", str(tmp_path / "train"), "--scene", "distractors", "--graph", "best",
                 "--episodes", "1", "--workers", "1", "--videos", "0", "--out", str(tmp_path / "ev")]) == 0
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert summary["n"] == 1 and summary["policy_type"] == "causal_act"
    assert main(["search", "--ckpt", str(out), "--iterations", "3", "--workers", "1",
                 "--out", str(tmp_path / "search")]) == 0
    assert (tmp_path / "search" / "search_summary.json").is_file()
    (out / "config.json").write_text(json.dumps(dict(json.loads((out / "config.json").read_text()), type="act")))
    with pytest.raises(CheckpointError, match="'act' policy"):
        load_lerobot_policy(out)
