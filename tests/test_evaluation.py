"""Evaluation: chunk playback and temporal ensembling, rollouts with resumable records, seed hygiene, the OOD log,
and the distractor sensitivity probe. Tiny random policies at 48x64, so every episode takes about a second."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch

from causal_act.cli.main import main
from causal_act.evaluation.evaluate import evaluate
from causal_act.evaluation.policy_runner import PolicyRunner
from causal_act.evaluation.sensitivity import sensitivity
from causal_act.evaluation.stats import wilson_interval
from causal_act.policies.act import ACTConfig, ACTPolicy
from causal_act.policies.checkpoint import CheckpointError, save_checkpoint
from causal_act.policies.keys import ACTION, OBS_CUBE_POSE, OBS_IMAGE, OBS_QPOS
from causal_act.policies.loaded import load_policy, resolve_checkpoint
from causal_act.sim.pipeline import ImagePipeline
from causal_act.utils.io import read_jsonl

from conftest import SMALL

torch.set_num_threads(1)  # the machine is shared; one thread per test process

TRAIN_SEEDS = [0, 1, 2]
EVAL = 300_000


# --------------------------------------------------------------------------------------------------------------
# PolicyRunner on stub policies with known outputs.
# --------------------------------------------------------------------------------------------------------------
class StubPolicy:
    """predict_chunk returns action[i] = 1000 * (query number) + 10 * (query step) ... see `value`."""

    def __init__(self, chunk_size: int, input_mode: str = "image", feature_shape=(4, 2, 2)):
        self.config = SimpleNamespace(chunk_size=chunk_size, input_mode=input_mode)
        self._feature_shape = feature_shape
        self.t = 0  # set by the test loop: the step the policy is queried at
        self.masks = []

    graph_mask = ACTPolicy.graph_mask  # the policy checks the graph (input mode, shape), as a real one does

    def feature_shape(self):
        return self._feature_shape

    def predict_chunk(self, batch, feature_mask=None):
        assert batch[OBS_QPOS].shape == (1, 14)
        self.masks.append(feature_mask)
        i = torch.arange(self.config.chunk_size, dtype=torch.float32)
        return (10.0 * self.t + i)[None, :, None].expand(1, -1, 14).clone()  # value of step t+i: 10 t + i


def run_steps(runner, policy, steps=400, image_fn=None):
    out = []
    for t in range(steps):
        policy.t = t
        out.append(runner.select_action(t, np.zeros(14), image_fn, np.zeros(7))[0])
    return np.array(out)


def test_chunk_playback_queries_once_per_chunk():
    policy = StubPolicy(chunk_size=100)
    renders = []
    runner = PolicyRunner(policy)
    actions = run_steps(runner, policy, image_fn=lambda: renders.append(1) or np.zeros((8, 8, 3), np.uint8))
    assert runner.num_queries == 400 // 100 and len(renders) == 4  # an image only per query
    t = np.arange(400)
    np.testing.assert_array_equal(actions, 10.0 * (t // 100 * 100) + t % 100)  # play the chunk through

    runner = PolicyRunner(policy, query_every=25)
    actions = run_steps(runner, policy, image_fn=lambda: np.zeros((8, 8, 3), np.uint8))
    assert runner.num_queries == 16
    np.testing.assert_array_equal(actions, 10.0 * (t // 25 * 25) + t % 25)  # the newest chunk wins

    runner.reset()  # a new episode starts at t = 0 again
    assert runner.num_queries == 0
    with pytest.raises(ValueError, match="query_every"):
        PolicyRunner(policy, query_every=101)


def test_blind_policy_never_renders():
    policy = StubPolicy(chunk_size=50, input_mode="blind")

    def no_render():
        raise AssertionError("a blind policy must not trigger a render")

    runner = PolicyRunner(policy)
    run_steps(runner, policy, steps=120, image_fn=no_render)
    assert runner.num_queries == 3


def test_temporal_ensemble_weights():
    chunk = 4
    policy = StubPolicy(chunk_size=chunk)
    runner = PolicyRunner(policy, temporal_ensemble=True)
    assert runner.query_every == 1
    actions = run_steps(runner, policy, steps=12, image_fn=lambda: np.zeros((8, 8, 3), np.uint8))
    assert runner.num_queries == 12
    for t, got in enumerate(actions):
        starts = list(range(max(0, t - chunk + 1), t + 1))  # queries that predicted step t, oldest first
        preds = np.array([10.0 * s + (t - s) for s in starts])
        w = np.exp(-0.01 * np.arange(len(starts)))  # i = 0 the oldest: the largest weight (ACT)
        assert got == pytest.approx(float((w * preds).sum() / w.sum()), rel=1e-6)
    assert actions[0] == 0.0  # a single prediction at t = 0


def test_graph_is_passed_as_feature_mask():
    policy = StubPolicy(chunk_size=10, feature_shape=(4, 2, 2))
    graph = np.ones((4, 2, 2), np.float32)
    graph[0] = 0
    runner = PolicyRunner(policy, graph=graph)
    run_steps(runner, policy, steps=10, image_fn=lambda: np.zeros((8, 8, 3), np.uint8))
    assert torch.equal(policy.masks[0], torch.from_numpy(graph))
    with pytest.raises(ValueError, match="does not broadcast"):
        PolicyRunner(policy, graph=np.ones((5, 2, 2)))
    with pytest.raises(ValueError, match="input_mode"):
        PolicyRunner(StubPolicy(10, input_mode="blind"), graph=graph)


# --------------------------------------------------------------------------------------------------------------
# Rollouts of a tiny random checkpoint.
# --------------------------------------------------------------------------------------------------------------
def tiny_config(**changes) -> ACTConfig:
    base = dict(image_size=SMALL, backbone_weights=None, backbone_init="scratch", norm="group_norm", hidden_dim=32,
                n_heads=4, dim_feedforward=64, n_encoder_layers=1, n_vae_encoder_layers=1, n_decoder_layers=1,
                chunk_size=100)
    base.update(changes)
    return ACTConfig(**base)


def make_checkpoint(directory, config: ACTConfig, seeds=TRAIN_SEEDS, pipeline: ImagePipeline | None = None):
    torch.manual_seed(0)
    model = ACTPolicy(config)
    # Start pose-like qpos statistics, small action std: a random policy that stays near its mean pose.
    stats = {OBS_QPOS: {"mean": torch.zeros(14), "std": torch.ones(14)},
             ACTION: {"mean": torch.zeros(14), "std": torch.full((14,), 0.05)},
             OBS_CUBE_POSE: {"mean": torch.tensor([0.1, 0.5, 0.02, 1, 0, 0, 0]), "std": torch.full((7,), 0.05)}}
    model.set_normalization(stats if config.input_mode == "oracle" else {k: stats[k] for k in (OBS_QPOS, ACTION)})
    pipeline = pipeline or ImagePipeline(config.image_size)
    extra = {"dataset": {"path": "data/fake", "scene": {"name": "distractors"}, "seeds": list(seeds),
                         "episodes": len(seeds), "image_pipeline": pipeline.to_dict()},
             "step": 7, "train_seed": 3}
    save_checkpoint(directory, model, extra=extra)
    return directory


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run folder with best/ and last/ checkpoints of a tiny random ACT."""
    run = tmp_path_factory.mktemp("run")
    make_checkpoint(run / "best", tiny_config())
    make_checkpoint(run / "last", tiny_config())
    return run


EPISODE_KEYS = {"seed", "max_reward", "return", "touched", "lifted", "transferred", "seconds"}


def test_evaluate_one_episode_then_resume(run_dir, tmp_path):
    out = tmp_path / "eval"
    s = evaluate(load_policy(run_dir), "distractors", [EVAL], out, videos=1, ood_log=None, progress=False)
    assert resolve_checkpoint(run_dir) == run_dir / "best"

    (rec,) = read_jsonl(out / "episodes.jsonl")
    assert EPISODE_KEYS <= set(rec) and rec["seed"] == EVAL and rec["queries"] == 4
    assert rec["touched"] == (rec["max_reward"] >= 1) and rec["transferred"] == (rec["max_reward"] == 4)
    assert (out / "videos" / f"seed_{EVAL}.mp4").stat().st_size > 1000

    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["n"] == s["n"] == 1 and on_disk["scene"]["name"] == "distractors"
    for key in ("touched", "lifted", "transferred"):
        k = int(rec[key])
        assert on_disk[key]["successes"] == k and on_disk[key]["rate"] == k
        assert on_disk[key]["wilson95"] == [round(v, 4) for v in wilson_interval(k, 1)]
    assert on_disk["policy_type"] == "act" and on_disk["backbone_init"] == "scratch" and on_disk["train_step"] == 7
    assert on_disk["query"] == {"mode": "chunk", "query_every": 100, "chunk_size": 100}
    assert on_disk["seeds"]["first"] == on_disk["seeds"]["last"] == EVAL
    assert on_disk["graph"] is None and on_disk["image_pipeline"]["image_size"] == list(SMALL)
    for key in ("eval_wall_seconds", "seconds_per_episode", "machine", "versions", "commit", "ckpt"):
        assert key in on_disk

    # Resume: the finished seed is skipped, only the new one runs.
    s2 = evaluate(load_policy(run_dir), "distractors", [EVAL, EVAL + 1], out, videos=0, ood_log=None, progress=False)
    assert s2["episodes_run_now"] == 1 and s2["episodes_resumed"] == 1 and s2["n"] == 2
    assert [r["seed"] for r in read_jsonl(out / "episodes.jsonl")] == [EVAL, EVAL + 1]

    # Another query mode is another evaluation: nothing is reused, and its summary would not replace this one's
    # without a word (issue 48): refused while summary.json is there.
    with pytest.raises(ValueError, match=r"holds an evaluation of other settings \(query: .*'query_every': 100"):
        evaluate(load_policy(run_dir), "distractors", [EVAL], out, query_every=50, videos=0, ood_log=None,
                 progress=False)
    (out / "summary.json").unlink()
    s3 = evaluate(load_policy(run_dir), "distractors", [EVAL], out, query_every=50, videos=0, ood_log=None,
                  progress=False)
    assert s3["episodes_run_now"] == 1 and s3["query"]["query_every"] == 50
    assert read_jsonl(out / "episodes.jsonl")[-1]["queries"] == 8


def test_graph_and_oracle(tmp_path):
    # A graph given as .npy reaches the model; an all-zero graph blanks the image features.
    ckpt = make_checkpoint(tmp_path / "ckpt", tiny_config())
    d, h, w = ACTPolicy(tiny_config()).feature_shape()
    np.save(tmp_path / "g.npy", np.zeros((d, h, w), np.float32))
    s = evaluate(load_policy(ckpt), "distractors", [EVAL], tmp_path / "e", graph=tmp_path / "g.npy", graph_name="zeros",
                 videos=0, ood_log=None, progress=False)
    assert s["graph"]["name"] == "zeros" and s["graph"]["kept_fraction"] == 0 and s["graph"]["shape"] == [d, h, w]
    with pytest.raises(ValueError, match="does not broadcast"):
        evaluate(load_policy(ckpt), "distractors", [EVAL], tmp_path / "e2", graph=np.ones((d + 1, h, w)), ood_log=None,
                 progress=False)

    oracle = make_checkpoint(tmp_path / "oracle", tiny_config(input_mode="oracle", chunk_size=50))
    s = evaluate(load_policy(oracle), "distractors", [EVAL], tmp_path / "o", videos=0, ood_log=None, progress=False)
    assert s["input_mode"] == "oracle" and s["n"] == 1


def test_seed_overlap_is_refused(run_dir, tmp_path, capsys):
    with pytest.raises(ValueError, match="used by the checkpoint's training data"):
        evaluate(load_policy(run_dir), "distractors", [1, 5], tmp_path, ood_log=None, progress=False)
    assert not (tmp_path / "episodes.jsonl").exists()
    # Dev seeds are allowed but flagged.
    evaluate(load_policy(run_dir), "distractors", [100_000], tmp_path, videos=0, ood_log=None, progress=False)
    assert "outside the final-eval range" in capsys.readouterr().err


def test_pipeline_mismatch_is_an_error(run_dir, tmp_path):
    with pytest.raises(ValueError, match=r"differs from the checkpoint's training pipeline.*image_size"):
        evaluate(load_policy(run_dir), "distractors", [EVAL], tmp_path, image_pipeline={"image_size": (96, 128)},
                 ood_log=None, progress=False)
    with pytest.raises(ValueError, match="quality"):
        evaluate(load_policy(run_dir), "distractors", [EVAL], tmp_path, image_pipeline=ImagePipeline(SMALL,
                 quality="full"),
                 ood_log=None, progress=False)


def test_ood_log_for_clean_only(run_dir, tmp_path):
    log = tmp_path / "ood_log.jsonl"
    evaluate(load_policy(run_dir), "clean", [EVAL], tmp_path / "c", videos=0, ood_log=log, why="unit test",
             progress=False)
    (line,) = read_jsonl(log)
    assert line["why"] == "unit test" and line["scene"] == "clean" and line["seeds"]["count"] == 1
    assert line["transferred"] in (0.0, 1.0) and line["out_dir"] == str(tmp_path / "c") and "time" in line
    evaluate(load_policy(run_dir), "distractors", [EVAL], tmp_path / "d", videos=0, ood_log=log, progress=False)
    assert len(read_jsonl(log)) == 1  # the training scene is not the test scene


def test_cli_eval_with_workers(run_dir, tmp_path):
    log = tmp_path / "ood.jsonl"
    argv = ["eval", "--ckpt", str(run_dir / "last"), "--scene", "clean", "--episodes", "2", "--workers", "2",
            "--videos", "0", "--seed-start", str(EVAL + 10), "--ood-log", str(log), "--temporal-ensemble",
            "--query-every", "50"]
    assert main(argv) == 0
    out = run_dir / "eval" / f"clean_{EVAL + 10}_2_te_q50"  # the default folder, under the run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["workers"] == 2 and summary["n"] == 2 and summary["query"]["mode"] == "temporal_ensemble"
    assert sorted(r["seed"] for r in read_jsonl(out / "episodes.jsonl")) == [EVAL + 10, EVAL + 11]
    assert read_jsonl(log)[0]["why"] == "unspecified"


def test_bad_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert main(["eval", "--ckpt", str(tmp_path / "nowhere"), "--scene", "clean", "--episodes", "1"]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    assert main(["eval", "--ckpt", str(broken), "--scene", "clean", "--episodes", "1", "--ood-log",
                 str(tmp_path / "log.jsonl")]) == 2
    assert "corrupt" in capsys.readouterr().err
    with pytest.raises(CheckpointError):
        evaluate(load_policy(broken), "clean", [EVAL], tmp_path / "x", ood_log=None, progress=False)


# --------------------------------------------------------------------------------------------------------------
# Sensitivity to the distractors on recorded states.
# --------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from causal_act.data.record import RecordConfig, record_dataset

    out = tmp_path_factory.mktemp("data") / "distractors"
    record_dataset(RecordConfig(scene="distractors", episodes=1, out=out, image_size=SMALL), progress=False)
    return out


def test_sensitivity(run_dir, recorded, tmp_path):
    s = sensitivity(load_policy(run_dir), recorded, tmp_path / "sens", every=100, progress=False)
    assert s["states"] == 4 and s["episodes"] == 1 and s["curve"]["t"] == [0, 100, 200, 300]
    for key in ("raw", "joints_rad", "gripper", "normalized"):
        assert all(math.isfinite(v) and v >= 0 for v in s[key].values())
    assert s["pixel_delta"]["mean"] > 0  # the distractors are in view
    assert s["raw"]["mean"] > 0  # a random policy does react to its image
    assert (tmp_path / "sens" / "sensitivity.png").stat().st_size > 1000
    assert json.loads((tmp_path / "sens" / "sensitivity.json").read_text())["states"] == 4

    # The CLI prints the headline numbers.
    assert main(["sensitivity", "--ckpt", str(run_dir), "--data", str(recorded), "--out", str(tmp_path / "cli"),
                 "--every", "200"]) == 0
    assert json.loads((tmp_path / "cli" / "sensitivity.json").read_text())["states"] == 2


def test_sensitivity_refuses_a_clean_dataset(run_dir, recorded, tmp_path):
    clean = tmp_path / "clean"
    clean.mkdir()
    src = next(recorded.glob("episode_*.hdf5"))
    (clean / src.name).write_bytes(src.read_bytes())
    with h5py.File(clean / src.name, "a") as f:  # the same episode, labelled as recorded in the clean scene
        scene = json.loads(f.attrs["scene"])
        f.attrs["scene"] = json.dumps({**scene, "name": "clean", "distractors": []})
    with pytest.raises(ValueError, match="already the clean scene"):
        sensitivity(load_policy(run_dir), clean, tmp_path / "s", progress=False)


def test_image_batch_key_is_uint8_chw(run_dir):
    # The runner feeds (1, 3, H, W) uint8, what ACTPolicy's preprocessing expects.
    from causal_act.policies.checkpoint import load_checkpoint

    model, _, _ = load_checkpoint(run_dir / "best")
    seen = {}
    original = model.predict_chunk

    def spy(batch, feature_mask=None):
        seen.update({k: (tuple(v.shape), v.dtype) for k, v in batch.items()})
        return original(batch, feature_mask)

    model.predict_chunk = spy
    PolicyRunner(model).select_action(0, np.zeros(14), lambda: np.zeros((*SMALL, 3), np.uint8))
    assert seen[OBS_IMAGE] == ((1, 3, *SMALL), torch.uint8) and seen[OBS_QPOS] == ((1, 14), torch.float32)
