"""Training: determinism, exact resume after a kill, checkpoints, clear errors."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from causal_act.data.hdf5 import DatasetError
from causal_act.data.record import RecordConfig, record_dataset
from causal_act.data.training_set import ChunkSampler, load_demonstrations, normalization_stats, split_episodes
from causal_act.policies import keys as K
from causal_act.training.trainer import TrainConfig, train

from conftest import SMALL

TINY = {"image_size": SMALL, "hidden_dim": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
        "n_vae_encoder_layers": 1, "chunk_size": 20}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("train_ds")
    record_dataset(RecordConfig(scene="distractors", episodes=2, out=out, image_size=SMALL), progress=False)
    return out


def _cfg(dataset, out, **kw):
    # The memory format is pinned: left to auto it is timed per run, and two runs compared here must not differ in
    # it (auto's own tests are below).
    base = dict(data=dataset, out=out, overrides=dict(TINY), steps=6, val_every=3, ckpt_every=3, threads=1,
                channels_last=False)
    base.update(kw)
    return TrainConfig(**base)


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_samples_pad_past_the_episode_end(dataset):
    demos = load_demonstrations(dataset)
    sampler = ChunkSampler(demos, [0], chunk_size=20)
    batch = sampler.batch([(0, 395), (0, 10)])
    assert batch[K.ACTION].shape == (2, 20, 14) and batch[K.OBS_IMAGE].shape == (2, 3, *SMALL)
    assert batch[K.ACTION_IS_PAD][0].tolist() == [False] * 5 + [True] * 15
    assert not batch[K.ACTION_IS_PAD][1].any()
    np.testing.assert_allclose(batch[K.ACTION][1].numpy(), demos.action[0][10:30])
    assert (batch[K.ACTION][0, 5:] == 0).all()


def test_sampled_images_come_in_the_models_memory_format(dataset):
    """A convolution follows its input's format: a contiguous model must get contiguous images, not HWC views."""
    demos = load_demonstrations(dataset)
    view = ChunkSampler(demos, [0], chunk_size=20).batch([(0, 3), (0, 7)])[K.OBS_IMAGE]
    copy = ChunkSampler(demos, [0], chunk_size=20, channels_last=False).batch([(0, 3), (0, 7)])[K.OBS_IMAGE]
    assert view.is_contiguous(memory_format=torch.channels_last) and not view.is_contiguous()
    assert copy.is_contiguous() and torch.equal(view, copy)


def test_split_and_stats():
    train_eps, val_eps = split_episodes(50)
    assert len(train_eps) == 40 and len(val_eps) == 10 and not set(train_eps) & set(val_eps)


def test_normalization_stats_from_training_episodes_only(dataset):
    demos = load_demonstrations(dataset)
    stats = normalization_stats(demos, [0])
    np.testing.assert_allclose(stats[K.OBS_QPOS]["mean"], demos.qpos[0].mean(0), rtol=1e-5, atol=1e-6)
    assert min(stats[K.ACTION]["std"]) >= 1e-2


def test_same_seed_same_run(dataset, tmp_path):
    train(_cfg(dataset, tmp_path / "a"), progress=False)
    train(_cfg(dataset, tmp_path / "b"), progress=False)
    assert [m.get("loss") for m in _metrics(tmp_path / "a")] == [m.get("loss") for m in _metrics(tmp_path / "b")]
    wa = load_file(tmp_path / "a" / "last" / "model.safetensors")
    wb = load_file(tmp_path / "b" / "last" / "model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert (tmp_path / "a" / "best" / "config.json").is_file()
    meta = json.loads((tmp_path / "a" / "best" / "config.json").read_text())
    assert meta["backbone_init"] == "scratch" and meta["extra"]["dataset"]["seeds"] == [0, 1]
    assert meta["extra"]["dataset"]["image_pipeline"]["image_size"] == list(SMALL)


def test_resume_after_kill_matches_uninterrupted(dataset, tmp_path, monkeypatch):
    straight = tmp_path / "straight"
    train(_cfg(dataset, straight), progress=False)

    killed = tmp_path / "killed"
    original = ChunkSampler.sample_indices
    calls = {"n": 0}

    def dying(self, batch_size, rng):
        calls["n"] += 1
        if calls["n"] == 5:  # in step 5, after the step-3 checkpoint
            raise KeyboardInterrupt
        return original(self, batch_size, rng)

    monkeypatch.setattr(ChunkSampler, "sample_indices", dying)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(dataset, killed), progress=False)
    monkeypatch.setattr(ChunkSampler, "sample_indices", original)
    state = json.loads((killed / "last" / "trainer_state.json").read_text())
    assert state["step"] == 3
    with pytest.raises(ValueError, match="--resume"):
        train(_cfg(dataset, killed), progress=False)
    train(_cfg(dataset, killed, resume=True), progress=False)

    a = load_file(straight / "last" / "model.safetensors")
    b = load_file(killed / "last" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a), "resumed weights differ from the uninterrupted run"
    oa = load_file(straight / "last" / "optimizer.safetensors")
    ob = load_file(killed / "last" / "optimizer.safetensors")
    assert all(torch.equal(oa[k], ob[k]) for k in oa)
    losses_straight = [m["loss"] for m in _metrics(straight) if "loss" in m]
    losses_resumed = [m["loss"] for m in _metrics(killed) if "loss" in m]
    assert losses_resumed[-1] == losses_straight[-1]


def test_dry_run_trains_nothing(dataset, tmp_path, capsys):
    plan = train(_cfg(dataset, tmp_path / "dry"), dry_run=True, progress=False)
    assert plan["parameters"] > 0 and plan["steps"] == 6 and plan["seconds_per_step"] > 0
    # Rounded to 0.01 min: a fast CPU's estimate of 6 tiny steps is 0.00, and correct.
    assert plan["estimated_minutes"] == pytest.approx(6 * plan["seconds_per_step"] / 60, abs=0.01)
    assert not (tmp_path / "dry" / "last").exists()
    printed = capsys.readouterr().out
    assert "seconds_per_step" in printed and "precision_reason" in printed
    assert plan["precision"] in ("fp32", "bf16") and plan["precision_reason"]


@pytest.mark.parametrize("speedup, expected", [(0.28, "fp32"), (1.1, "fp32"), (2.4, "bf16")])
def test_auto_precision_follows_the_measured_bf16_speedup(monkeypatch, speedup, expected):
    """On a CPU, auto picks bf16 only where the matmul probe finds it clearly faster (not from ISA flags)."""
    from causal_act.training import trainer

    monkeypatch.setattr(trainer.torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(trainer, "cpu_bf16_speedup", lambda: speedup)
    precision, why = trainer.resolve_precision("auto")
    assert precision == expected and f"{speedup:.2f}"[:3] in why
    assert trainer.resolve_precision("fp32") == ("fp32", "asked for")


@pytest.mark.parametrize("step, expected", [(0.8, "fp32"), (1.5, "bf16")])
def test_auto_precision_where_bf16_matmuls_are_fast_follows_the_runs_own_step(monkeypatch, step, expected):
    """A fast bf16 matmul (AMX: 7.6x fp32) does not make the training step fast (0.8x): the step decides."""
    from causal_act.training import trainer

    monkeypatch.setattr(trainer.torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(trainer, "cpu_bf16_speedup", lambda: 7.6)
    precision, why = trainer.resolve_precision("auto", step_speedup=lambda: step)
    assert precision == expected and f"step {'only ' if step < 1 else ''}{step:.2f}x" in why


@pytest.mark.parametrize("probe", ["bf16_step_speedup", "channels_last_step_speedup"])
def test_the_step_probes_time_the_runs_step_without_touching_its_random_streams(dataset, tmp_path, probe):
    from causal_act.training import trainer

    plan = trainer.Plan(_cfg(dataset, tmp_path / "probe", precision="fp32"))
    torch.manual_seed(7)
    expected = torch.rand(3)
    torch.manual_seed(7)
    ratio = getattr(trainer, probe)(plan, repeats=1)
    assert 0.0 < ratio < 100.0 and torch.equal(torch.rand(3), expected)


@pytest.mark.parametrize("speedup, expected", [(1.10, True), (0.98, True), (0.95, False)])
def test_auto_memory_format_follows_the_runs_own_step(monkeypatch, speedup, expected):
    """channels_last (1.08-1.13x on Xeons, 0.90-0.96x on an AVX2 EPYC) stays on unless contiguous is >= 1.03x."""
    from causal_act.training import trainer

    monkeypatch.setattr(trainer.torch.cuda, "is_available", lambda: False)
    channels_last, why = trainer.resolve_channels_last(None, step_speedup=lambda: speedup)
    assert channels_last is expected and "measured" in why
    assert trainer.resolve_channels_last(False, step_speedup=lambda: 2.0) == (False, "asked for")


def test_a_resumed_auto_run_keeps_the_memory_format_it_started_with(dataset, tmp_path, monkeypatch):
    from causal_act.training import trainer

    run = tmp_path / "run"
    monkeypatch.setattr(trainer, "channels_last_step_speedup", lambda plan: 1.5)  # measured: channels_last
    train(_cfg(dataset, run, steps=3, channels_last=None), progress=False)
    assert json.loads((run / "run.json").read_text())["plan"]["channels_last"] is True
    monkeypatch.setattr(trainer, "channels_last_step_speedup", lambda plan: 0.5)  # measured again: contiguous
    plan = trainer.Plan(_cfg(dataset, run, steps=6, resume=True, channels_last=None))
    assert plan.channels_last is True and "run.json" in plan.channels_last_reason
    assert trainer.Plan(_cfg(dataset, tmp_path / "new", channels_last=None)).channels_last is False
    assert trainer.Plan(_cfg(dataset, run, steps=6, resume=True, channels_last=False)).channels_last is False


def test_a_resumed_auto_run_keeps_the_precision_it_started_with(dataset, tmp_path, monkeypatch):
    from causal_act.training import trainer

    run = tmp_path / "run"
    # "auto" is decided by timing bf16 against fp32: fixed here, so that the test does not depend on the load.
    monkeypatch.setattr(trainer, "resolve_precision", lambda *a, **k: ("fp32", "measured"))
    train(_cfg(dataset, run, steps=3), progress=False)
    started = json.loads((run / "run.json").read_text())["plan"]["precision"]
    assert started == "fp32"
    other = "bf16"
    monkeypatch.setattr(trainer, "resolve_precision", lambda *a, **k: (other, "measured again"))
    plan = trainer.Plan(_cfg(dataset, run, steps=6, resume=True))
    assert plan.precision == started and "run.json" in plan.precision_reason
    assert trainer.Plan(_cfg(dataset, tmp_path / "new")).precision == other


def test_bf16_probe_measures_a_ratio():
    from causal_act.training.trainer import cpu_bf16_speedup

    ratio = cpu_bf16_speedup.__wrapped__(n=64, reps=2)
    assert 0.0 < ratio < 100.0


def test_blind_and_oracle_variants_train(dataset, tmp_path):
    for mode in ("blind", "oracle"):
        cfg = _cfg(dataset, tmp_path / mode, steps=2, val_every=2, ckpt_every=2,
                   overrides={**TINY, "input_mode": mode})
        summary = train(cfg, progress=False)
        assert np.isfinite(summary["best_val_loss"])


def test_oracle_without_cube_pose_is_a_clear_error(dataset, tmp_path):
    # A copy of the dataset whose episodes lack the true cube pose (as ACT's own files do).
    copy = tmp_path / "no_cube_pose"
    shutil.copytree(dataset, copy)
    for path in sorted(copy.glob("episode_*.hdf5")):
        with h5py.File(path, "r+") as f:
            del f["/observations/cube_pose"]
    cfg = _cfg(copy, tmp_path / "run", overrides={**TINY, "input_mode": "oracle"})
    with pytest.raises(DatasetError, match=rf"dataset {copy}.*'/observations/cube_pose'.*episode_0\.hdf5"):
        train(cfg, progress=False)
    assert not (tmp_path / "run" / "last").exists()


def test_image_size_mismatch_is_a_clear_error(dataset, tmp_path):
    cfg = _cfg(dataset, tmp_path / "x", overrides={**TINY, "image_size": (120, 160)})
    with pytest.raises(ValueError, match="--image-size 120x160"):
        train(cfg, progress=False)


def test_without_an_image_size_override_the_model_takes_the_datasets_size(dataset, tmp_path):
    overrides = {k: v for k, v in TINY.items() if k != "image_size"}
    desc = train(_cfg(dataset, tmp_path / "x", overrides=overrides), dry_run=True, progress=False)
    assert desc["image_size"] == list(SMALL)  # the cpu preset was chosen at 120x160; the dataset holds 48x64
    assert "the dataset's" in desc["image_size_source"] and "120x160" in desc["image_size_source"]


def test_unknown_option_is_a_clear_error(dataset, tmp_path):
    with pytest.raises(ValueError, match="hidden_dimm"):
        train(_cfg(dataset, tmp_path / "x", overrides={"hidden_dimm": 3}), progress=False)
    with pytest.raises(ValueError, match="precision"):
        _cfg(dataset, tmp_path / "x", precision="fp8")


IMAGE_SITE = {"graph_site": "image", "graph_granularity": "token", "graph_encoding": "add"}


def test_init_from_starts_causal_act_as_the_act_it_came_from(dataset, tmp_path):
    from causal_act.policies.checkpoint import load_checkpoint
    from causal_act.training.init_from import init_from_checkpoint

    train(_cfg(dataset, tmp_path / "act"), progress=False)
    act, _, _ = load_checkpoint(tmp_path / "act" / "last")
    sampler = ChunkSampler(load_demonstrations(dataset), [0], act.config.chunk_size)
    batch = sampler.batch(sampler.sample_indices(2, np.random.default_rng(0)))

    train(_cfg(dataset, tmp_path / "causal", policy="causal-act", overrides={**TINY, **IMAGE_SITE}, steps=3,
               init_from=tmp_path / "act" / "last"), progress=False)
    run = json.loads((tmp_path / "causal" / "run.json").read_text())
    assert run["init_from"]["path"] == str(tmp_path / "act" / "last") and run["init_from"]["step"] == 6
    assert run["init_from"]["zeroed"] == ["network.graph_proj.bias", "network.graph_proj.weight"]

    # At step 0 (before any fine-tuning step) the new model under the full graph is the ACT it came from.
    from causal_act.policies.factory import make_policy
    causal = make_policy("causal-act", load_checkpoint(tmp_path / "causal" / "last")[1])
    causal.set_normalization(act.get_normalization())
    init_from_checkpoint(causal, tmp_path / "act" / "last")
    causal.eval()
    with torch.no_grad():
        expected = act.predict_chunk(batch)
        got = causal.predict_chunk(batch, graph=causal.full_graph())
    assert torch.allclose(got, expected, atol=1e-5)

    # Causal-ACT from Causal-ACT with other training graphs (anchored at a graph, keep probability in [0, 1]): the
    # same network, so it starts from every one of its weights.
    from causal_act.policies.causal_act.graph import pack_graph
    anchor = pack_graph(np.eye(*causal.graph_shape(), dtype=np.uint8))
    train(_cfg(dataset, tmp_path / "anchored", policy="causal-act", steps=2, init_from=tmp_path / "causal" / "last",
               overrides={**TINY, **IMAGE_SITE, "graph_p": 0.0, "graph_p_max": 1.0, "graph_anchor": anchor,
                          "static_erasing": 0.5}),
          progress=False)
    run = json.loads((tmp_path / "anchored" / "run.json").read_text())
    assert run["init_from"]["zeroed"] == [] and run["policy_config"]["graph_anchor"] == anchor
    # ... with static-object erasing too (a training option): the objects found in its training episodes' frames
    # are recorded, and they are the training scene's still objects (its distractors), found again from the frames
    from causal_act.data.static_objects import find_static_objects
    assert run["policy_config"]["static_erasing"] == 0.5
    found = find_static_objects(load_demonstrations(dataset), run["dataset"]["train_episodes"])
    assert found.count > 0, found.count
    assert run["plan"]["static_objects"] == {"count": found.count, "pixels": found.sizes()}


def test_init_from_another_network_or_dataset_is_a_clear_error(dataset, tmp_path):
    from causal_act.training.init_from import InitFromMismatch

    train(_cfg(dataset, tmp_path / "act"), progress=False)
    wider = _cfg(dataset, tmp_path / "wide", policy="causal-act", overrides={**TINY, **IMAGE_SITE, "hidden_dim": 64},
                 init_from=tmp_path / "act" / "last")
    with pytest.raises(InitFromMismatch, match=r"--init-from .*hidden_dim 32 \(checkpoint\) vs 64"):
        train(wider, progress=False)
    assert not (tmp_path / "wide" / "last").exists()

    other = tmp_path / "other_ds"
    record_dataset(RecordConfig(scene="distractors", episodes=2, out=other, image_size=SMALL, seed_start=7),
                   progress=False)
    with pytest.raises(InitFromMismatch, match="normalization .* other episodes"):
        train(_cfg(other, tmp_path / "o", policy="causal-act", overrides={**TINY, **IMAGE_SITE},
                   init_from=tmp_path / "act" / "last"), progress=False)


def test_the_trainers_images_follow_the_chosen_format_on_a_cpu_and_stay_views_on_cuda(dataset, tmp_path, monkeypatch):
    from causal_act.training import trainer

    plan = trainer.Plan(_cfg(dataset, tmp_path / "fmt"))  # channels_last=False, on this CPU
    assert plan.sampler(plan.train_eps).channels_last is False and plan.sampler(plan.train_eps, True).channels_last
    monkeypatch.setattr(trainer.torch.cuda, "is_available", lambda: True)  # as before on CUDA: the frames' view
    assert plan.sampler(plan.train_eps).channels_last is True


def test_a_policy_without_images_does_not_time_memory_formats(dataset, tmp_path, monkeypatch):
    from causal_act.training import trainer

    monkeypatch.setattr(trainer, "channels_last_step_speedup", lambda plan: pytest.fail("timed without images"))
    plan = trainer.Plan(_cfg(dataset, tmp_path / "blind", overrides={**TINY, "input_mode": "blind"},
                             channels_last=None))
    assert plan.channels_last is False and "no images" in plan.channels_last_reason
