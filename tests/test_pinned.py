"""Behaviour pinned by the code before the policy network was split from its wrapper (commit 98f7d75, issue 26).

- A few training steps of the cpu preset's ACT and Causal-ACT (and of the image-site configuration with a
  keep-probability range), at a small image, compute the losses the old code computed. They were bit-identical
  on the machine that recorded them; the tolerance (relative 1e-5) leaves room only for another CPU's float32
  kernels: on a 2-core AMD EPYC with AVX-512 (torch's AVX512 kernels) the image-site case's third KL came out
  1.1e-6 relative from the pin (3.0739021 against 3.0738988), the same on the code before and after issue 46's
  refactoring, where a code change moves a loss by far more.
- Checkpoints saved by the old code (tests/fixtures/pinned, written by `tests/pinned_policies.py --checkpoints`)
  load into today's classes with every tensor unchanged and predict the chunks the old code predicted.
"""

from __future__ import annotations

import json
from pathlib import Path

import pinned_policies as P
import pytest
import torch
from safetensors.torch import load_file

from causal_act.policies.checkpoint import load_checkpoint

FIXTURES = Path(__file__).parent / "fixtures" / "pinned"

PINNED_LOSSES = {
    "act_cpu": [
        {"l1": 1.0434744358062744, "kl": 8.12212085723877, "loss": 82.26467895507812},
        {"l1": 1.041271448135376, "kl": 6.520834445953369, "loss": 66.24961853027344},
        {"l1": 0.9826986193656921, "kl": 5.681893348693848, "loss": 57.801631927490234},
        {"l1": 1.0250458717346191, "kl": 3.0531492233276367, "loss": 31.556537628173828},
    ],
    "causal_act_cpu": [
        {"l1": 1.065704107284546, "kl": 9.270951271057129, "loss": 93.77521514892578},
        {"l1": 0.9905441999435425, "kl": 5.761788368225098, "loss": 58.60842514038086},
        {"l1": 1.0469474792480469, "kl": 5.864013195037842, "loss": 59.68708038330078},
        {"l1": 1.0194525718688965, "kl": 3.18674373626709, "loss": 32.88689041137695},
    ],
    "causal_act_image_site": [
        {"l1": 1.1069706678390503, "kl": 8.106428146362305, "loss": 82.17125701904297},
        {"l1": 1.0336010456085205, "kl": 6.015037536621094, "loss": 61.18397521972656},
        {"l1": 1.0193400382995605, "kl": 5.987662315368652, "loss": 60.895965576171875},
        {"l1": 1.0023177862167358, "kl": 3.0738987922668457, "loss": 31.741304397583008},
    ],
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("name", sorted(P.LOSS_CASES))
def test_training_steps_compute_the_pinned_losses(name):
    got = P.train_losses(name)
    assert [sorted(m) for m in got] == [sorted(m) for m in PINNED_LOSSES[name]]
    for step, (have, want) in enumerate(zip(got, PINNED_LOSSES[name])):
        for key, value in want.items():
            assert have[key] == pytest.approx(value, rel=1e-5), (name, step, key)


@pytest.mark.parametrize("name", sorted(P.CHECKPOINT_CASES))
def test_checkpoint_saved_before_the_split_loads_bit_for_bit(name):
    folder = FIXTURES / name
    model, config, extra = load_checkpoint(folder)
    policy = P.CHECKPOINT_CASES[name][0]
    assert model.policy_type == policy and extra["pinned"].startswith("commit 98f7d75")
    # Every stored tensor reaches the model unchanged (under today's name for it).
    stored = load_file(folder / "model.safetensors")
    upgrade = getattr(type(model), "upgrade_state_dict", lambda state: state)
    state = model.state_dict()
    renamed = upgrade(dict(stored))
    assert sorted(renamed) == sorted(state) and len(stored) == len(state)
    for key, tensor in renamed.items():
        assert torch.equal(state[key], tensor), key
    kwargs = {"graph": torch.ones(config.graph_shape())} if policy == "causal_act" else {}
    chunk = model.predict_chunk(P.observation(config), **kwargs)
    want = torch.tensor(json.loads((folder / "expected_chunk.json").read_text()))
    assert chunk.shape == want.shape
    torch.testing.assert_close(chunk, want, rtol=1e-6, atol=1e-6)


def test_takes_graph_is_a_property_of_the_policy_class():
    from causal_act.policies.act import ACTPolicy
    from causal_act.policies.causal_act import CausalACTPolicy
    from causal_act.policies.factory import POLICY_TYPES, policy_class, takes_graph

    assert ACTPolicy.takes_graph is False and CausalACTPolicy.takes_graph is True
    assert {p: takes_graph(p) for p in POLICY_TYPES} == {"act": False, "causal_act": True, "causal-act": True}
    assert all(takes_graph(p) == policy_class(p).takes_graph for p in POLICY_TYPES)


def test_a_state_dict_of_the_old_names_loads_through_load_state_dict():
    # The network's tensors were the policy's own before it became the `network` submodule; normalization
    # statistics stay the policy's. load_state_dict maps the old names, as load_checkpoint does.
    stored = load_file(FIXTURES / "causal_act_tiny" / "model.safetensors")
    assert "backbone.conv1.weight" in stored and "qpos_mean" in stored  # saved by the old code
    model, _, _ = load_checkpoint(FIXTURES / "causal_act_tiny")
    fresh = type(model)(model.config, load_backbone_weights=False)
    fresh.load_state_dict(stored, strict=True)
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in fresh.state_dict().items())
    assert torch.equal(fresh.network.backbone.conv1.weight, stored["backbone.conv1.weight"])
    assert torch.equal(fresh.normalizer.qpos_mean, stored["qpos_mean"])
    assert "network.backbone.conv1.weight" in fresh.state_dict() and "qpos_mean" in fresh.state_dict()
