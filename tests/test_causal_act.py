"""Tests of Causal-ACT (graphs, policy, checkpoint) and of the targeted-intervention search (CPU, fast)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from causal_act.policies.act import ACTPolicy, act_preset
from causal_act.policies.causal_act import CausalACTConfig, CausalACTPolicy, causal_act_preset
from causal_act.policies.causal_act.graph import (
    expand_graph,
    full_graph,
    graph_shape,
    graph_to_cells,
    grid_block_slices,
    pack_graph,
    patch_grid,
    refine_graph,
    sample_graph,
    unpack_graph,
)
from causal_act.policies.causal_act.graph_io import load_graph, save_graph
from causal_act.policies.checkpoint import load_checkpoint, save_checkpoint
from causal_act.policies.factory import make_policy, policy_config
from causal_act.policies.keys import ACTION, ACTION_IS_PAD, GRAPH, OBS_IMAGE, OBS_QPOS
from causal_act.search import TargetedInterventionSearch
from causal_act.search.intervention import _loo_r2
from causal_act.training.optim import make_optimizer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


GRANULARITIES = ["element", "token", "channel", "grid:2x3", "patch:10x14"]


def tiny_config(**changes) -> CausalACTConfig:
    """96x128 images -> a 3x4 feature grid; D = 32."""
    base = dict(
        image_size=(96, 128),
        backbone_weights=None,
        backbone_init="scratch",
        norm="group_norm",
        hidden_dim=32,
        n_heads=4,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_vae_encoder_layers=1,
        n_decoder_layers=1,
        chunk_size=5,
    )
    base.update(changes)
    return CausalACTConfig(**base)


def make_model(config: CausalACTConfig, seed: int = 0) -> CausalACTPolicy:
    torch.manual_seed(seed)
    model = CausalACTPolicy(config)
    g = torch.Generator().manual_seed(123)
    model.set_normalization({
        OBS_QPOS: {"mean": torch.randn(config.state_dim, generator=g),
                   "std": torch.rand(config.state_dim, generator=g) + 0.5},
        ACTION: {"mean": torch.randn(config.action_dim, generator=g),
                 "std": torch.rand(config.action_dim, generator=g) + 0.5},
    })
    return model


def make_batch(config: CausalACTConfig, batch_size: int = 2, seed: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    h, w = config.image_size
    is_pad = torch.zeros(batch_size, config.chunk_size, dtype=torch.bool)
    is_pad[:, -1] = True
    return {
        OBS_QPOS: torch.randn(batch_size, config.state_dim, generator=g),
        OBS_IMAGE: torch.randint(0, 256, (batch_size, 3, h, w), generator=g, dtype=torch.uint8),
        ACTION: torch.randn(batch_size, config.chunk_size, config.action_dim, generator=g),
        ACTION_IS_PAD: is_pad,
    }


def obs_only(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if k not in (ACTION, ACTION_IS_PAD)}


# --------------------------------------------------------------------------------------------------------------
# Graph functions.
# --------------------------------------------------------------------------------------------------------------
FS = (8, 5, 7)  # (D, H', W')


def test_graph_shapes():
    assert graph_shape("element", FS) == (8, 5, 7)
    assert graph_shape("token", FS) == (5, 7)
    assert graph_shape("channel", FS) == (8,)
    assert graph_shape("grid:2x3", FS) == (2, 3)
    assert graph_shape("grid:5x7", FS) == (5, 7)
    with pytest.raises(ValueError, match="R <= H'.*5x7"):
        graph_shape("grid:6x2", FS)
    with pytest.raises(ValueError, match="granularity must be one of"):
        graph_shape("cells", FS)
    with pytest.raises(ValueError, match="granularity must be one of"):
        graph_shape("grid:2by3", FS)
    assert graph_shape("patch:10x14", FS) == (10, 14)  # 2 x 2 patches a cell
    assert graph_shape("patch:5x14", FS) == (5, 14)  # 1 x 2
    with pytest.raises(ValueError, match="whole patches"):
        graph_shape("patch:8x14", FS)
    with pytest.raises(ValueError, match="must divide the 8 feature channels"):
        graph_shape("patch:15x7", FS)  # 3 patches a cell


def test_refined_token_graph_keeps_the_same_cells():
    cells = (np.random.default_rng(0).random(FS[1:]) < 0.5).astype(np.uint8)
    fine = refine_graph(cells, "patch:10x14", FS)
    assert fine.shape == (10, 14)
    np.testing.assert_array_equal(expand_graph(fine, "patch:10x14", FS), expand_graph(cells, "token", FS))
    np.testing.assert_array_equal(refine_graph(cells, "token", FS), cells)
    with pytest.raises(ValueError, match="token graph of shape"):
        refine_graph(cells[:2], "patch:10x14", FS)
    with pytest.raises(ValueError, match="refines to"):
        refine_graph(cells, "grid:2x3", FS)


@pytest.mark.parametrize("granularity", GRANULARITIES)
def test_expand_graph_shapes_and_meaning(granularity):
    shape = graph_shape(granularity, FS)
    g = sample_graph(shape, generator=torch.Generator().manual_seed(0))
    e = expand_graph(g, granularity, FS)
    assert e.shape == (1, *FS) and e.dtype == torch.float32
    gb = sample_graph(shape, generator=torch.Generator().manual_seed(1), batch=3)
    eb = expand_graph(gb, granularity, FS)
    assert eb.shape == (3, *FS)
    # numpy in -> the same values, numpy out.
    en = expand_graph(gb.numpy().astype(np.uint8), granularity, FS)
    assert isinstance(en, np.ndarray) and en.dtype == np.float32
    np.testing.assert_array_equal(en, eb.numpy())
    # Meaning of a bit.
    if granularity == "element":
        torch.testing.assert_close(e[0], g)
    elif granularity == "token":
        torch.testing.assert_close(e[0], g[None].expand(FS))
    elif granularity == "channel":
        torch.testing.assert_close(e[0], g[:, None, None].expand(FS))
    elif granularity.startswith("patch"):  # 2 x 2 patches a cell, in the cell's 4 groups of 2 channels
        for p, q in np.ndindex(2, 2):
            group = e[0, 2 * (2 * p + q): 2 * (2 * p + q) + 2]  # (2, H', W')
            torch.testing.assert_close(group, g[p::2, q::2][None].expand(2, 5, 7))
        torch.testing.assert_close(patch_grid(eb, granularity)[:, 0], gb)  # read back exactly
        np.testing.assert_array_equal(patch_grid(en, granularity)[:, 0], gb.numpy())
    # Fraction kept per cell.
    cells = graph_to_cells(eb)
    assert cells.shape == FS[1:]
    torch.testing.assert_close(cells, eb.mean(dim=(0, 1)))


@pytest.mark.parametrize("granularity", ["grid:2x3", "grid:4x4", "grid:5x7", "grid:1x1", "grid:3x2"])
def test_grid_blocks_cover_every_cell_exactly_once(granularity):
    rows, cols = graph_shape(granularity, FS)
    total = np.zeros(FS)
    for r in range(rows):
        for c in range(cols):
            one_hot = np.zeros((rows, cols), dtype=np.uint8)
            one_hot[r, c] = 1
            block = expand_graph(one_hot, granularity, FS)[0]  # (D, H', W')
            assert block.sum() > 0
            rs, cs = grid_block_slices(granularity, FS)[r][c]
            expected = np.zeros(FS)
            expected[:, rs, cs] = 1
            np.testing.assert_array_equal(block, expected)
            total += block
    np.testing.assert_array_equal(total, np.ones(FS))
    # Near-equal bands, the larger first: 5 rows in 2 bands = 3 + 2.
    if granularity == "grid:2x3":
        blocks = grid_block_slices(granularity, FS)
        assert [b[0][0] for b in blocks] == [slice(0, 3), slice(3, 5)]
        assert [b[1] for b in blocks[0]] == [slice(0, 3), slice(3, 5), slice(5, 7)]


def test_expand_graph_wrong_shape_names_both():
    with pytest.raises(ValueError, match=r"\(4, 7\).*expected \(5, 7\)"):
        expand_graph(torch.ones(4, 7), "token", FS)
    with pytest.raises(ValueError, match=r"\(9,\).*expected \(8,\)"):
        expand_graph(torch.ones(9), "channel", FS)
    with pytest.raises(ValueError, match=r"\(2, 2, 3, 1\).*expected \(2, 3\)"):
        expand_graph(np.ones((2, 2, 3, 1)), "grid:2x3", FS)


def test_sample_graph_shapes_and_rate():
    gen = torch.Generator().manual_seed(0)
    g = sample_graph((50, 40), p=0.3, generator=gen)
    assert g.shape == (50, 40) and set(g.unique().tolist()) <= {0.0, 1.0}
    assert abs(g.mean().item() - 0.3) < 0.03
    assert sample_graph((3, 4), batch=5).shape == (5, 3, 4)
    assert full_graph((3, 4)).sum() == 12
    torch.manual_seed(7)
    a = sample_graph((6, 6))
    torch.manual_seed(7)
    torch.testing.assert_close(sample_graph((6, 6)), a)


def test_pack_unpack_roundtrip():
    g = (np.random.default_rng(0).random((7, 3, 5)) < 0.5).astype(np.uint8)
    text = pack_graph(g)
    np.testing.assert_array_equal(unpack_graph(text, g.shape), g)
    with pytest.raises(ValueError, match="needs 126"):
        unpack_graph(text, (7, 3, 6))


# --------------------------------------------------------------------------------------------------------------
# Config.
# --------------------------------------------------------------------------------------------------------------
def test_config_validation_and_roundtrip():
    c = tiny_config(graph_granularity="grid:2x3", graph_sampling="per_sample")
    assert c.graph_shape() == (2, 3) and c.feature_shape() == (32, 3, 4)
    assert CausalACTConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    with pytest.raises(ValueError, match="graph_granularity.*R <= H'"):
        tiny_config(graph_granularity="grid:4x4")
    with pytest.raises(ValueError, match="graph_encoding"):
        tiny_config(graph_encoding="concat")
    with pytest.raises(ValueError, match="graph_sampling"):
        tiny_config(graph_sampling="per_step")
    with pytest.raises(ValueError, match="graph_p"):
        tiny_config(graph_p=1.0)
    with pytest.raises(ValueError, match="input_mode must be 'image'"):
        tiny_config(input_mode="blind")
    for name, sampling in (("paper", "per_batch"), ("cpu-6k", "per_batch"), ("cpu", "per_sample")):
        p = causal_act_preset(name)
        assert (p.graph_granularity, p.graph_encoding, p.graph_sampling, p.graph_p) == (
            "element", "tokens", sampling, 0.5)
    assert causal_act_preset("paper").graph_shape() == (512, 15, 20)
    with pytest.raises(ValueError, match="paper"):
        causal_act_preset("huge")


def test_factory_knows_causal_act():
    c = policy_config("causal-act", "cpu", {"graph_granularity": "token"})
    assert isinstance(c, CausalACTConfig) and c.graph_shape() == (8, 10)
    assert policy_config("causal_act", "cpu") == causal_act_preset("cpu")
    with pytest.raises(ValueError, match="unknown option"):
        policy_config("act", "cpu", {"graph_granularity": "token"})
    with pytest.raises(ValueError, match="unknown policy"):
        policy_config("causalact", "cpu")
    model = make_policy("causal-act", tiny_config())
    assert isinstance(model, CausalACTPolicy) and model.policy_type == "causal_act"


# --------------------------------------------------------------------------------------------------------------
# Policy.
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("encoding", ["tokens", "add", "none"])
def test_masked_features_get_zero_gradient(encoding):
    config = tiny_config(graph_encoding=encoding)
    model = make_model(config).train()
    batch = make_batch(config)
    g = sample_graph(model.graph_shape(), generator=torch.Generator().manual_seed(3))
    captured = {}

    def keep_grad(module, inputs, output):
        output.retain_grad()
        captured["feats"] = output

    handle = model.network.input_proj.register_forward_hook(keep_grad)
    loss, _ = model.compute_loss(batch, graph=g)
    loss.backward()
    handle.remove()
    grad = captured["feats"].grad  # (B, D, H', W')
    mask = g.bool().expand_as(grad)
    assert grad[~mask].abs().max() == 0
    assert grad[mask].abs().max() > 0


@pytest.mark.parametrize("encoding", ["none", "tokens", "add"])
def test_masked_out_inputs_do_not_change_the_output(encoding):
    config = tiny_config(graph_encoding=encoding, graph_granularity="token")
    model = make_model(config).eval()
    obs = obs_only(make_batch(config))
    g = torch.tensor([[1, 0, 0, 1], [0, 1, 0, 0], [1, 1, 0, 0]], dtype=torch.float32)
    cell_mask = g.bool()[None, None]  # (1, 1, H', W')
    base = model.predict_chunk(obs, graph=g)

    def perturb(where):
        def hook(module, inputs, output):
            noise = 10 * torch.randn_like(output)
            return output + noise * where.expand_as(output)
        return hook

    handle = model.network.input_proj.register_forward_hook(perturb(~cell_mask))
    masked_noise = model.predict_chunk(obs, graph=g)
    handle.remove()
    torch.testing.assert_close(masked_noise, base, rtol=0, atol=0)
    # Sanity: the same noise on kept cells does change the output.
    handle = model.network.input_proj.register_forward_hook(perturb(cell_mask))
    kept_noise = model.predict_chunk(obs, graph=g)
    handle.remove()
    assert (kept_noise - base).abs().max() > 1e-4


def test_graph_tokens_tell_the_model_the_graph():
    # With graph tokens, the same masked features under another graph give another output; without, the
    # output depends on g only through the mask. All-zero features isolate the graph's own contribution.
    g1 = torch.tensor([[1, 0, 0, 1], [0, 1, 0, 0], [1, 1, 0, 0]], dtype=torch.float32)
    g2 = 1 - g1
    for encoding, differs in (("tokens", True), ("add", True), ("none", False)):
        model = make_model(tiny_config(graph_encoding=encoding, graph_granularity="token")).eval()
        obs = obs_only(make_batch(model.config))
        handle = model.network.input_proj.register_forward_hook(lambda m, i, o: torch.zeros_like(o))
        a, b = model.predict_chunk(obs, graph=g1), model.predict_chunk(obs, graph=g2)
        handle.remove()
        assert ((a - b).abs().max() > 1e-5) == differs


def test_added_graph_encoding_keeps_acts_encoder_length():
    lengths = {}
    for encoding in ("tokens", "add", "none"):
        model = make_model(tiny_config(graph_encoding=encoding, graph_granularity="token")).eval()
        batch = obs_only(make_batch(model.config))
        mask = model.expand_graph(model.full_graph())
        obs = model.normalizer.preprocess(batch)  # the network's normalised inputs
        qpos = obs[OBS_QPOS]
        latent = torch.zeros(qpos.shape[0], model.config.hidden_dim)
        x, pos = model.network.build_encoder_input(obs, qpos, latent, mask)  # (B, N, D), (1, N, D)
        assert x.shape[1] == pos.shape[1]
        lengths[encoding] = x.shape[1]
    cells = 3 * 4  # the tiny config's feature grid
    assert lengths["add"] == lengths["none"] == lengths["tokens"] - cells


@pytest.mark.parametrize("sampling", ["per_batch", "per_sample"])
def test_sampling_shapes(sampling):
    model = make_model(tiny_config(graph_granularity="token", graph_sampling=sampling))
    g = model.sample_graph(batch_size=3)
    assert g.shape == ((3, 4) if sampling == "per_batch" else (3, 3, 4))
    assert model.expand_graph(g, batch_size=3).shape == ((1 if sampling == "per_batch" else 3), 32, 3, 4)


def test_training_step_samples_from_the_global_rng_and_is_deterministic():
    config = tiny_config(graph_sampling="per_sample")
    batch = make_batch(config, batch_size=3)

    def one_step(seed):
        model = make_model(config).train()
        opt = make_optimizer(model)
        torch.manual_seed(seed)
        loss, _ = model.compute_loss(batch)
        loss.backward()
        opt.step()
        return loss.detach(), [p.detach().clone() for p in model.parameters()]

    loss_a, params_a = one_step(11)
    loss_b, params_b = one_step(11)
    loss_c, _ = one_step(12)
    assert loss_a == loss_b and all(torch.equal(p, q) for p, q in zip(params_a, params_b))
    assert loss_a != loss_c
    # The graph is the first thing drawn: the same loss as sampling it by hand, then passing it.
    model = make_model(config).train()
    torch.manual_seed(11)
    g = model.sample_graph(batch_size=3)
    loss_d, _ = model.compute_loss(batch, graph=g)
    assert loss_d.detach() == loss_a
    # Eval mode (validation): a fixed graph per sample, the same at every call, global RNG untouched.
    model.eval()
    torch.manual_seed(0)
    state = torch.get_rng_state()
    v1, _ = model.compute_loss(batch)
    assert torch.equal(torch.get_rng_state(), state)
    v2, _ = model.compute_loss(batch)
    assert v1 == v2


def test_graph_sources_agree():
    config = tiny_config(graph_granularity="grid:2x3")
    model = make_model(config).eval()
    obs = obs_only(make_batch(config))
    g = torch.tensor([[1, 0, 1], [0, 1, 1]], dtype=torch.float32)
    a = model.predict_chunk(obs, graph=g)
    b = model.predict_chunk(obs, feature_mask=model.expand_graph(g))
    c = model.predict_chunk(obs, model.expand_graph(g))  # positional = expanded mask, as for ACT
    d = model.predict_chunk({**obs, GRAPH: g.expand(2, 2, 3)})
    e = model.predict_chunk(obs, graph=g.numpy())
    for x in (b, c, d, e):
        torch.testing.assert_close(x, a)
    # Per-sample graphs: sample i under graph i.
    g2 = torch.stack([g, 1 - g])
    per = model.predict_chunk(obs, graph=g2)
    torch.testing.assert_close(per[:1], a[:1])
    alone = model.predict_chunk({k: v[1:] for k, v in obs.items()}, graph=1 - g)
    torch.testing.assert_close(per[1:], alone, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="only once"):
        model.predict_chunk(obs, graph=g, feature_mask=model.expand_graph(g))


def test_predict_chunk_without_graph_errors_clearly():
    model = make_model(tiny_config(graph_granularity="token")).eval()
    obs = obs_only(make_batch(model.config))
    with pytest.raises(ValueError, match=r"predict_chunk needs a causal graph.*\(3, 4\)"):
        model.predict_chunk(obs)
    with pytest.raises(ValueError, match="forward needs a causal graph"):
        model(obs)


def test_wrong_graph_shape_errors_clearly():
    model = make_model(tiny_config(graph_granularity="token")).eval()
    obs = obs_only(make_batch(model.config))
    with pytest.raises(ValueError, match=r"shape \(4, 3\).*expected \(3, 4\)"):
        model.predict_chunk(obs, graph=torch.ones(4, 3))
    with pytest.raises(ValueError, match=r"3 per-sample graphs but the batch has 2"):
        model.predict_chunk(obs, graph=torch.ones(3, 3, 4))
    with pytest.raises(ValueError, match=r"feature_mask of shape \(1, 16, 3, 4\).*\(2, 32, 3, 4\)"):
        model.predict_chunk(obs, feature_mask=torch.ones(1, 16, 3, 4))


def test_checkpoint_roundtrip_gives_identical_actions(tmp_path):
    config = tiny_config(graph_granularity="grid:2x3", graph_sampling="per_sample")
    model = make_model(config).eval()
    obs = obs_only(make_batch(config))
    g = torch.tensor([[1, 0, 1], [1, 1, 0]], dtype=torch.float32)
    before = model.predict_chunk(obs, graph=g)
    save_checkpoint(tmp_path / "ckpt", model, extra={"step": 3})
    loaded, loaded_config, extra = load_checkpoint(tmp_path / "ckpt")
    assert type(loaded) is CausalACTPolicy and loaded_config == model.config and extra == {"step": 3}
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["policy_type"] == "causal_act"
    torch.testing.assert_close(loaded.predict_chunk(obs, graph=g), before, rtol=0, atol=0)


def test_preset_parameter_counts():
    paper = causal_act_preset("paper").replace(backbone_init="imagenet")  # frozen BN, as with ImageNet weights
    model = CausalACTPolicy(paper, load_backbone_weights=False)
    act = ACTPolicy(act_preset("paper").replace(backbone_init="imagenet"), load_backbone_weights=False)
    n, n_act = model.num_parameters(), act.num_parameters()
    print(f"Causal-ACT paper preset parameters: {n:,} (ACT {n_act:,} + graph tokens {n - n_act:,})")
    assert model.feature_shape() == (512, 15, 20) and model.graph_shape() == (512, 15, 20)
    assert n - n_act == 512 * 512 + 512 + 512  # Linear(D -> D) + the graph-token embedding
    assert 82_000_000 <= n_act <= 86_000_000
    for preset, shape in (("cpu", (128, 8, 10)), ("cpu-3k", (256, 8, 10))):
        cpu = CausalACTPolicy(causal_act_preset(preset))
        print(f"Causal-ACT {preset} preset parameters: {cpu.num_parameters():,}; graph shape {cpu.graph_shape()}")
        assert cpu.graph_shape() == shape


# --------------------------------------------------------------------------------------------------------------
# Search.
# --------------------------------------------------------------------------------------------------------------
def planted_reward(shape, positive, negative, noise=0.3, seed=0):
    weights = np.zeros(shape)
    for cell in positive:
        weights[cell] = 1.0
    for cell in negative:
        weights[cell] = -1.0

    def reward(g, episode):
        rng = np.random.default_rng([seed, episode])
        return float((weights * g).sum() + noise * rng.standard_normal())

    return reward


POSITIVE = [(1, 1), (1, 2), (2, 1)]
NEGATIVE = [(0, 4), (3, 0), (3, 3)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_search_recovers_a_planted_linear_reward(seed):
    shape = (4, 5)  # token granularity on a 4x5 feature grid
    search = TargetedInterventionSearch(shape, seed=seed)
    diag = search.run(planted_reward(shape, POSITIVE, NEGATIVE, seed=seed), iterations=50)
    best = search.best_graph()
    assert all(best[c] == 1 for c in POSITIVE) and all(best[c] == 0 for c in NEGATIVE)
    assert diag["iterations"] == 50 and diag["r2_loo"] > 0.5
    assert 0.0 <= diag["best_graph_kept_fraction"] <= 1.0
    assert diag["best_sampled_return"] == max(search.iteration_returns())


def test_ridge_matches_primal_solution_and_brute_force_loo():
    rng = np.random.default_rng(0)
    x = (rng.random((12, 6)) < 0.5).astype(np.float64)
    y = x @ rng.standard_normal(6) + 0.1 * rng.standard_normal(12)
    search = TargetedInterventionSearch((6,), alpha=1.0)
    for g, r in zip(x, y):
        search.record(g.astype(np.uint8), r)
    xc, yc = x - x.mean(0), y - y.mean()
    w = np.linalg.solve(xc.T @ xc + np.eye(6), xc.T @ yc)
    np.testing.assert_allclose(search.w, w, atol=1e-10)
    np.testing.assert_allclose(search.intercept, y.mean() - x.mean(0) @ w, atol=1e-10)
    # Leave-one-out by refitting n times.
    errs = []
    for i in range(12):
        keep = np.arange(12) != i
        xi, yi = x[keep], y[keep]
        xic, yic = xi - xi.mean(0), yi - yi.mean()
        wi = np.linalg.solve(xic.T @ xic + np.eye(6), xic.T @ yic)
        errs.append(y[i] - (yi.mean() + (x[i] - xi.mean(0)) @ wi))
    r2 = 1 - np.sum(np.square(errs)) / np.sum(np.square(y - y.mean()))
    np.testing.assert_allclose(search.r2_loo, r2, atol=1e-10)
    assert _loo_r2(np.zeros((2, 2)), np.array([1.0, 2.0]), 1.0) is None  # too few points


def test_killed_search_resumes_identically(tmp_path):
    shape = (3, 4)
    reward = planted_reward(shape, [(0, 0)], [(2, 3)])
    full = TargetedInterventionSearch(shape, seed=5, episodes_per_iteration=2)
    full.run(reward, iterations=12, trace_path=tmp_path / "full.jsonl")

    part = TargetedInterventionSearch(shape, seed=5, episodes_per_iteration=2)
    part.run(reward, iterations=5, trace_path=tmp_path / "part.jsonl")  # "killed" after 5 iterations
    with open(tmp_path / "part.jsonl", "a") as f:
        f.write('{"type": "iteration", "iter')  # torn line of the killed write
    resumed = TargetedInterventionSearch(shape, seed=5, episodes_per_iteration=2)
    resumed.run(reward, iterations=12, trace_path=tmp_path / "part.jsonl")

    assert (tmp_path / "part.jsonl").read_text() == (tmp_path / "full.jsonl").read_text()
    np.testing.assert_array_equal(resumed.w, full.w)
    np.testing.assert_array_equal(resumed.graphs(), full.graphs())
    lines = [json.loads(s) for s in (tmp_path / "full.jsonl").read_text().splitlines()]
    assert lines[0]["type"] == "header" and len(lines) == 13
    assert {"iteration", "return", "running_mean", "kept_fraction", "r2_loo", "graph"} <= set(lines[-1])
    # A trace of another search is refused.
    with pytest.raises(ValueError, match="seed=5.*seed=6"):
        TargetedInterventionSearch(shape, seed=6, episodes_per_iteration=2).run(
            reward, iterations=12, trace_path=tmp_path / "full.jsonl")


def test_save_and_load_graph(tmp_path):
    g = (np.random.default_rng(0).random((4, 5)) < 0.5).astype(np.uint8)
    path = save_graph(tmp_path / "g_star.npy", g, {"granularity": "token", "feature_shape": [256, 4, 5]})
    loaded, meta = load_graph(path, expected_shape=(4, 5))
    np.testing.assert_array_equal(loaded, g)
    assert meta["granularity"] == "token"
    assert json.loads(path.with_suffix(".json").read_text())["shape"] == [4, 5]
    with pytest.raises(ValueError, match=r"has shape \(4, 5\) \(token granularity\); expected \(256, 4, 5\)"):
        load_graph(path, expected_shape=(256, 4, 5))
    with pytest.raises(ValueError, match="binary"):
        save_graph(tmp_path / "bad.npy", np.full((2, 2), 0.5))
    with pytest.raises(FileNotFoundError):
        load_graph(tmp_path / "missing.npy")


# --------------------------------------------------------------------------------------------------------------
# Through the trainer (records a 2-episode data set: ~10 s).
# --------------------------------------------------------------------------------------------------------------
def test_trainer_runs_causal_act_deterministically(tmp_path):
    from safetensors.torch import load_file

    from causal_act.data.record import RecordConfig, record_dataset
    from causal_act.training.trainer import TrainConfig, train

    from conftest import SMALL

    record_dataset(RecordConfig(scene="distractors", episodes=2, out=tmp_path / "ds", image_size=SMALL), progress=False)
    overrides = {"image_size": SMALL, "hidden_dim": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
                 "n_vae_encoder_layers": 1, "chunk_size": 20, "graph_granularity": "token"}

    def run(name):
        cfg = TrainConfig(data=tmp_path / "ds", out=tmp_path / name, policy="causal-act", overrides=overrides,
                          steps=4, val_every=2, ckpt_every=2, threads=1, channels_last=False)  # not timed
        summary = train(cfg, progress=False)
        return summary, load_file(tmp_path / name / "last" / "model.safetensors")

    (sa, wa), (sb, wb) = run("a"), run("b")
    assert np.isfinite(sa["best_val_loss"]) and sa["best_val_loss"] == sb["best_val_loss"]
    assert "network.graph_proj.weight" in wa and all(torch.equal(wa[k], wb[k]) for k in wa)
    model, config, _ = load_checkpoint(tmp_path / "a" / "best")
    # layer3: stride 16
    assert isinstance(model, CausalACTPolicy) and config.graph_shape() == config.feature_grid() == (3, 4)


# ----------------------------------------------------------------------------------------------------------
# Image-site graphs (graph_site="image") and keep-probability ranges (graph_p_max).
# ----------------------------------------------------------------------------------------------------------
# (granularity, the dropped bit, the pixels (rows, columns) it covers at 96 x 128: 3 x 4 cells of 32 x 32)
DROPPED_PATCHES = [("token", (1, 2), (slice(32, 64), slice(64, 96))),
                   ("grid:2x3", (1, 2), (slice(64, 96), slice(96, 128)))]  # block (1, 2): cell row 2, column 3


@pytest.mark.parametrize("granularity,bit,patch", DROPPED_PATCHES)
def test_image_site_graph_hides_dropped_patches_from_the_whole_model(granularity, bit, patch):
    # With graph_site="image", what lies in a dropped cell's patch of pixels must not change the actions at
    # all (the backbone's receptive field would otherwise carry it into the kept cells); at the feature site
    # (the paper's) it does, and with the cell kept it does.
    config = tiny_config(graph_granularity=granularity, graph_site="image", graph_encoding="add")
    policy = make_model(config).eval()
    feature_policy = make_model(config.replace(graph_site="features")).eval()  # the same weights
    batch = obs_only(make_batch(config, batch_size=1))
    changed = {**batch, OBS_IMAGE: batch[OBS_IMAGE].clone()}
    changed[OBS_IMAGE][:, :, patch[0], patch[1]] = 255 - changed[OBS_IMAGE][:, :, patch[0], patch[1]]
    g = policy.full_graph()
    g[bit] = 0
    assert torch.equal(policy.predict_chunk(batch, graph=g), policy.predict_chunk(changed, graph=g))
    assert not torch.allclose(feature_policy.predict_chunk(batch, graph=g),
                              feature_policy.predict_chunk(changed, graph=g))
    kept = policy.full_graph()
    assert not torch.allclose(policy.predict_chunk(batch, graph=kept), policy.predict_chunk(changed, graph=kept))


def test_a_patch_graph_keeps_the_rest_of_its_cell_and_sees_only_the_kept_patches():
    # One patch of a cell dropped: its pixels cannot reach the actions, its neighbour patch in the same cell can;
    # a patch graph that keeps whole cells computes exactly what the token graph of those cells computes.
    config = tiny_config(graph_granularity="patch:6x8", graph_site="image", graph_encoding="add")
    policy = make_model(config).eval()
    token_policy = make_model(config.replace(graph_granularity="token")).eval()  # the same weights
    batch = obs_only(make_batch(config, batch_size=1))
    g = policy.full_graph()
    g[3, 5] = 0  # the lower right patch of cell (1, 2)
    for (rows, cols), changes in (((slice(48, 64), slice(80, 96)), False), ((slice(32, 48), slice(64, 80)), True)):
        changed = {**batch, OBS_IMAGE: batch[OBS_IMAGE].clone()}
        changed[OBS_IMAGE][:, :, rows, cols] = 255 - changed[OBS_IMAGE][:, :, rows, cols]
        same = torch.equal(policy.predict_chunk(batch, graph=g), policy.predict_chunk(changed, graph=g))
        assert same is not changes
    cells = (np.random.default_rng(1).random((3, 4)) < 0.5).astype(np.float32)
    cells[0, 0] = 1
    fine = torch.from_numpy(refine_graph(cells, "patch:6x8", config.feature_shape()))
    torch.testing.assert_close(policy.predict_chunk(batch, graph=fine),
                               token_policy.predict_chunk(batch, graph=torch.from_numpy(cells)))


def test_image_site_needs_a_cell_granularity():
    for granularity in ("element", "channel"):
        with pytest.raises(ValueError, match="graph_site='image'"):
            tiny_config(graph_granularity=granularity, graph_site="image").validate()
    with pytest.raises(ValueError, match="needs graph_site='image'"):
        tiny_config(graph_granularity="patch:6x8", graph_site="features").validate()
    with pytest.raises(ValueError, match="graph_site"):
        tiny_config(graph_granularity="token", graph_site="pixels").validate()


def test_graph_p_max_draws_each_graphs_keep_probability_from_the_range():
    policy = CausalACTPolicy(tiny_config(graph_granularity="token", graph_p=0.2, graph_p_max=0.9,
                                         graph_sampling="per_sample"), load_backbone_weights=False)
    gen = torch.Generator().manual_seed(0)
    g = policy.sample_graph(4000, generator=gen)  # (4000, 3, 4)
    kept = g.mean(dim=(1, 2))
    assert g.shape == (4000, 3, 4)
    assert abs(kept.mean().item() - 0.55) < 0.02  # the range's mean
    assert kept.std().item() > 0.15  # per-graph probabilities spread over the range (fixed p: ~0.14 at 12 bits)
    assert policy.sample_graph(3, generator=gen, sampling="per_batch").shape == (3, 4)
    for bad in (0.2, 1.5, "x"):
        with pytest.raises(ValueError, match="graph_p_max"):
            tiny_config(graph_p=0.2, graph_p_max=bad).validate()



def test_an_anchored_graph_keeps_the_anchors_bits_in_every_training_graph_and_draws_the_rest():
    anchor = np.zeros((3, 4), dtype=np.uint8)
    anchor[1, 2] = anchor[0, 0] = 1
    cfg = tiny_config(graph_granularity="token", graph_sampling="per_sample", graph_p=0.0, graph_p_max=1.0,
                      graph_anchor=pack_graph(anchor))
    cfg.validate()
    np.testing.assert_array_equal(cfg.anchor_graph(), anchor)
    policy = CausalACTPolicy(cfg, load_backbone_weights=False)
    g = policy.sample_graph(4000, generator=torch.Generator().manual_seed(0))  # (4000, 3, 4)
    assert (g[:, 1, 2] == 1).all() and (g[:, 0, 0] == 1).all()
    rest = g[:, torch.from_numpy(anchor == 0)]  # (4000, 10)
    assert abs(rest.mean().item() - 0.5) < 0.02  # the other bits: keep probability uniform in [0, 1]
    assert (rest.sum(dim=1) == 0).float().mean().item() > 0.05  # g = the anchor itself is among the draws
    # Without an anchor the same generator draws the same random bits (the anchor only adds kept bits).
    plain = CausalACTPolicy(tiny_config(graph_granularity="token", graph_sampling="per_sample", graph_p=0.0,
                                        graph_p_max=1.0), load_backbone_weights=False)
    h = plain.sample_graph(4000, generator=torch.Generator().manual_seed(0))
    assert torch.equal(torch.maximum(h, torch.from_numpy(anchor).float()), g)
    with pytest.raises(ValueError, match="graph_anchor"):
        tiny_config(graph_granularity="token", graph_anchor=pack_graph(np.ones((2, 2), np.uint8))).validate()
    only = CausalACTPolicy(tiny_config(graph_granularity="token", graph_sampling="per_sample", graph_p=0.0,
                                       graph_anchor=pack_graph(anchor)), load_backbone_weights=False)
    assert (only.sample_graph(5) == torch.from_numpy(anchor).float()).all()  # graph_p = 0: the anchor itself

# ----------------------------------------------------------------------------------------------------------


def test_within_an_anchor_every_training_graph_is_a_random_part_of_it():
    anchor = np.zeros((3, 4), dtype=np.uint8)
    anchor[1, 2] = anchor[0, 0] = anchor[2, 3] = 1
    cfg = tiny_config(graph_granularity="token", graph_sampling="per_sample", graph_p=0.5, graph_p_max=1.0,
                      graph_anchor=pack_graph(anchor), graph_anchor_mode="within")
    cfg.validate()
    policy = CausalACTPolicy(cfg, load_backbone_weights=False)
    g = policy.sample_graph(4000, generator=torch.Generator().manual_seed(0))  # (4000, 3, 4)
    assert (g[:, torch.from_numpy(anchor == 0)] == 0).all()  # never a bit outside the anchor
    inside = g[:, torch.from_numpy(anchor == 1)]  # (4000, 3)
    assert abs(inside.mean().item() - 0.75) < 0.02  # each kept at a probability uniform in [0.5, 1]
    assert 0.2 < (inside.sum(dim=1) == 3).float().mean().item() < 0.6  # the whole anchor among the draws
    with pytest.raises(ValueError, match="graph_anchor_mode"):
        tiny_config(graph_granularity="token", graph_anchor_mode="within").validate()  # no anchor
    with pytest.raises(ValueError, match="graph_anchor_mode"):
        tiny_config(graph_granularity="token", graph_anchor=pack_graph(anchor), graph_anchor_mode="and").validate()
# Paired designs, fixed proposals and the lcb rule.
# ----------------------------------------------------------------------------------------------------------
def seed_dependent_reward(shape, needed, irrelevant_noise=0.0):
    """A task where each episode needs one of the `needed` bits (its seed says which, as the cube's pose says
    which cells it lies in) and the rest do nothing; episodes differ a lot in difficulty (a seed offset)."""
    def reward(pairs):
        out = []
        for g, episode in pairs:
            rng = np.random.default_rng([7, episode])
            cell = needed[rng.integers(len(needed))]
            offset = 300.0 * rng.standard_normal()  # how hard this seed is, shared by the graphs that run it
            noise = np.random.default_rng([8, episode, int(pack_graph(g).encode().hex(), 16) % 2**32])
            out.append(offset + 100.0 * float(g[cell]) + irrelevant_noise * noise.standard_normal())
        return out
    return reward


NEEDED = [(1, 1), (1, 2), (2, 1), (2, 2)]


def test_paired_search_with_the_lcb_rule_keeps_what_the_task_needs_and_drops_the_rest():
    shape = (4, 5)
    search = TargetedInterventionSearch(shape, graphs_per_iteration=4, keep_probability=0.5, rule="lcb:2")
    diag = search.run(seed_dependent_reward(shape, NEEDED, irrelevant_noise=5.0), iterations=60, batch=True)
    best = search.best_graph()
    assert all(best[c] == 1 for c in NEEDED)
    assert best.sum() <= len(NEEDED) + 1  # at most one bit kept by chance (2 s.e.: ~2% of the 16 others)
    # Each seed needs one of four bits, so an additive fit can explain about 1/4 of the within-seed variance
    # (each bit's average effect is a quarter of its effect on the seeds that need it): that, not 0.
    assert diag["episodes"] == 240 and 0.1 < diag["r2_loo"] < 0.3
    t = np.asarray(search.effects()["t"])
    assert min(t[c] for c in NEEDED) > 2 > np.median(np.delete(t.ravel(), [6, 7, 11, 12]))
    # The proposals are the fixed design's, not the fit's: about half the bits kept throughout.
    assert np.allclose(search.probabilities(), 0.5) and 0.4 < search.graphs().mean() < 0.6


def test_unpaired_authors_search_cannot_see_through_seed_difficulty():
    # The same task and budget, one graph per seed and 1[w > 0]: the seed offsets drown the effects.
    shape = (4, 5)
    search = TargetedInterventionSearch(shape, keep_probability=0.5)
    reward = seed_dependent_reward(shape, NEEDED, irrelevant_noise=5.0)
    diag = search.run(lambda g, e: reward([(g, e)])[0], iterations=240)
    assert diag["r2_loo"] < 0.1


def test_a_search_within_a_support_proposes_and_keeps_only_its_bits():
    # The coarse-to-fine search's second step: the support holds the needed bits and a few others; nothing
    # outside it is ever proposed or kept, and inside it the fit finds the needed bits as a search over all does.
    shape = (4, 5)
    support = np.zeros(shape, dtype=np.uint8)
    for c in NEEDED + [(0, 0), (3, 4)]:
        support[c] = 1
    search = TargetedInterventionSearch(shape, graphs_per_iteration=4, keep_probability=0.5, rule="lcb:2",
                                        support=support)
    search.run(seed_dependent_reward(shape, NEEDED, irrelevant_noise=5.0), iterations=60, batch=True)
    assert not (search.graphs() * (1 - support)).any()  # never outside the support
    assert 0.4 < search.graphs()[:, support.astype(bool)].mean() < 0.6  # inside it, the design's 0.5
    best = search.best_graph()
    assert all(best[c] == 1 for c in NEEDED) and best.sum() <= len(NEEDED) + 1 and not (best * (1 - support)).any()
    effects = search.effects()
    assert not np.asarray(effects["w"])[support == 0].any() and not np.asarray(effects["se"])[support == 0].any()
    assert search.settings()["support"] == pack_graph(support)
    np.testing.assert_array_equal(search.probabilities(), 0.5 * support)
    with pytest.raises(ValueError, match="support has shape"):
        TargetedInterventionSearch(shape, support=support[:3])
    with pytest.raises(ValueError, match="keeps no bit"):
        TargetedInterventionSearch(shape, support=np.zeros(shape))


def test_paired_search_resumes_from_its_trace_to_the_same_answer(tmp_path):
    shape = (3, 4)
    reward = seed_dependent_reward(shape, [(1, 1), (1, 2)], irrelevant_noise=5.0)
    settings = dict(graphs_per_iteration=3, episodes_per_iteration=2, keep_probability=0.5, rule="lcb:1.5", seed=4)
    whole = TargetedInterventionSearch(shape, **settings)
    whole.run(reward, iterations=12, batch=True)
    trace = tmp_path / "trace.jsonl"
    TargetedInterventionSearch(shape, **settings).run(reward, iterations=5, trace_path=trace, batch=True)
    resumed = TargetedInterventionSearch(shape, **settings)
    resumed.run(reward, iterations=12, trace_path=trace, batch=True)
    np.testing.assert_array_equal(resumed.w, whole.w)
    np.testing.assert_array_equal(resumed.best_graph(), whole.best_graph())
    assert json.loads(trace.read_text().splitlines()[0])["graphs_per_iteration"] == 3
    with pytest.raises(ValueError, match="rule"):
        TargetedInterventionSearch(shape, **{**settings, "rule": "lcb:2"}).run(reward, 12, trace, batch=True)


def test_search_options_are_validated():
    for bad in ("lcb", "lcb:-1", "lcb:x", "max"):
        with pytest.raises(ValueError, match="rule"):
            TargetedInterventionSearch((3,), rule=bad)
    for bad in (0, 1, 1.5):
        with pytest.raises(ValueError, match="keep_probability"):
            TargetedInterventionSearch((3,), keep_probability=bad)
    with pytest.raises(ValueError, match="graphs_per_iteration"):
        TargetedInterventionSearch((3,), graphs_per_iteration=0)
    with pytest.raises(ValueError, match="primal"):
        TargetedInterventionSearch((64, 8, 10), graphs_per_iteration=2)
    with pytest.raises(ValueError, match="record_paired"):
        TargetedInterventionSearch((3,), graphs_per_iteration=2).record(np.ones(3, np.uint8), 1.0)


@pytest.mark.parametrize("image_hw,cells_hw", [((120, 160), (8, 10)), ((480, 640), (15, 20)), ((96, 128), (3, 4))])
def test_pictures_map_pixels_to_cells_as_the_image_site_policy_blanks_them(image_hw, cells_hw):
    from causal_act.visualize.graphs import cells_to_image

    cells = torch.arange(cells_hw[0] * cells_hw[1], dtype=torch.float32).reshape(1, 1, *cells_hw)
    policy_map = torch.nn.functional.interpolate(cells, size=image_hw, mode="nearest")[0, 0].numpy()
    np.testing.assert_array_equal(cells_to_image(cells[0, 0].numpy(), image_hw, None), policy_map)


def test_paired_r2_is_cross_validated_by_seed_and_near_zero_without_signal():
    # Returns that do not depend on the graph: a held-out seed's deviations are not predictable, so the
    # leave-one-seed-out R^2 is about 0 or below, at few seeds (where a row-wise LOO that keeps the held-out
    # row in its group's mean says ~0.96) as at many.
    rng = np.random.default_rng(0)
    for iterations in (3, 60):
        search = TargetedInterventionSearch((8, 10), graphs_per_iteration=4, keep_probability=0.5, rule="lcb:2")
        diag = search.run(lambda pairs: [float(rng.normal(0.0, 100.0)) for _ in pairs], iterations=iterations,
                          batch=True)
        assert diag["r2_loo"] < 0.05


def test_several_seeds_a_graph_are_judged_on_the_graphs_means():
    # Each seed needs one of four bits (a graph x seed interaction): a bit's effect on every seed is a quarter of
    # its effect on the seeds that need it. Worked out before the run: graph variance 4 x 25^2 x 0.25 = 625 of a
    # within-seed 2,525 (100^2 x 0.25 + 5^2), so one episode can be explained to ~0.25 at most; a mean over 4
    # seeds keeps 625 against (2,525 - 625) / 4 of interaction: ~0.57.
    shape = (4, 5)
    search = TargetedInterventionSearch(shape, graphs_per_iteration=8, episodes_per_iteration=4,
                                        keep_probability=0.5, rule="lcb:2")
    diag = search.run(seed_dependent_reward(shape, NEEDED, irrelevant_noise=5.0), iterations=40, batch=True)
    assert diag["episodes"] == 40 * 8 * 4
    assert 0.1 < diag["r2_loo"] < 0.3
    assert 0.4 < diag["r2_loo_means"] < 0.7
    assert all(search.best_graph()[c] == 1 for c in NEEDED)
    # Without graph signal the held-out blocks' means are not predictable; with one episode a graph it is not defined.
    rng = np.random.default_rng(1)
    noise = TargetedInterventionSearch(shape, graphs_per_iteration=8, episodes_per_iteration=4, keep_probability=0.5)
    assert noise.run(lambda pairs: [float(rng.normal(0.0, 100.0)) for _ in pairs], iterations=20,
                     batch=True)["r2_loo_means"] < 0.05
    single = TargetedInterventionSearch(shape, graphs_per_iteration=4, keep_probability=0.5)
    assert single.run(seed_dependent_reward(shape, NEEDED, irrelevant_noise=5.0), iterations=5,
                      batch=True)["r2_loo_means"] is None
