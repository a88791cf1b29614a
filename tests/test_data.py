"""HDF5 demonstrations: round trip, exact re-rendering, resumable recording, clear errors."""

import json
import os

import h5py
import numpy as np
import pytest

from causal_act.data.hdf5 import DatasetError, Episode, episode_files, read_attrs, read_episode, write_episode
from causal_act.data.record import LOG_NAME, RecordConfig, record_dataset
from causal_act.sim import TransferCubeEnv
from causal_act.utils.io import TMP_SUFFIX

from conftest import SMALL


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    cfg = RecordConfig(scene="distractors", episodes=2, out=out, seed_start=40, image_size=SMALL)
    summary = record_dataset(cfg, progress=False)
    return cfg, summary


def _fake_episode(steps=5, h=8, w=10) -> Episode:
    rng = np.random.default_rng(0)
    return Episode(
        qpos=rng.normal(size=(steps, 14)), qvel=rng.normal(size=(steps, 14)), action=rng.normal(size=(steps, 14)),
        images={"top": rng.integers(0, 255, (steps, h, w, 3), dtype=np.uint8)},
        cube_pose=rng.normal(size=(steps, 7)), attrs={"seed": 3, "scene": {"name": "x"}, "success": True},
    )


def test_round_trip(tmp_path):
    ep = _fake_episode()
    write_episode(tmp_path / "episode_0.hdf5", ep)
    back = read_episode(tmp_path / "episode_0.hdf5")
    for key in ("qpos", "qvel", "action", "cube_pose"):
        np.testing.assert_array_equal(getattr(back, key), getattr(ep, key))
    np.testing.assert_array_equal(back.images["top"], ep.images["top"])
    assert back.attrs["seed"] == 3 and back.attrs["scene"] == {"name": "x"} and back.attrs["sim"]
    with h5py.File(tmp_path / "episode_0.hdf5") as f:  # ACT's layout, one lossless chunk per frame
        assert f["/observations/images/top"].chunks == (1, 8, 10, 3)
        assert f["/observations/images/top"].compression == "gzip"


def test_reads_an_act_sim_dataset(tmp_path):
    """ACT's own files: no attributes of ours, uncompressed images, maybe several cameras."""
    path = tmp_path / "episode_0.hdf5"
    with h5py.File(path, "w") as f:
        f.attrs["sim"] = True
        f.create_dataset("/observations/qpos", data=np.zeros((4, 14)))
        f.create_dataset("/observations/qvel", data=np.zeros((4, 14)))
        f.create_dataset("/observations/images/top", data=np.zeros((4, 6, 8, 3), np.uint8))
        f.create_dataset("/action", data=np.zeros((4, 14)))
    ep = read_episode(path)
    assert ep.num_steps == 4 and ep.images["top"].shape == (4, 6, 8, 3) and ep.cube_pose is None


def test_recording_writes_act_layout_with_metadata(recorded):
    cfg, summary = recorded
    assert summary.episodes == 2 and summary.success_rate == 1.0
    files = episode_files(cfg.out)
    assert [f.name for f in files] == ["episode_0.hdf5", "episode_1.hdf5"]
    ep = read_episode(files[0])
    assert ep.num_steps == 400 and ep.images["top"].shape == (400, *SMALL, 3)
    a = ep.attrs
    assert a["seed"] == 40 and a["success"] and a["max_reward"] == 4 and a["sim"]
    assert a["scene"]["name"] == "distractors" and len(a["distractors"]) == 6
    assert a["image_pipeline"] == {"image_size": list(SMALL), "render_size": list(SMALL), "quality": "fast",
                                   "downsample": "none"}
    assert "mujoco" in a["versions"]
    assert not list(cfg.out.glob(f"*{TMP_SUFFIX}"))


def test_environment_reproduces_recorded_frames(recorded):
    cfg, _ = recorded
    ep = read_episode(episode_files(cfg.out)[1])
    env = TransferCubeEnv("distractors", image_size=SMALL)
    env.reset(seed=ep.attrs["seed"])
    for t in (0, 150, 399):
        env.set_sim_state(ep.sim_qpos[t], ep.sim_qvel[t])
        np.testing.assert_array_equal(env.render_camera(), ep.images["top"][t])
    # and by replaying the recorded actions from the seed
    obs, _ = env.reset(seed=ep.attrs["seed"])
    for t in range(60):
        obs, *_ = env.step(ep.action[t])
    np.testing.assert_array_equal(obs["images"]["top"], ep.images["top"][60])
    env.close()


def test_area_downsampled_pipeline_is_reproduced(tmp_path):
    cfg = RecordConfig(scene="clean", episodes=1, out=tmp_path, image_size=(24, 32), render_size=SMALL)
    record_dataset(cfg, progress=False)
    ep = read_episode(episode_files(tmp_path)[0])
    assert ep.attrs["image_pipeline"]["downsample"] == "area"
    env = TransferCubeEnv("clean", image_size=(24, 32), render_size=SMALL)
    env.reset(seed=0)
    env.set_sim_state(ep.sim_qpos[200], ep.sim_qvel[200])
    np.testing.assert_array_equal(env.render_camera(), ep.images["top"][200])


def test_resume_after_interrupted_record(recorded, tmp_path):
    cfg, _ = recorded
    out = tmp_path / "resume"
    out.mkdir()
    # a finished episode from an earlier run, and the partial file a kill left behind
    keep = out / "episode_0.hdf5"
    keep.write_bytes((cfg.out / "episode_0.hdf5").read_bytes())
    (out / LOG_NAME).write_text(json.dumps({"seed": 40, "success": True}) + "\n{torn line")
    (out / f"episode_1.hdf5{TMP_SUFFIX}").write_bytes(b"half an episode")
    mtime = keep.stat().st_mtime_ns
    resumed = RecordConfig(scene="distractors", episodes=3, out=out, seed_start=40, image_size=SMALL)
    summary = record_dataset(resumed, progress=False)
    assert summary.episodes == 3 and summary.recorded_now == 2
    assert keep.stat().st_mtime_ns == mtime  # the finished episode was kept, not redone
    assert [f.name for f in episode_files(out)] == ["episode_0.hdf5", "episode_1.hdf5", "episode_2.hdf5"]
    assert [read_attrs(f)["seed"] for f in episode_files(out)] == [40, 41, 42]
    again = record_dataset(resumed, progress=False)
    assert again.recorded_now == 0


def test_resume_refuses_another_recipe(recorded):
    cfg, _ = recorded
    other = RecordConfig(scene="clean", episodes=2, out=cfg.out, seed_start=40, image_size=SMALL)
    with pytest.raises(DatasetError, match="scene"):
        record_dataset(other, progress=False)


def test_parallel_workers_match_serial(tmp_path, recorded):
    cfg, _ = recorded
    par = RecordConfig(scene="distractors", episodes=2, out=tmp_path, seed_start=40, image_size=SMALL, workers=2)
    record_dataset(par, progress=False)
    for name in ("episode_0.hdf5", "episode_1.hdf5"):
        a, b = read_episode(cfg.out / name), read_episode(tmp_path / name)
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.images["top"], b.images["top"])


def test_truncated_file_gives_clear_error(recorded, tmp_path):
    cfg, _ = recorded
    data = (cfg.out / "episode_0.hdf5").read_bytes()
    bad = tmp_path / "episode_0.hdf5"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=str(bad)):
        read_episode(bad)


def test_corrupt_file_gives_clear_error(tmp_path):
    bad = tmp_path / "episode_0.hdf5"
    bad.write_bytes(os.urandom(4096))
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        read_episode(bad)


def test_missing_key_and_shape_mismatch(tmp_path):
    ep = _fake_episode()
    path = tmp_path / "episode_0.hdf5"
    write_episode(path, ep)
    with h5py.File(path, "a") as f:
        del f["/action"]
    with pytest.raises(DatasetError, match=r"episode_0.hdf5: missing key '/action'"):
        read_episode(path)
    ep.qvel = np.zeros((5, 13))
    write_episode(path, ep)
    with pytest.raises(DatasetError, match=r"'/observations/qvel' has shape \(5, 13\)"):
        read_episode(path)
    with pytest.raises(DatasetError, match="missing key '/observations/images/front'"):
        write_episode(path, _fake_episode())
        read_episode(path, cameras=("front",))


def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        episode_files(tmp_path / "nope")
