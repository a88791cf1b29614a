import os

import numpy as np
import pytest

os.environ.setdefault("TQDM_DISABLE", "1")

SMALL = (48, 64)  # image size for fast tests


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch at one thread (CAUSAL_ACT_TEST_THREADS) for a module's tests, restored after it: other jobs share the
    2 cores, and one thread avoids oversubscription stalls. Use: pytestmark = pytest.mark.usefixtures(...)."""
    import torch  # only the modules that use it pay for the import

    before = torch.get_num_threads()
    torch.set_num_threads(int(os.environ.get("CAUSAL_ACT_TEST_THREADS", "1")))
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def expert():
    from causal_act.expert.scripted import ScriptedExpert

    return ScriptedExpert()


def run_expert(env, expert, seed: int, on_step=None):
    """Roll the scripted expert out; returns (actions, robot qpos, rewards, final info)."""
    obs, info = env.reset(seed=seed)
    expert.reset(info["cube_pose"])
    actions, qpos, rewards = [], [], []
    for t in range(400):
        a = expert.select_action(t, env.cube_pose)
        obs, r, term, trunc, info = env.step(a)
        actions.append(a)
        qpos.append(obs["qpos"])
        rewards.append(r)
        if on_step is not None:
            on_step(env, t)
    return np.array(actions), np.array(qpos), np.array(rewards), info


def as_saved_before_the_checksums(meta: dict, weights: bool = True) -> dict:
    """A checkpoint's config.json as a checkpoint saved before the checksums had it: no 'config_sha256' (issue
    48) and, with `weights`, no 'weights_sha256' either, and the image normalization under its former name
    'image_pipeline' (renamed after the weights checksum came, so a config.json of today's name needs one)."""
    meta = {k: v for k, v in meta.items() if k != "config_sha256"}
    if weights:
        meta.pop("weights_sha256", None)
        meta["image_pipeline"] = meta.pop("image_normalization")
    return meta
