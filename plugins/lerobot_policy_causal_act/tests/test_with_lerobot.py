"""The plugin inside LeRobot itself: registration by LeRobot's plugin discovery, the factory finding the policy and
its processors, `from_pretrained` of an exported shipped model (strict: every tensor named), the same actions
as causal-act's, a fresh policy from a dataset's features and statistics that trains and saves a folder
causal-act reads, and the env in LeRobot's format.

Skipped where LeRobot is not installed (CI installs causal-act alone: LeRobot 0.4.4 pins torch < 2.11 and brings
gigabytes). bench/lerobot_plugin.py builds a venv with lerobot==0.4.4 and this plugin, runs these tests there,
and then lerobot-train / lerobot-eval themselves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot", reason="LeRobot is not installed (these checks run in bench/lerobot_plugin.py's venv)")

from lerobot.configs.policies import PreTrainedConfig  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402
from lerobot.envs.factory import make_env  # noqa: E402
from lerobot.envs.utils import preprocess_observation  # noqa: E402
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors  # noqa: E402
from lerobot.utils.import_utils import register_third_party_plugins  # noqa: E402

from causal_act.evaluation.graphs import resolve_graphs  # noqa: E402
from causal_act.interop.exports import export_lerobot_policy  # noqa: E402
from causal_act.interop.lerobot_policy import load_lerobot_policy  # noqa: E402
from causal_act.policies.keys import OBS_IMAGE, OBS_QPOS  # noqa: E402
from causal_act.policies.loaded import load_policy  # noqa: E402

MODELS = Path(__file__).resolve().parents[3] / "models"


@pytest.fixture(scope="module", autouse=True)
def plugin():
    torch.set_num_threads(1)
    register_third_party_plugins()  # what lerobot-train / lerobot-eval do first
    assert "causal_act" in PreTrainedConfig.get_known_choices(), "pip install -e plugins/lerobot_policy_causal_act"


def test_registered_by_lerobots_discovery():
    from lerobot_policy_causal_act.configuration_causal_act import CausalACTConfig
    from lerobot_policy_causal_act.env_causal_act import CausalActEnv
    from lerobot_policy_causal_act.modeling_causal_act import CausalACTPolicy

    assert PreTrainedConfig.get_choice_class("causal_act") is CausalACTConfig
    assert get_policy_class("causal_act") is CausalACTPolicy
    assert EnvConfig.get_choice_class("causal_act") is CausalActEnv


@pytest.mark.parametrize("name, graph", [("causal-act-cpu", "best"), ("act-cpu", None)])
def test_exported_shipped_model_loads_strictly_and_acts_as_causal_act(name, graph, tmp_path):
    out = export_lerobot_policy(MODELS / name, tmp_path / "pretrained_model", graph=graph).path
    cfg = PreTrainedConfig.from_pretrained(out)
    policy = get_policy_class(cfg.type).from_pretrained(out, config=cfg, strict=True)  # every tensor named
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(out))  # our hand-written processor files load
    original = load_policy(MODELS / name)
    mask = None if graph is None else original.model.graph_mask(resolve_graphs(graph, original)[0][1])
    assert cfg.policy == original.model.policy_type
    torch.manual_seed(0)
    state, image = torch.randn(14) * 0.3, torch.randint(0, 256, (3, 120, 160), dtype=torch.uint8)
    want = original.model.predict_chunk({OBS_QPOS: state[None], OBS_IMAGE: image[None]}, feature_mask=mask)[0]
    obs = pre({"observation.state": state, "observation.images.top": image.float() / 255})  # as lerobot-eval gives
    policy.reset()
    actions = torch.stack([post(policy.select_action(obs))[0] for _ in range(cfg.action_steps)])  # one chunk
    assert (actions - want).abs().max().item() <= 1e-5


def test_fresh_policy_from_dataset_features_trains_and_saves_what_causal_act_reads(tmp_path):
    from lerobot_policy_causal_act.configuration_causal_act import CausalACTConfig
    from lerobot_policy_causal_act.modeling_causal_act import CausalACTPolicy

    cfg = CausalACTConfig(device="cpu", chunk_size=10, graph_granularity="token")
    cfg.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (6,)),
                          "observation.images.left": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
                          "observation.images.right": PolicyFeature(FeatureType.VISUAL, (3, 64, 64))}
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    stats = {"observation.state": {"mean": torch.zeros(6), "std": torch.ones(6)},
             "action": {"mean": torch.zeros(7), "std": torch.ones(7)}}
    policy = CausalACTPolicy(cfg, dataset_stats=stats)
    assert cfg.action_delta_indices == list(range(10))
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    batch = {"observation.state": torch.randn(4, 6), "observation.images.left": torch.rand(4, 3, 64, 64),
             "observation.images.right": torch.rand(4, 3, 64, 64), "action": torch.randn(4, 10, 7),
             "action_is_pad": torch.zeros(4, 10, dtype=torch.bool)}
    policy.train()
    losses = []
    for _ in range(3):
        loss, info = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all() and "kl" in info
    policy.save_pretrained(tmp_path / "pm")
    model, config, _ = load_lerobot_policy(tmp_path / "pm")
    assert config.image_size == (64, 128) and config.state_dim == 6 and config.action_dim == 7
    policy.eval()
    obs = {k: v[:2] for k, v in batch.items() if k.startswith("observation")}
    ours = model.predict_chunk({OBS_QPOS: obs["observation.state"],
                                OBS_IMAGE: torch.cat([obs["observation.images.left"],
                                                      obs["observation.images.right"]], -1)},
                               feature_mask=model.graph_mask(np.ones(config.graph_shape())))
    assert (policy.predict_action_chunk(obs) - ours).abs().max().item() <= 1e-5


def test_the_plugin_erases_its_training_images_as_our_trainer_does():
    from lerobot_policy_causal_act.configuration_causal_act import CausalACTConfig
    from lerobot_policy_causal_act.modeling_causal_act import CausalACTPolicy

    from causal_act.interop.lerobot_policy import network_batch

    def make(**settings):
        cfg = CausalACTConfig(device="cpu", chunk_size=10, graph_granularity="token", **settings)
        cfg.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (14,)),
                              "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))}
        cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
        stats = {k: {"mean": torch.zeros(14), "std": torch.ones(14)} for k in ("observation.state", "action")}
        return CausalACTPolicy(cfg, dataset_stats=stats).train()

    batch = {"observation.state": torch.randn(2, 14), "observation.images.top": torch.rand(2, 3, 32, 32),
             "action": torch.randn(2, 10, 14), "action_is_pad": torch.zeros(2, 10, dtype=torch.bool)}
    policy = make(image_erasing=4)
    ours = network_batch(batch, policy.features)
    losses = []
    for loss_of in (policy.forward, lambda b: policy.model.compute_loss(policy.erasing(ours, policy.model)),
                    lambda b: policy.model.compute_loss(ours)):
        torch.manual_seed(0)
        losses.append(loss_of(batch)[1])
    assert losses[0] == losses[1] != losses[2]  # erased first, the graph drawn before the erasing's draws
    with pytest.raises(ValueError, match="static objects"):  # no dataset to find them in
        make(static_erasing=0.5).forward(batch)


def test_env_gives_lerobots_observations_and_the_policy_reads_them(tmp_path):
    from lerobot_policy_causal_act.env_causal_act import CausalActEnv

    env_cfg = CausalActEnv(scene="clean")
    envs = make_env(env_cfg, n_envs=1)
    env = envs["causal_act"][0]
    obs, _ = env.reset(seed=[300_000])
    batch = preprocess_observation(obs)
    assert batch["observation.images.top"].shape == (1, 3, 120, 160)
    assert batch["observation.state"].shape == (1, 14)
    out = export_lerobot_policy(MODELS / "causal-act-cpu", tmp_path / "pm", graph="best").path
    cfg = PreTrainedConfig.from_pretrained(out)
    cfg.pretrained_path = out
    policy = make_policy(cfg, env_cfg=env_cfg)  # as lerobot-eval makes it
    action = policy.select_action(batch)
    assert action.shape == (1, 14)
    _, _, terminated, truncated, info = env.step(action.numpy())
    assert not terminated[0] and not truncated[0]
    assert json.loads(cfg.causal_act_extra)["dataset"]["image_pipeline"]["image_size"] == [120, 160]
    env.close()
