"""The gymnasium environment on every scene."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import causal_act.sim  # noqa: F401  (registers the environment)
from causal_act.sim import ENV_ID, TransferCubeEnv
from causal_act.sim.env import area_downsample
from causal_act.sim.pipeline import ImagePipeline

from conftest import SMALL

SCENES = ["clean", "distractors", "randomized:0", "randomized:3", "randomized:6", "randomized:inf"]


@pytest.mark.parametrize("scene", SCENES)
def test_check_env(scene):
    env = gym.make(ENV_ID, scene=scene, image_size=SMALL)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs["qpos"].shape == (14,) and obs["qvel"].shape == (14,)
    assert obs["images"]["top"].shape == (*SMALL, 3) and obs["images"]["top"].dtype == np.uint8
    env.close()


def test_check_env_physical_and_scene_file(tmp_path):
    path = tmp_path / "s.json"
    path.write_text('{"name": "s", "distractors": [{"pos": [-0.2, 0.8], "color": [0, 1, 0]}]}')
    for env in (TransferCubeEnv("distractors", image_size=SMALL, physical=True),
                TransferCubeEnv(str(path), image_size=SMALL)):
        check_env(env, skip_render_check=True)
        env.close()


def test_default_image_is_the_papers_top_camera():
    env = TransferCubeEnv("clean")
    obs, _ = env.reset(seed=0)
    assert obs["images"]["top"].shape == (480, 640, 3)
    env.close()


@pytest.mark.parametrize("scene", ["distractors", "randomized:0"])
def test_same_seed_same_episode(scene):
    def run():
        env = TransferCubeEnv(scene, image_size=SMALL)
        obs, info = env.reset(seed=11)
        first = obs["images"]["top"].copy()
        rewards = []
        rng = np.random.default_rng(0)
        for _ in range(20):
            obs, r, *_ = env.step(env.action_space.sample() * 0 + obs["qpos"] + rng.normal(0, 0.01, 14))
            rewards.append(r)
        out = (first, info["cube_pose"], [d.pos for d in env.distractors], rewards, obs["qpos"])
        env.close()
        return out

    a, b = run(), run()
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2] and a[3] == b[3]
    np.testing.assert_array_equal(a[4], b[4])


def test_cube_pose_in_sampling_square_and_same_across_scenes():
    envs = [TransferCubeEnv(s, cameras=()) for s in ("clean", "distractors", "randomized:3")]
    poses = []
    for seed in range(30):
        p = [e.reset(seed=seed)[1]["cube_pose"] for e in envs]
        assert 0.0 <= p[0][0] <= 0.2 and 0.4 <= p[0][1] <= 0.6
        np.testing.assert_array_equal(p[0], p[1])
        np.testing.assert_array_equal(p[0], p[2])
        poses.append(p[0][:2])
    assert np.std(np.array(poses), axis=0).min() > 0.03  # really spread over the square


def test_randomized_scene_changes_with_seed():
    env = TransferCubeEnv("randomized:0", cameras=())
    layouts = {tuple(d.pos for d in (env.reset(seed=s), env.distractors)[1]) for s in range(10)}
    assert len(layouts) == 10


def test_timing_and_truncation():
    env = TransferCubeEnv("clean", cameras=())
    obs, _ = env.reset(seed=0)
    assert env.model.opt.timestep == pytest.approx(0.002)
    t0 = env.data.time
    for t in range(400):
        obs, r, term, trunc, info = env.step(obs["qpos"])
        assert trunc == (t == 399)
    assert env.data.time - t0 == pytest.approx(8.0)


def test_reward_flags_in_info():
    env = TransferCubeEnv("clean", cameras=())
    _, info = env.reset(seed=0)
    assert info["max_reward"] == 0 and not (info["touched"] or info["lifted"] or info["transferred"])


def test_image_pipeline_validation_and_area_downsample():
    with pytest.raises(ValueError, match="integer multiple"):
        ImagePipeline((100, 160), (240, 320))
    img = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3)
    small = area_downsample(img, 2)
    assert small.shape == (2, 2, 3)
    assert small[0, 0, 0] == np.floor(img[:2, :2, 0].mean() + 0.5)
    assert small[1, 1, 2] == np.floor(img[2:, 2:, 2].mean() + 0.5)


def test_full_quality_renders():
    env = TransferCubeEnv("distractors", image_size=SMALL, render_quality="full")
    obs, _ = env.reset(seed=0)
    assert obs["images"]["top"].std() > 1
    env.close()


@pytest.mark.filterwarnings("ignore:mujoco was imported before causal_act")
def test_missing_gl_libraries_give_one_clear_error(monkeypatch):
    from causal_act import _gl
    from causal_act.sim import rendering

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(_gl.ctypes.util, "find_library", lambda name: None)
    monkeypatch.setattr(rendering.sys, "platform", "linux")
    assert rendering.select_gl_backend() == "none"
    env = TransferCubeEnv("clean", cameras=())
    with pytest.raises(rendering.RenderingUnavailable, match="libegl1"):
        rendering.make_renderer(env.model, 48, 64)


def test_import_causal_act_registers_the_env_cheaply():
    """As gymnasium packages do: `import causal_act` registers the env, without torch, MuJoCo or a GL context;
    gym.make then imports the simulation and builds a working env."""
    code = (
        "import sys, gymnasium, causal_act\n"
        "assert causal_act.ENV_ID in gymnasium.envs.registry, 'not registered'\n"
        "heavy = sorted(m for m in ('torch', 'mujoco', 'causal_act.sim') if m in sys.modules)\n"
        "assert not heavy, heavy\n"
        "env = gymnasium.make(causal_act.ENV_ID, scene='clean', image_size=(24, 32))\n"
        "obs, info = env.reset(seed=0)\n"
        "assert obs['images']['top'].shape == (24, 32, 3) and env.spec.max_episode_steps == 400\n"
        "assert 'torch' not in sys.modules\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    from causal_act.sim import constants as C

    assert gym.spec(ENV_ID).max_episode_steps == C.EPISODE_STEPS
