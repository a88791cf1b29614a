"""Tests of the ACT policy model (pure torch, CPU, fast)."""

from __future__ import annotations

import json
import logging
import os
import time

import pytest
import torch
import torchvision

from causal_act.data.erasing import ImageErasing, erase_rectangles
from causal_act.policies.act import ACTConfig, ACTPolicy, act_preset
from causal_act.policies.act.backbone import TORCHVISION_RESNET18_FILE, ResNetBackbone, _group_norm
from causal_act.policies.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    WEIGHTS_SHA256,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from causal_act.policies.keys import ACTION, ACTION_IS_PAD, OBS_CUBE_POSE, OBS_IMAGE, OBS_QPOS
from causal_act.training.optim import make_optimizer, optim_param_groups

# 2 cores. Override with CAUSAL_ACT_TEST_THREADS=1 when other jobs load the machine: oversubscribed OpenMP
# threads make every op wait for a descheduled thread (measured: 35x slower).
torch.set_num_threads(int(os.environ.get("CAUSAL_ACT_TEST_THREADS", "2")))


def tiny_config(**changes) -> ACTConfig:
    """A small but structurally complete ACT (2 decoder layers so the decoder-bug switch matters)."""
    base = dict(
        image_size=(64, 64),
        backbone_weights=None,
        backbone_init="scratch",
        norm="group_norm",
        hidden_dim=64,
        n_heads=4,
        dim_feedforward=128,
        n_encoder_layers=2,
        n_vae_encoder_layers=2,
        n_decoder_layers=2,
        chunk_size=10,
    )
    base.update(changes)
    return ACTConfig(**base)


def random_stats(config: ACTConfig, seed: int = 123) -> dict:
    g = torch.Generator().manual_seed(seed)
    stats = {
        OBS_QPOS: {"mean": torch.randn(config.state_dim, generator=g),
                   "std": torch.rand(config.state_dim, generator=g) + 0.5},
        ACTION: {"mean": torch.randn(config.action_dim, generator=g),
                 "std": torch.rand(config.action_dim, generator=g) + 0.5},
    }
    if config.input_mode == "oracle":
        stats[OBS_CUBE_POSE] = {"mean": torch.zeros(7), "std": torch.full((7,), 0.05)}
    return stats


def make_model(config: ACTConfig, seed: int = 0, **kwargs) -> ACTPolicy:
    torch.manual_seed(seed)
    model = ACTPolicy(config, **kwargs)
    model.set_normalization(random_stats(model.config))
    return model


def make_batch(config: ACTConfig, batch_size: int = 2, seed: int = 1, n_pad: int = 3) -> dict:
    g = torch.Generator().manual_seed(seed)
    h, w = config.image_size
    is_pad = torch.zeros(batch_size, config.chunk_size, dtype=torch.bool)
    if n_pad:
        is_pad[:, -n_pad:] = True
    batch = {
        OBS_QPOS: torch.randn(batch_size, config.state_dim, generator=g),
        ACTION: torch.randn(batch_size, config.chunk_size, config.action_dim, generator=g),
        ACTION_IS_PAD: is_pad,
    }
    if config.input_mode == "image":
        batch[OBS_IMAGE] = torch.randint(0, 256, (batch_size, 3, h, w), generator=g, dtype=torch.uint8)
    if config.input_mode == "oracle":
        batch[OBS_CUBE_POSE] = torch.randn(batch_size, 7, generator=g) * 0.05
    return batch


# --------------------------------------------------------------------------------------------------------------
# Shapes and presets.
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset, features, chunk_size", [("cpu", (128, 8, 10), 50), ("cpu-3k", (256, 8, 10), 100)])
def test_cpu_preset_shapes(preset, features, chunk_size):
    config = act_preset(preset)
    model = make_model(config)
    print(f"{preset} preset parameters: {model.num_parameters():,}")
    assert model.feature_shape() == features  # layer3: stride 16 on 120 x 160
    batch = make_batch(config, batch_size=2)
    actions, (mu, logvar) = model(batch)
    assert actions.shape == (2, chunk_size, 14)
    assert mu.shape == logvar.shape == (2, 32)
    loss, info = model.compute_loss(batch)
    assert set(info) == {"l1", "kl", "loss"} and torch.isfinite(loss)
    model.eval()
    chunk = model.predict_chunk(batch)
    assert chunk.shape == (2, chunk_size, 14) and chunk.dtype == torch.float32
    # predict_chunk = un-normalised forward without actions (z = 0).
    obs = {k: v for k, v in batch.items() if k not in (ACTION, ACTION_IS_PAD)}
    with torch.no_grad():
        norm_pred, (mu0, _) = model(obs)
    assert mu0 is None
    torch.testing.assert_close(chunk, norm_pred * model.normalizer.action_std + model.normalizer.action_mean)


def test_paper_preset_parameter_count_and_one_step():
    # The paper's architecture: frozen BatchNorm (as with ImageNet weights; none are loaded here).
    config = act_preset("paper").replace(backbone_init="imagenet")
    model = make_model(config, load_backbone_weights=False)
    n = model.num_parameters()
    print(f"paper preset parameters: {n:,}")
    assert 82_000_000 <= n <= 86_000_000
    assert model.feature_shape() == (512, 15, 20)
    assert config.hidden_dim == 512 and config.n_decoder_layers == 7 and config.dim_feedforward == 3200
    batch = make_batch(model.config, batch_size=1, n_pad=10)
    t0 = time.perf_counter()
    loss, info = model.compute_loss(batch)
    loss.backward()
    print(f"paper preset forward+backward at batch 1: {time.perf_counter() - t0:.2f} s, {info}")
    assert torch.isfinite(loss)
    assert model.network.input_proj.weight.grad is not None
    # The known ACT bug: decoder layers 1..6 exist but get no gradient.
    assert all(p.grad is None for p in model.network.decoder.layers[1].parameters())


def test_presets_and_unknown_preset():
    assert act_preset("paper").lr == 1e-5 and act_preset("paper").chunk_size == 100
    assert act_preset("cpu").image_size == act_preset("cpu-3k").image_size == (120, 160)
    with pytest.raises(ValueError, match="paper.*cpu|cpu.*paper"):
        act_preset("huge")


# --------------------------------------------------------------------------------------------------------------
# Loss.
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("loss_name", ["l1", "mse"])
def test_padding_is_masked_out_of_the_loss(loss_name):
    config = tiny_config(loss=loss_name)
    model = make_model(config).eval()  # eval: no dropout, z = posterior mean (deterministic)
    batch = make_batch(config, n_pad=4)
    loss, info = model.compute_loss(batch)
    assert set(info) == {loss_name, "kl", "loss"}
    assert info["loss"] == pytest.approx(info[loss_name] + config.kl_weight * info["kl"], rel=1e-5)

    changed_pad = dict(batch)
    changed_pad[ACTION] = batch[ACTION].clone()
    changed_pad[ACTION][:, -4:] += 100.0
    loss_pad, _ = model.compute_loss(changed_pad)
    torch.testing.assert_close(loss_pad, loss, rtol=0, atol=1e-6)

    changed_valid = dict(batch)
    changed_valid[ACTION] = batch[ACTION].clone()
    changed_valid[ACTION][0, 0, 0] += 1.0
    loss_valid, _ = model.compute_loss(changed_valid)
    assert abs(loss_valid.item() - loss.item()) > 1e-4


def test_loss_is_mean_over_valid_entries_and_kl_is_ace_style():
    config = tiny_config(kl_weight=0.0)
    model = make_model(config).eval()
    batch = make_batch(config, n_pad=4)
    pred, (mu, logvar) = model(batch)
    target = (batch[ACTION] - model.normalizer.action_mean) / model.normalizer.action_std
    valid = ~batch[ACTION_IS_PAD]
    expected = (pred - target).abs()[valid].mean()
    loss, info = model.compute_loss(batch)
    torch.testing.assert_close(loss, expected)
    kl = (-0.5 * (1 + logvar - mu**2 - logvar.exp())).sum(-1).mean()
    assert info["kl"] == pytest.approx(kl.item(), rel=1e-5)


def test_without_vae_there_is_no_kl():
    config = tiny_config(use_vae=False)
    model = make_model(config)
    loss, info = model.compute_loss(make_batch(config))
    assert info["kl"] == 0.0 and info["loss"] == pytest.approx(info["l1"])
    assert not any(name.startswith("vae_") for name, _ in model.network.named_parameters())


# --------------------------------------------------------------------------------------------------------------
# Input modes.
# --------------------------------------------------------------------------------------------------------------
def test_blind_variant_runs_without_image():
    config = tiny_config(input_mode="blind")
    model = make_model(config)
    batch = make_batch(config)
    assert OBS_IMAGE not in batch
    loss, _ = model.compute_loss(batch)
    loss.backward()
    assert not hasattr(model, "backbone")
    assert model.predict_chunk(batch).shape == (2, 10, 14)
    with pytest.raises(ValueError, match="no image features"):
        model.feature_shape()


def test_oracle_variant_runs_and_uses_cube_pose():
    config = tiny_config(input_mode="oracle")
    model = make_model(config).eval()
    batch = make_batch(config)
    loss, _ = model.compute_loss(batch)
    assert torch.isfinite(loss)
    a = model.predict_chunk(batch)
    moved = dict(batch, **{OBS_CUBE_POSE: batch[OBS_CUBE_POSE] + 0.05})
    b = model.predict_chunk(moved)
    assert a.shape == (2, 10, 14) and not torch.allclose(a, b)
    with pytest.raises(KeyError, match="cube_pose"):
        model.predict_chunk({k: v for k, v in batch.items() if k != OBS_CUBE_POSE})


# --------------------------------------------------------------------------------------------------------------
# Feature mask hook.
# --------------------------------------------------------------------------------------------------------------
def test_zero_feature_mask_makes_image_irrelevant():
    config = tiny_config()
    model = make_model(config).eval()
    batch = make_batch(config)
    other = dict(batch, **{OBS_IMAGE: torch.randint(0, 256, batch[OBS_IMAGE].shape, dtype=torch.uint8)})
    zeros = torch.zeros(model.feature_shape())  # (D, H', W'), broadcast over the batch
    torch.testing.assert_close(model.predict_chunk(batch, zeros), model.predict_chunk(other, zeros))
    assert not torch.allclose(model.predict_chunk(batch), model.predict_chunk(other))
    with pytest.raises(ValueError, match="does not broadcast"):
        model.predict_chunk(batch, torch.ones(3, 3, 3))


def test_masked_feature_entries_get_zero_gradient():
    config = tiny_config()
    model = make_model(config)
    batch = make_batch(config)
    captured = {}

    def keep(module, inputs, output):
        output.retain_grad()
        captured["features"] = output

    handle = model.network.input_proj.register_forward_hook(keep)
    d, h, w = model.feature_shape()
    mask = (torch.rand(2, d, h, w, generator=torch.Generator().manual_seed(5)) < 0.5).float()  # (B, D, H', W')
    loss, _ = model.compute_loss(batch, feature_mask=mask)
    loss.backward()
    handle.remove()
    grad = captured["features"].grad
    assert grad.shape == (2, d, h, w)
    assert torch.all(grad[mask == 0] == 0)
    assert grad[mask == 1].abs().sum() > 0


# --------------------------------------------------------------------------------------------------------------
# Checkpoints.
# --------------------------------------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path):
    config = tiny_config()
    model = make_model(config).eval()
    batch = make_batch(config)
    extra = {"step": 7, "dataset": "train_6_distractors", "stats_mean": torch.arange(3.0)}
    save_checkpoint(tmp_path / "ckpt", model, model.config, extra)
    assert (tmp_path / "ckpt" / MODEL_FILE).is_file()
    meta = json.loads((tmp_path / "ckpt" / CONFIG_FILE).read_text())
    assert meta["backbone_init"] == "scratch" and meta["policy_type"] == "act"
    assert meta["normalization"][OBS_QPOS]["mean"] == pytest.approx(model.normalizer.qpos_mean.tolist())
    assert not [p for p in (tmp_path / "ckpt").iterdir() if p.name.endswith(".tmp")]

    loaded, loaded_config, loaded_extra = load_checkpoint(tmp_path / "ckpt")
    assert loaded_config == model.config
    assert loaded_extra == {"step": 7, "dataset": "train_6_distractors", "stats_mean": [0.0, 1.0, 2.0]}
    assert not loaded.training
    assert torch.equal(model.predict_chunk(batch), loaded.predict_chunk(batch))
    torch.testing.assert_close(loaded.normalizer.action_std, model.normalizer.action_std)


def test_a_checkpoint_of_the_former_metadata_name_still_loads(tmp_path):
    """config.json's image normalization was once named "image_pipeline" (now the data's, in extra)."""
    config = tiny_config()
    model = make_model(config).eval()
    ckpt = save_checkpoint(tmp_path / "ckpt", model, model.config, {})
    meta = json.loads((ckpt / CONFIG_FILE).read_text())
    assert "image_pipeline" not in meta and meta["image_normalization"]["std"] == [0.229, 0.224, 0.225]
    meta["image_pipeline"] = meta.pop("image_normalization")
    del meta["config_sha256"]  # the former name predates the config checksum
    (ckpt / CONFIG_FILE).write_text(json.dumps(meta))
    loaded, _, _ = load_checkpoint(ckpt)
    batch = make_batch(config)
    assert torch.equal(model.predict_chunk(batch), loaded.predict_chunk(batch))


def test_corrupt_or_mismatched_checkpoint_gives_clear_error(tmp_path):
    config = tiny_config()
    model = make_model(config)
    ckpt = save_checkpoint(tmp_path / "ckpt", model, model.config, {})

    # Corrupt tensor file.
    (ckpt / MODEL_FILE).write_bytes(b"this is not a safetensors file")
    with pytest.raises(CheckpointError, match=MODEL_FILE.replace(".", r"\.")):
        load_checkpoint(ckpt)

    # Mismatched tensor shape: a checkpoint of a wider model under a narrower config.
    wide = make_model(tiny_config(dim_feedforward=256))
    wide_dir = save_checkpoint(tmp_path / "wide", wide, wide.config, {})
    (ckpt / MODEL_FILE).write_bytes((wide_dir / MODEL_FILE).read_bytes())
    with pytest.raises(CheckpointError, match="does not match the checksum"):  # caught by the checksum first
        load_checkpoint(ckpt)
    meta = json.loads((ckpt / CONFIG_FILE).read_text())  # a consistent set whose weights fit another config
    meta[WEIGHTS_SHA256] = json.loads((wide_dir / CONFIG_FILE).read_text())[WEIGHTS_SHA256]
    (ckpt / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: key '[a-z_.0-9]*linear1\.(weight|bias)' has shape"):
        load_checkpoint(ckpt)

    # Corrupt / missing config.
    (ckpt / CONFIG_FILE).write_text("{ not json")
    with pytest.raises(CheckpointError, match=CONFIG_FILE.replace(".", r"\.")):
        load_checkpoint(ckpt)
    (ckpt / CONFIG_FILE).unlink()
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(ckpt)


# --------------------------------------------------------------------------------------------------------------
# Config.
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("hidden_dim", -4),
        ("n_heads", 7),  # does not divide hidden_dim
        ("input_mode", "lidar"),
        ("loss", "huber"),
        ("dropout", 1.5),
        ("backbone_layer", "layer2"),
        ("image_size", (10, 10)),
        ("betas", (0.9, 1.5)),
        ("chunk_size", 0),
        ("use_vae", "yes"),
        ("norm", "batch_norm"),
    ],
)
def test_invalid_config_value_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        tiny_config(**{field: value})


def test_inconsistent_backbone_init_and_norm():
    with pytest.raises(ValueError, match="norm"):
        ACTConfig(backbone_init="imagenet", norm="group_norm")
    with pytest.raises(ValueError, match="norm"):
        ACTConfig(backbone_init="scratch", norm="frozen_bn")


def test_config_json_round_trip_and_unknown_keys():
    for config in (act_preset("paper"), act_preset("cpu"), tiny_config(input_mode="oracle")):
        data = json.loads(json.dumps(config.to_dict()))
        assert ACTConfig.from_dict(data) == config
    with pytest.raises(ValueError, match="bogus_field"):
        ACTConfig.from_dict({**act_preset("cpu").to_dict(), "bogus_field": 1})


# --------------------------------------------------------------------------------------------------------------
# Determinism, numerics, internals.
# --------------------------------------------------------------------------------------------------------------
def test_same_seed_same_init():
    config = tiny_config()
    a, b, c = make_model(config, seed=3), make_model(config, seed=3), make_model(config, seed=4)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_bf16_autocast_and_channels_last():
    config = tiny_config()
    model = make_model(config).to(memory_format=torch.channels_last)
    batch = make_batch(config)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, info = model.compute_loss(batch)
    loss.backward()
    assert torch.isfinite(loss)
    assert model.network.backbone.conv1.weight.grad is not None
    model.eval()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model.predict_chunk(batch)
    ref = model.predict_chunk(batch)
    assert out.dtype == torch.float32 and out.shape == ref.shape
    # bf16 has ~3 significant digits; the predictions must still agree roughly.
    assert (out - ref).abs().mean() < 0.1 * ref.abs().mean() + 0.05


def test_uint8_and_float_images_agree():
    config = tiny_config()
    model = make_model(config).eval()
    batch = make_batch(config)
    as_float = dict(batch, **{OBS_IMAGE: batch[OBS_IMAGE].float() / 255.0})
    torch.testing.assert_close(model.predict_chunk(batch), model.predict_chunk(as_float))
    with pytest.raises(ValueError, match="image_size"):
        model.predict_chunk(dict(batch, **{OBS_IMAGE: torch.zeros(2, 3, 32, 32)}))


def test_decoder_bug_switch():
    batch = make_batch(tiny_config())
    for use_all in (False, True):
        model = make_model(tiny_config(use_all_decoder_layers=use_all)).eval()
        before = model.predict_chunk(batch)
        with torch.no_grad():
            for p in model.network.decoder.layers[1].parameters():
                p.add_(0.5)
        changed = not torch.allclose(before, model.predict_chunk(batch))
        assert changed == use_all


def test_cvae_cls_only_last_layer_is_exact():
    config = tiny_config()
    model = make_model(config).eval()
    x = torch.randn(2, 12, 64)
    mask = torch.zeros(2, 12, dtype=torch.bool)
    mask[:, -3:] = True
    full = model.network.vae_encoder(x, model.network.vae_pos, mask)[:, :1]
    cls_only = model.network.vae_encoder(x, model.network.vae_pos, mask, n_out=1)
    torch.testing.assert_close(cls_only, full, rtol=1e-5, atol=1e-6)


def test_normalization_must_be_set_and_std_is_clipped():
    config = tiny_config()
    model = ACTPolicy(config)
    with pytest.raises(RuntimeError, match="set_normalization"):
        model.compute_loss(make_batch(config))
    stats = random_stats(config)
    stats[ACTION]["std"] = torch.zeros(14)
    model.set_normalization(stats)
    assert torch.all(model.normalizer.action_std == 1e-2)
    with pytest.raises(ValueError, match="shape"):
        model.set_normalization({**stats, OBS_QPOS: {"mean": [0.0] * 3, "std": [1.0] * 3}})


# --------------------------------------------------------------------------------------------------------------
# Backbone weights resolution.
# --------------------------------------------------------------------------------------------------------------
def _imagenet_like_state(seed: int = 11) -> dict:
    torch.manual_seed(seed)
    state = torchvision.models.resnet18(weights=None).state_dict()
    state["bn1.running_mean"].uniform_(-1, 1)  # make the frozen statistics recognisable
    return state


def test_auto_backbone_weights_from_torch_hub_cache(tmp_path, monkeypatch, caplog):
    state = _imagenet_like_state()
    (tmp_path / "checkpoints").mkdir()
    torch.save(state, tmp_path / "checkpoints" / TORCHVISION_RESNET18_FILE)
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    config = tiny_config(backbone_init=None, backbone_weights="auto", norm="frozen_bn")
    with caplog.at_level(logging.INFO, logger="causal_act.policies.act.backbone"):
        model = make_model(config)
    assert model.config.backbone_init == "imagenet" and model.config.norm == "frozen_bn"
    assert len([r for r in caplog.records if "ACT backbone" in r.getMessage()]) == 1
    assert torch.equal(model.network.backbone.bn1.running_mean, state["bn1.running_mean"])
    assert torch.equal(model.network.backbone.layer4[0].conv1.weight, state["layer4.0.conv1.weight"])
    assert not any(name.startswith("backbone") and "bn" in name for name, _ in model.network.named_parameters())


def test_backbone_weights_from_safetensors_path_layer3(tmp_path):
    from safetensors.torch import save_file

    state = _imagenet_like_state()
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "r18.safetensors"))
    config = tiny_config(backbone_init=None, backbone_weights=str(tmp_path / "r18.safetensors"),
                         norm="frozen_bn", backbone_layer="layer3")
    model = make_model(config)
    assert model.config.backbone_init == "imagenet"
    assert model.feature_shape() == (64, 4, 4)
    assert not hasattr(model.network.backbone, "layer4")
    assert torch.equal(model.network.backbone.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])


def test_missing_backbone_weights_fall_back_to_scratch(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))  # empty cache
    config = tiny_config(backbone_init=None, backbone_weights="auto", norm="frozen_bn")
    with caplog.at_level(logging.INFO, logger="causal_act.policies.act.backbone"):
        model = make_model(config)
    assert model.config.backbone_init == "scratch" and model.config.norm == "group_norm"
    lines = [r.getMessage() for r in caplog.records if "ACT backbone" in r.getMessage()]
    assert len(lines) == 1 and "scratch" in lines[0]
    assert isinstance(model.network.backbone.bn1, torch.nn.GroupNorm)


def test_cpu_3k_preset_is_the_first_cpu_preset():
    """cpu-3k keeps the configuration its study (results/cpu-3k) was trained with, and torchvision's resnet18."""
    config = act_preset("cpu-3k")
    assert (config.backbone, config.backbone_width, config.backbone_layer) == ("resnet18", 64, "layer3")
    assert (config.hidden_dim, config.dim_feedforward, config.n_encoder_layers, config.n_vae_encoder_layers,
            config.n_decoder_layers, config.chunk_size, config.lr) == (256, 1024, 4, 2, 1, 100, 1e-4)
    torch.manual_seed(0)
    ours = ResNetBackbone(config)
    torch.manual_seed(0)
    reference = torchvision.models.resnet18(weights=None, norm_layer=_group_norm)
    for name, tensor in ours.state_dict().items():
        assert torch.equal(tensor, reference.state_dict()[name]), name  # same modules, same initialisation


@pytest.mark.parametrize("backbone, width", [("resnet10", 32), ("resnet10", 64), ("resnet18", 32)])
def test_backbone_depth_and_width(backbone, width):
    config = tiny_config(backbone=backbone, backbone_width=width, backbone_layer="layer3")
    model = make_model(config)
    blocks = {"resnet10": 1, "resnet18": 2}[backbone]
    assert len(model.network.backbone.layer3) == blocks and model.network.backbone.conv1.out_channels == width
    assert model.feature_shape()[0] == config.hidden_dim and config.backbone_channels == 4 * width
    feats = model.network.backbone(torch.randn(2, 3, *config.image_size))
    assert feats.shape[1] == 4 * width and tuple(feats.shape[2:]) == config.feature_grid()


def test_backbone_width_validation():
    with pytest.raises(ValueError, match="backbone_width"):
        tiny_config(backbone_width=12)
    with pytest.raises(ValueError, match="no ImageNet weights"):
        tiny_config(backbone="resnet10", backbone_init="imagenet", norm="frozen_bn")
    with pytest.raises(ValueError, match="backbone"):
        tiny_config(backbone="resnet34")


# --------------------------------------------------------------------------------------------------------------
# Random Erasing with the local background (an augmentation of training images).
# --------------------------------------------------------------------------------------------------------------
def test_an_erased_rectangle_is_filled_with_the_patch_beside_it():
    x = torch.arange(2 * 3 * 20 * 30, dtype=torch.float32).view(2, 3, 20, 30)  # every pixel distinct
    y = erase_rectangles(x, 1, (3, 6), generator=torch.Generator().manual_seed(4))
    assert y.shape == x.shape and not torch.equal(x, y)
    for b in range(2):
        changed = (y[b] != x[b]).any(dim=0).nonzero()  # (n, 2): the rectangle's pixels
        (r0, c0), (r1, c1) = changed.min(dim=0).values.tolist(), changed.max(dim=0).values.tolist()
        assert 3 <= r1 - r0 + 1 <= 6 and 3 <= c1 - c0 + 1 <= 6  # one rectangle of an allowed size ...
        assert len(changed) == (r1 - r0 + 1) * (c1 - c0 + 1)
        patch = y[b, :, r0:r1 + 1, c0:c1 + 1]  # ... filled with a same-size patch of the image next to it
        h, w = r1 - r0 + 1, c1 - c0 + 1
        beside = [x[b, :, r0 + dr:r1 + 1 + dr, c0 + dc:c1 + 1 + dc] for dr, dc in ((-h, 0), (h, 0), (0, -w), (0, w))
                  if 0 <= r0 + dr and r1 + dr < 20 and 0 <= c0 + dc and c1 + dc < 30]
        assert any(torch.equal(patch, p) for p in beside)
    again = erase_rectangles(x, 1, (3, 6), generator=torch.Generator().manual_seed(4))
    assert torch.equal(y, again)  # a seeded generator: the same rectangles
    many = erase_rectangles(x, 40, (1, 4), generator=torch.Generator().manual_seed(0))
    assert set(many.unique().tolist()) <= set(x.unique().tolist())  # only the image's own pixels


def test_image_erasing_is_a_transform_of_training_batches_only():
    from causal_act.training.trainer import LossModule

    cfg = tiny_config(image_erasing=6, image_erasing_size=(4, 10))
    model = make_model(cfg)
    batch = make_batch(cfg)
    erasing = ImageErasing.for_policy(cfg)
    assert ImageErasing.for_policy(tiny_config()) is None  # nothing to erase
    torch.manual_seed(0)
    erased = erasing(batch)[OBS_IMAGE]
    assert erased.dtype == torch.float32 and not torch.equal(erased, batch[OBS_IMAGE].float() / 255.0)
    assert set(erasing(batch)) == set(batch) and batch[OBS_IMAGE].dtype == torch.uint8  # a copy, not in place
    model.train()  # the policy itself erases nothing, in either mode
    trained = model.normalizer.preprocess(batch)[OBS_IMAGE]
    assert torch.equal(trained, model.eval().normalizer.preprocess(batch)[OBS_IMAGE])
    wrapped = LossModule(model, erasing)  # the trainer's loss: erasing first, in training mode only
    assert wrapped.eval()(batch)[1] == model.compute_loss(batch)[1]
    wrapped.train()
    losses = []
    for erase_by_hand in (None, erasing, lambda b: b):
        torch.manual_seed(0)
        losses.append(wrapped(batch)[1] if erase_by_hand is None else model.compute_loss(erase_by_hand(batch))[1])
    assert losses[0] == losses[1] != losses[2]
    assert ACTConfig.from_dict(cfg.to_dict()) == cfg  # the size survives a JSON round trip as a tuple
    for bad in ({"image_erasing": -1}, {"image_erasing_size": (0, 3)}, {"image_erasing_size": (9, 5)},
                {"image_erasing_size": (4, 65)}):
        with pytest.raises(ValueError, match="image_erasing"):
            tiny_config(**bad)


# --------------------------------------------------------------------------------------------------------------
# Static-object erasing (issue 27): the demonstrations' small objects that never move, erased in training images.
# --------------------------------------------------------------------------------------------------------------
def _table_frames(n=30, seed=0):
    """n frames (64 x 64) of a grey table with a yellow 4 x 4 square that never moves and a red one placed anew
    in each frame (as the target cube is in each episode)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    frames = np.full((n, 64, 64, 3), 100, np.uint8)
    frames[:, 10:14, 20:24] = (230, 230, 40)
    for f in frames:
        r, c = rng.integers(30, 58, size=2)
        f[r:r + 4, c:c + 4] = (220, 30, 30)
    return frames


def test_static_objects_are_what_lies_in_the_same_pixels_of_every_frame():
    import numpy as np

    from causal_act.data.static_objects import static_objects_of

    objects = static_objects_of(_table_frames())
    assert objects.count == 1 and objects.sizes() == [16]  # the yellow square, not the red one
    assert (objects.labels[10:14, 20:24] == 1).all()
    np.testing.assert_array_equal(objects.fill[10:14, 20:24], np.full((4, 4, 3), 100))  # the table around it
    with pytest.raises(ValueError, match="uint8"):
        static_objects_of(_table_frames().astype(np.float32))


def test_varying_cells_are_where_the_frames_place_something_anew():
    import numpy as np

    from causal_act.data.static_objects import varying_cells

    frames = _table_frames()  # 64 x 64: 8 x 8 cells of 8 x 8 pixels
    expected = np.zeros((8, 8), bool)  # worked out from the red squares' rows and columns, frame by frame
    rng = np.random.default_rng(0)
    for _ in frames:
        r, c = rng.integers(30, 58, size=2)
        for cr in range(r // 8, (r + 3) // 8 + 1):
            for cc in range(c // 8, (c + 3) // 8 + 1):
                rows = min(r + 4, 8 * cr + 8) - max(r, 8 * cr)
                cols = min(c + 4, 8 * cc + 8) - max(c, 8 * cc)
                expected[cr, cc] |= rows * cols >= 4
    got = varying_cells(frames, (8, 8))
    np.testing.assert_array_equal(got, expected)
    assert not got[1, 2] and not got[:3].any()  # the yellow square never moves; nothing else differs there
    frames[0, 3, 3] = 0  # one stray pixel is not a cell that varies
    np.testing.assert_array_equal(varying_cells(frames, (8, 8)), expected)
    with pytest.raises(ValueError, match="grid"):
        varying_cells(frames, (5, 8))


def test_static_erasing_replaces_the_objects_where_they_show():
    import numpy as np

    from causal_act.data.static_objects import static_objects_of

    cfg = tiny_config(static_erasing=1.0)
    model = make_model(cfg)
    batch = make_batch(cfg)
    frames = _table_frames(n=31)
    image = torch.from_numpy(frames[:2]).permute(0, 3, 1, 2).contiguous()  # (2, 3, 64, 64)
    image[1, :, 10:12, 20:24] = 0  # an arm over half of the square in the second image
    batch[OBS_IMAGE] = image
    with pytest.raises(ValueError, match="static objects"):
        ImageErasing.for_policy(cfg)(batch)
    objects = static_objects_of(frames)
    erased = ImageErasing.for_policy(cfg, objects)(batch)[OBS_IMAGE]
    plain = batch[OBS_IMAGE].float() / 255.0
    changed = (erased != plain).any(dim=1)  # (2, 64, 64)
    assert changed[0].sum() == 16 and changed[0, 10:14, 20:24].all()  # the whole square, nothing else
    assert changed[1].sum() == 8 and changed[1, 12:14, 20:24].all()  # only where the square still shows
    assert not any(k.startswith("static") for k in model.state_dict())  # training data, not weights
    assert ImageErasing.for_policy(tiny_config(static_erasing=0.0), objects) is None
    with pytest.raises(ValueError, match="static objects found at"):
        ImageErasing.for_policy(tiny_config(static_erasing=1.0, image_size=(32, 32)), objects)
    for bad in (-0.1, 1.5, "half"):
        with pytest.raises(ValueError, match="static_erasing"):
            tiny_config(static_erasing=bad)
    assert np.isclose(ACTConfig.from_dict(cfg.to_dict()).static_erasing, 1.0)


def test_the_optimizer_is_adamws_foreach_path_and_computes_what_the_loop_does():
    """The trainer's make_optimizer asks for foreach (faster on CPUs, bench/optimizer_step.py) because it is the
    same arithmetic as torch's per-tensor loop: the same steps leave the same weights, bit for bit."""
    config = tiny_config()
    models = [make_model(config), make_model(config)]
    optimizers = [make_optimizer(models[0]), torch.optim.AdamW(
        optim_param_groups(models[1]), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay,
        foreach=False)]
    assert optimizers[0].defaults["foreach"] is True
    for step in range(3):
        for model, optimizer in zip(models, optimizers):
            torch.manual_seed(step)
            loss, _ = model.compute_loss(make_batch(config, seed=step))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    a, b = (dict(m.named_parameters()) for m in models)
    assert all(torch.equal(a[k], b[k]) for k in a)
    head = "network.action_head.weight"  # and the steps did change it
    assert not torch.equal(a[head], dict(make_model(config).named_parameters())[head])


def test_static_pasting_copies_the_objects_to_new_places_never_over_the_arms_or_the_cube():
    import numpy as np

    from causal_act.data.erasing import paste_static_objects
    from causal_act.data.static_objects import static_objects_of

    frames = _table_frames(n=31)
    frames[:, :, 56:] = 0  # a black floor beside the grey table: not the surface the square lies on
    frames[:, 30:31, 2:30] = (200, 200, 200)  # a thin static edge (of the robot, say): an object, not a compact one
    objects = static_objects_of(frames)
    assert objects.count == 2 and objects.compact() == [int(objects.labels[11, 21])]  # the yellow square only
    chw = [torch.from_numpy(a).permute(2, 0, 1).float() / 255.0 for a in (objects.background, objects.fill)]
    labels, compact = torch.from_numpy(objects.labels), objects.compact()
    x = torch.from_numpy(frames[:8]).permute(0, 3, 1, 2).float() / 255.0  # (8, 3, 64, 64)

    def paste(images, **kw):
        torch.manual_seed(0)
        return paste_static_objects(images, *chw, labels, compact, **kw)

    out = paste(x, p=1.0, scale=(1.0, 1.0))
    changed = (out != x).any(dim=1)  # (8, 64, 64)
    assert changed.any(dim=(1, 2)).all()  # every image got its copy
    assert changed.sum(dim=(1, 2)).max() <= 16  # one copy of the 4 x 4 square at its own size
    assert not changed[:, :, 56:].any()  # on the table, never on the floor
    colours = {tuple(out[i, :, changed[i]].mean(dim=1).round(decimals=2).tolist()) for i in range(8)}
    assert len(colours) == 8  # each copy's colour is drawn anew
    np.testing.assert_array_equal(paste(x, p=1.0, scale=(1.0, 1.0)), out)  # seeded: the same copies
    assert torch.equal(paste(x, p=0.0), x)
    armed = x.clone()
    armed[:, :, 32:64, :] = 0.5  # an "arm" over the lower half of every image: never painted on
    shown = ((armed - chw[0][None]).abs() <= 30 / 255).all(dim=1)  # (8, 64, 64); the red cube is not either
    changed = (paste(armed, p=1.0) != armed).any(dim=1)
    assert changed.any() and not (changed & ~shown).any()  # copies only where the still background shows
    # Through the config, after the erasing; a probability outside [0, 1] is refused by name.
    cfg = tiny_config(static_paste=1.0)
    batch = make_batch(cfg)
    batch[OBS_IMAGE] = torch.from_numpy(frames[:2]).permute(0, 3, 1, 2).contiguous()
    assert ImageErasing.for_policy(cfg, objects)(batch)[OBS_IMAGE].shape == (2, 3, 64, 64)
    with pytest.raises(ValueError, match="static objects"):
        ImageErasing.for_policy(cfg)(batch)
    for bad in (-0.1, 1.5, "half"):
        with pytest.raises(ValueError, match="static_paste"):
            tiny_config(static_paste=bad)


def test_a_copys_centre_is_drawn_uniformly_among_the_free_pixels_and_only_there():
    from causal_act.data.erasing import draw_true_index

    mask = torch.zeros(3, 10, dtype=torch.bool)
    mask[0, [1, 4, 5, 9]] = True  # four free pixels
    mask[1, 7] = True  # one
    torch.manual_seed(0)
    n = 4000
    u = torch.rand(n, 3)
    picks = torch.stack([draw_true_index(mask, u[i]) for i in range(n)])  # (n, 3)
    counts = torch.bincount(picks[:, 0], minlength=10)
    assert set(torch.nonzero(counts).flatten().tolist()) == {1, 4, 5, 9}  # only the free ones, each of them
    assert (counts[[1, 4, 5, 9]] - n / 4).abs().max() < 4 * (n * 0.25 * 0.75) ** 0.5  # uniform, within 4 sd
    assert (picks[:, 1] == 7).all() and (picks[:, 2] == -1).all()  # the only one; none: -1
    assert draw_true_index(mask, torch.tensor([0.0, 0.0, 0.0])).tolist() == [1, 7, -1]
    assert draw_true_index(mask, torch.tensor([0.9999, 0.9999, 0.5])).tolist() == [9, 7, -1]


def test_brightness_jitter_dims_or_brightens_each_training_image_by_its_own_factor():
    from causal_act.data.erasing import jitter_brightness

    x = torch.full((64, 3, 4, 4), 0.5)
    torch.manual_seed(0)
    out = jitter_brightness(x, 0.4)
    factors = out[:, 0, 0, 0] / 0.5  # (64,)
    assert (out == out[:, :1, :1, :1]).all()  # one factor an image, the same on every pixel and channel
    assert factors.min() >= 0.6 - 1e-6 and factors.max() <= 1.4 + 1e-6 and factors.std() > 0.1
    assert factors.min() < 0.8 and factors.max() > 1.2  # both dimmer and brighter
    assert jitter_brightness(torch.ones(2, 3, 4, 4), 0.4).max() <= 1.0  # clipped
    cfg = tiny_config(brightness_jitter=0.4)
    assert ImageErasing.for_policy(cfg).brightness == 0.4  # needs no static objects
    assert ImageErasing.for_policy(tiny_config()) is None
    for bad in (-0.1, 1.0, "dim"):
        with pytest.raises(ValueError, match="brightness_jitter"):
            tiny_config(brightness_jitter=bad)


def test_placed_colours_are_what_the_resets_place_and_pasted_copies_keep_away_from_them():
    import numpy as np

    from causal_act.data.erasing import paste_static_objects
    from causal_act.data.static_objects import placed_colours, static_objects_of

    frames = _table_frames(n=31)  # the red square is placed anew in each frame; the yellow one never moves
    colours = placed_colours(frames)
    np.testing.assert_array_equal(colours, [[220, 30, 30]])  # the red one's colour only
    assert placed_colours(np.repeat(frames[:1], 5, axis=0)).shape == (0, 3)  # nothing placed anew
    objects = static_objects_of(frames)
    chw = [torch.from_numpy(a).permute(2, 0, 1).float() / 255.0 for a in (objects.background, objects.fill)]
    labels = torch.from_numpy(objects.labels)
    x = torch.from_numpy(np.repeat(frames[:1], 256, axis=0)).permute(0, 3, 1, 2).float() / 255.0  # (256, 3, 64, 64)
    red = torch.from_numpy(colours).float() / 255.0  # (1, 3)

    def copy_colours(**kw):  # the colour drawn for each image's copy (its shading is 1: a flat square)
        torch.manual_seed(0)
        out = paste_static_objects(x, *chw, labels, objects.compact(), p=1.0, scale=(1.0, 1.0), **kw)
        changed = (out != x).any(dim=1)  # (256, 64, 64)
        return torch.stack([out[i, :, changed[i]].mean(dim=1) for i in range(len(x)) if changed[i].any()])

    near = torch.cdist(copy_colours(), red).min()  # any colour: some copies come close to the red cube's
    kept = torch.cdist(copy_colours(avoid=red, margin=0.5), red)  # (N, 1)
    assert near < 0.5 <= kept.min()
    with pytest.raises(ValueError, match="static_paste_margin"):
        tiny_config(static_paste_margin=-1.0)
