"""The step timing that bench/train_speed.py and `reproduce --dry-run` use (no timing asserted, only that it
measures what the trainer would run)."""

import torch

from causal_act.policies import keys as K
from causal_act.policies.factory import policy_config
from causal_act.training.speed import step_seconds, step_seconds_side_by_side, synthetic_batch


def test_synthetic_batch_has_the_configs_shapes():
    cfg = policy_config("act", "cpu")
    batch = synthetic_batch(cfg, 3)
    h, w = cfg.image_size
    assert batch[K.OBS_IMAGE].shape == (3, 3, h, w) and batch[K.OBS_IMAGE].dtype == torch.uint8
    assert batch[K.ACTION].shape == (3, cfg.chunk_size, 14) and not batch[K.ACTION_IS_PAD].any()


def test_a_step_is_timed_in_the_trainers_memory_format_here_and_in_worker_processes():
    cfg = policy_config("act", "cpu", {"batch_size": 2})
    here = step_seconds("act", cfg, steps=1)
    assert here["seconds"] > 0 and isinstance(here["channels_last"], bool) and here["device"] == "cpu"
    (spawned,) = step_seconds_side_by_side([("act", cfg, False)], jobs=1, threads=1, steps=1)
    assert spawned["seconds"] > 0 and spawned["device"] == "cpu"
