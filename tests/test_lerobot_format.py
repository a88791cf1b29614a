"""LeRobotDataset v3 export and import without LeRobot: the round trip gives back the same arrays (frames within
the codec's error), resumes after a kill, and refuses datasets that do not fit with the field named.
bench/lerobot_format.py checks the same folders against LeRobot 0.4.4 itself."""

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from causal_act.cli.main import main
from causal_act.data import lerobot as L
from causal_act.data.hdf5 import DatasetError, Episode, read_episode, write_episode
from causal_act.data.training_set import load_demonstrations
from causal_act.training.trainer import TrainConfig, train

from conftest import SMALL

STEPS = (30, 24, 36)  # three short episodes of different lengths
MEAN_ABS_ERROR_MAX = 4.0  # AV1 at crf 30 on these smooth frames: ~1.5-3 grey levels a pixel, in 0..255
TINY = {"hidden_dim": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1, "n_vae_encoder_layers": 1,
        "chunk_size": 10}


def _episode(seed: int, steps: int) -> Episode:
    """A recording-like episode: smooth joint paths and frames of a gradient with a moving block."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, steps)[:, None]
    qpos = np.sin(t * rng.uniform(1, 3, 14) + rng.uniform(0, 1, 14))
    h, w = SMALL
    yy, xx = np.mgrid[0:h, 0:w]
    frames = np.zeros((steps, h, w, 3), np.uint8)
    for i in range(steps):
        frames[i, ..., 0] = xx * 3
        frames[i, ..., 1] = yy * 4
        frames[i, ..., 2] = 90
        x0, y0 = 3 * (i % 15), 5 + 3 * ((i // 15) % 8)  # a block 3 pixels further each frame
        frames[i, y0:y0 + 12, x0:x0 + 12] = (240, 240, 30)
    attrs = {"seed": seed, "success": True, "scene": {"name": "synthetic"}, "image_pipeline": {"image_size": [h, w]}}
    return Episode(qpos, np.gradient(qpos, axis=0) * 50, qpos + 0.01, {"top": frames}, attrs=attrs)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("recording")
    for i, steps in enumerate(STEPS):
        write_episode(out / f"episode_{i}.hdf5", _episode(i, steps))
    return out


@pytest.fixture(scope="module")
def exported(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "cube_transfer"
    summary = L.export_lerobot(recording, out, progress=False)
    assert summary.exported_now == len(STEPS)
    return out


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv(L.CACHE_ENV, str(tmp_path / "cache"))


def test_export_writes_the_v3_layout(exported):
    info = json.loads((exported / L.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50
    assert info["total_episodes"] == 3 and info["total_frames"] == sum(STEPS)
    features = info["features"]
    assert features[L.IMAGE_TOP]["dtype"] == "video" and features[L.IMAGE_TOP]["shape"] == [*SMALL, 3]
    assert features[L.IMAGE_TOP]["info"]["video.codec"] == "av1"
    assert features[L.STATE]["shape"] == features[L.VELOCITY]["shape"] == features[L.ACTION]["shape"] == [14]
    for rel in (L.STATS_PATH, L.TASKS_PATH, L.EPISODES_PATH.format(chunk_index=0, file_index=0),
                L.DATA_PATH.format(chunk_index=0, file_index=0),
                L.VIDEO_PATH.format(video_key=L.IMAGE_TOP, chunk_index=0, file_index=0)):
        assert (exported / rel).is_file(), rel
    tasks = pq.read_table(exported / L.TASKS_PATH).to_pandas()  # LeRobot reads it with pandas: task -> index
    assert tasks.loc[L.TASK, L.TASK_INDEX] == 0
    episodes = pq.read_table(exported / L.EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pylist()
    assert [e["length"] for e in episodes] == list(STEPS)
    assert [e["dataset_from_index"] for e in episodes] == [0, 30, 54]
    froms = [e[f"videos/{L.IMAGE_TOP}/from_timestamp"] for e in episodes]
    assert froms == pytest.approx([0.0, 30 / 50, 54 / 50])  # episodes back to back in one video file
    assert episodes[2]["tasks"] == [L.TASK]


def test_exported_frames_hold_the_recorded_arrays(recording, exported):
    table = pq.read_table(exported / L.DATA_PATH.format(chunk_index=0, file_index=0))
    assert pa.types.is_fixed_size_list(table.schema.field(L.STATE).type)
    state = np.stack(table.column(L.STATE).to_numpy(zero_copy_only=False))
    source = [read_episode(recording / f"episode_{i}.hdf5", load_images=False) for i in range(3)]
    np.testing.assert_array_equal(state, np.concatenate([e.qpos for e in source]).astype(np.float32))
    action = np.stack(table.column(L.ACTION).to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(action, np.concatenate([e.action for e in source]).astype(np.float32))
    assert table.column(L.INDEX).to_pylist() == list(range(sum(STEPS)))
    assert table.column(L.FRAME_INDEX).to_pylist()[30:33] == [0, 1, 2]
    np.testing.assert_allclose(table.column(L.TIMESTAMP).to_numpy()[30:33], [0, 0.02, 0.04], atol=1e-7)


def test_stats_are_lerobots(recording, exported):
    stats = json.loads((exported / L.STATS_PATH).read_text())
    source = [read_episode(recording / f"episode_{i}.hdf5") for i in range(3)]
    action = np.concatenate([e.action for e in source]).astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(stats[L.ACTION]["mean"], action.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats[L.ACTION]["std"], action.std(0), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(stats[L.ACTION]["min"], action.min(0), rtol=1e-6)
    assert stats[L.ACTION]["count"] == [sum(STEPS)]
    # quantiles come from 5000-bin histograms, aggregated as count-weighted means of the episodes' quantiles
    # (each episode's q50 lies within the 5000-bin histogram's bin of its 50% order statistic)
    def weighted(method):
        qs = [np.quantile(e.action.astype(np.float32), 0.5, axis=0, method=method) for e in source]
        return sum(q * n for q, n in zip(qs, STEPS)) / sum(STEPS)

    q50 = np.asarray(stats[L.ACTION]["q50"])
    assert np.all(q50 >= weighted("lower") - 1e-3) and np.all(q50 <= weighted("higher") + 1e-3)
    image = stats[L.IMAGE_TOP]
    assert np.asarray(image["mean"]).shape == (3, 1, 1) and image["count"] == [sum(STEPS)]
    frames = np.concatenate([e.images["top"] for e in source]).reshape(-1, 3) / 255.0
    np.testing.assert_allclose(np.asarray(image["mean"]).ravel(), frames.mean(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(image["std"]).ravel(), frames.std(0), rtol=1e-3)
    assert stats[L.EPISODE_INDEX]["max"] == [2]


def test_feature_stats_follow_lerobots_definitions():
    x = np.random.default_rng(0).normal(size=(1000, 3))
    s = L.feature_stats(x)
    np.testing.assert_allclose(s["std"], x.std(0), rtol=1e-9)
    np.testing.assert_allclose(s["q10"], np.quantile(x, 0.1, axis=0), atol=0.01)
    assert s["count"].tolist() == [1000]
    one = L.feature_stats(x[:1])  # a single frame: LeRobot's basic stats, quantiles = the mean
    np.testing.assert_array_equal(one["q99"], x[0])
    agg = L.aggregate_stats([{"a": L.feature_stats(x[:400])}, {"a": L.feature_stats(x[400:])}])["a"]
    np.testing.assert_allclose(agg["mean"], x.mean(0), rtol=1e-9)
    np.testing.assert_allclose(agg["std"], x.std(0), rtol=1e-9)


def test_round_trip_gives_back_the_recording(recording, exported):
    demos = load_demonstrations(exported)
    assert len(demos) == 3 and demos.image_shape == SMALL
    assert demos.seeds == [0, 1, 2]  # the recording's attributes come back from meta/causal_act.json
    for i in range(3):
        source = read_episode(recording / f"episode_{i}.hdf5")
        np.testing.assert_array_equal(demos.qpos[i], source.qpos.astype(np.float32))
        np.testing.assert_array_equal(demos.action[i], source.action.astype(np.float32))
        decoded = read_episode(demos.files[i])
        np.testing.assert_array_equal(decoded.qvel, source.qvel.astype(np.float32))
        error = np.abs(demos.images[i].astype(int) - source.images["top"].astype(int))
        assert error.mean() < MEAN_ABS_ERROR_MAX, (i, error.mean())
        # each frame is its own, not a neighbour's: the moving block is where it was recorded
        for t in (0, len(source.qpos) // 2, len(source.qpos) - 1):
            errors = [np.abs(demos.images[i][t].astype(int) - source.images["top"][u]).mean()
                      for u in range(len(source.qpos))]
            assert int(np.argmin(errors)) == t


def test_the_videos_are_decoded_once(exported):
    first = L.training_cache(exported, progress=False)
    stamp = (first / "episode_0.hdf5").stat().st_mtime_ns
    again = L.training_cache(exported, progress=False)
    assert again == first and (again / "episode_0.hdf5").stat().st_mtime_ns == stamp
    other = L.training_cache(exported, L.KeyMapping(velocity=None), progress=False)
    assert other != first  # another key mapping is another cache
    assert np.all(read_episode(other / "episode_0.hdf5", load_images=False).qvel == 0)


def test_export_resumes_after_a_kill_and_matches(recording, exported, tmp_path, monkeypatch):
    out = tmp_path / "resumed"
    real = L._export_episode
    calls = []

    def dying(path, *args):
        calls.append(path.name)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real(path, *args)

    monkeypatch.setattr(L, "_export_episode", dying)
    with pytest.raises(KeyboardInterrupt):
        L.export_lerobot(recording, out, progress=False)
    assert not out.exists()  # atomic: nothing under the final name
    assert (tmp_path / "resumed.episodes" / "episode_000000.json").exists()
    monkeypatch.setattr(L, "_export_episode", real)
    summary = L.export_lerobot(recording, out, progress=False)
    assert summary.exported_now == 2 and summary.episodes == 3  # episode 0 was kept
    assert not (tmp_path / "resumed.episodes").exists()
    for rel in (L.DATA_PATH.format(chunk_index=0, file_index=0), L.STATS_PATH):
        assert (out / rel).read_bytes() == (exported / rel).read_bytes(), rel
    assert L.export_lerobot(recording, out, progress=False).exported_now == 0  # up to date: nothing redone


def test_export_never_replaces_a_folder_it_did_not_write(recording, tmp_path):
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not a folder written by `causal-act export`"):
        L.export_lerobot(recording, other, progress=False)
    assert (other / "keep.txt").read_text() == "mine"


def _edit_info(root, change):
    info = json.loads((root / L.INFO_PATH).read_text())
    change(info)
    (root / L.INFO_PATH).write_text(json.dumps(info))


def test_a_dataset_that_does_not_fit_is_refused_naming_the_field(exported, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(exported, bad)
    _edit_info(bad, lambda i: i.update(fps=30))
    with pytest.raises(DatasetError, match=r"info.json: 'fps' is 30.*50"):
        load_demonstrations(bad)
    _edit_info(bad, lambda i: (i.update(fps=50), i["features"][L.STATE].update(shape=[6])))
    with pytest.raises(DatasetError, match=r"feature 'observation.state' has shape \[6\].*\[14\]"):
        load_demonstrations(bad)
    _edit_info(bad, lambda i: i.update(codebase_version="v2.1"))
    with pytest.raises(DatasetError, match="codebase_version is 'v2.1'"):
        load_demonstrations(bad)
    with pytest.raises(DatasetError, match="no feature 'observation.images.cam_high'.*--lerobot-keys image="):
        load_demonstrations(exported, lerobot_keys="image=observation.images.cam_high")
    with pytest.raises(ValueError, match="--lerobot-keys: expected NAME=FEATURE"):
        L.KeyMapping.parse("camera=observation.images.top")


def test_other_feature_names_are_read_through_the_key_mapping(exported, tmp_path):
    renamed = tmp_path / "renamed"
    shutil.copytree(exported, renamed)
    data = renamed / L.DATA_PATH.format(chunk_index=0, file_index=0)
    table = pq.read_table(data)
    pq.write_table(table.rename_columns(["observation.joints" if n == L.STATE else n for n in table.column_names]),
                   data)
    _edit_info(renamed, lambda i: i["features"].update({"observation.joints": i["features"].pop(L.STATE)}))
    with pytest.raises(DatasetError, match="no feature 'observation.state'.*--lerobot-keys state="):
        load_demonstrations(renamed)
    demos = load_demonstrations(renamed, lerobot_keys="state=observation.joints")
    np.testing.assert_array_equal(demos.qpos[1], load_demonstrations(exported).qpos[1])


def test_cli_export_and_train_on_the_lerobot_folder(recording, tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["export", "--data", str(recording), "--format", "lerobot", "--out", str(out)]) == 0
    assert "3 episodes, 90 frames" in capsys.readouterr().out
    assert main(["export", "--data", str(recording), "--out", str(out)]) == 0
    assert "up to date" in capsys.readouterr().out
    sets = [x for k, v in TINY.items() for x in ("--set", f"{k}={v}")]
    run = tmp_path / "run"
    assert main(["train", "--data", str(out), "--out", str(run), "--steps", "2", "--val-every", "1",
                 "--ckpt-every", "2", "--threads", "1", *sets]) == 0
    plan = json.loads((run / "run.json").read_text())
    assert plan["plan"]["image_size"] == list(SMALL)
    assert (run / "best" / "model.safetensors").is_file()


def test_train_refuses_a_mismatched_dataset_with_the_field_named(exported, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(exported, bad)
    _edit_info(bad, lambda i: i["features"][L.ACTION].update(shape=[7]))
    with pytest.raises(DatasetError, match="feature 'action' has shape"):
        train(TrainConfig(data=bad, out=tmp_path / "run", overrides=dict(TINY), steps=1), progress=False)
