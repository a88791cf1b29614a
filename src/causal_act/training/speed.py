"""How long a training step of a policy configuration takes on this machine, without a dataset.

    step_seconds("act", policy_config("act", "cpu"))["seconds"]                     # this process, as it is
    step_seconds_side_by_side([("act", cfg, False), ...], jobs=2, threads=1)       # as `jobs` stages would

A step is what the trainer times: forward and loss, backward, AdamW, on a synthetic batch of the config's
shapes (uint8 images, as the dataset gives them), after two untimed warm-up steps; the figure is the median of
the timed steps. The memory format is the trainer's choice on a CPU (`trainer.resolve_channels_last`): both are
timed, interleaved, and the one the trainer would keep is reported. bench/train_speed.py compares variants with
the same functions; `causal-act reproduce --dry-run` plans the study with them.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import statistics
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

import torch

from causal_act.policies import keys as K
from causal_act.policies.factory import make_policy
from causal_act.training.optim import make_optimizer


def synthetic_batch(cfg, batch_size: int, device: str = "cpu") -> dict:
    """A training batch of ``cfg``'s shapes with random content (seeded): what the trainer's sampler gives."""
    g = torch.Generator().manual_seed(0)
    h, w = cfg.image_size
    batch = {
        K.OBS_QPOS: torch.randn(batch_size, cfg.state_dim, generator=g),  # (B, 14)
        K.OBS_IMAGE: torch.randint(0, 256, (batch_size, 3, h, w), generator=g, dtype=torch.uint8),  # (B, 3, H, W)
        K.ACTION: torch.randn(batch_size, cfg.chunk_size, cfg.action_dim, generator=g),  # (B, S, 14)
        K.ACTION_IS_PAD: torch.zeros(batch_size, cfg.chunk_size, dtype=torch.bool),  # (B, S)
    }
    return {k: v.to(device) for k, v in batch.items()}


def build_for_timing(policy: str, cfg, channels_last: bool, device: str = "cpu", seed: int = 0):
    """A fresh policy of ``cfg`` (from ``seed``) with unit normalisation, in training mode, ready to time."""
    torch.manual_seed(seed)
    model = make_policy(policy, cfg)
    stats = {K.OBS_QPOS: {"mean": [0.0] * cfg.state_dim, "std": [1.0] * cfg.state_dim},
             K.ACTION: {"mean": [0.0] * cfg.action_dim, "std": [1.0] * cfg.action_dim}}
    model.set_normalization(stats)
    model = model.to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model.train()


def time_interleaved(variants: dict, batch, steps: int, batches: dict | None = None) -> dict[str, float]:
    """Median seconds of an optimizer step for each variant ``name: (model, bf16, loss_fn)``, the variants taking
    their steps in turn (step i of every variant before step i + 1 of any), so that all see the same load on the
    machine; two untimed warm-up steps each. ``batches`` (name: batch) overrides ``batch`` for a variant."""
    opts = {name: make_optimizer(model) for name, (model, _, _) in variants.items()}
    times = {name: [] for name in variants}
    for i in range(steps + 2):
        for name, (model, bf16, loss_fn) in variants.items():
            b = (batches or {}).get(name, batch)
            device = next(model.parameters()).device.type
            torch.manual_seed(i)
            start = time.perf_counter()
            with torch.autocast(device, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext():
                loss, _ = (loss_fn or model.compute_loss)(b)
            opts[name].zero_grad(set_to_none=True)
            loss.backward()
            opts[name].step()
            if device == "cuda":
                torch.cuda.synchronize()
            if i >= 2:
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def step_seconds(policy: str, cfg, steps: int = 4, bf16: bool = False) -> dict:
    """{"seconds": median step, "channels_last": the trainer's choice} for ``cfg`` in this process (its threads).
    On CUDA only the contiguous model is timed (the trainer's choice there)."""
    from causal_act.training.trainer import CONTIGUOUS_MIN_SPEEDUP  # the trainer's rule, one place

    device = "cuda" if torch.cuda.is_available() else "cpu"
    formats = (False,) if device == "cuda" else (False, True)
    variants = {cl: (build_for_timing(policy, cfg, cl, device), bf16, None) for cl in formats}
    batches = {cl: _in_format(synthetic_batch(cfg, cfg.batch_size, device), cl) for cl in formats}
    t = time_interleaved(variants, None, steps, batches=batches)
    channels_last = device == "cpu" and t[False] / t[True] < CONTIGUOUS_MIN_SPEEDUP
    return {"seconds": t[channels_last], "channels_last": channels_last, "device": device}


def _in_format(batch: dict, channels_last: bool) -> dict:
    if channels_last:
        batch = {**batch, K.OBS_IMAGE: batch[K.OBS_IMAGE].contiguous(memory_format=torch.channels_last)}
    return batch


def _worker(configs: list[tuple[str, dict, bool]], threads: int, steps: int, start) -> list[dict]:
    torch.set_num_threads(threads)
    from causal_act.policies.factory import policy_config_class

    if start is not None:
        start.wait()  # every worker starts timing at once, as stages would share the machine
    return [step_seconds(policy, policy_config_class(policy).from_dict(cfg), steps, bf16)
            for policy, cfg, bf16 in configs]


def step_seconds_side_by_side(configs: Sequence[tuple[str, object, bool]], jobs: int, threads: int,
                              steps: int = 4, env: dict | None = None) -> list[dict]:
    """`step_seconds` of each ``(policy, config, bf16)`` as ``jobs`` stages of ``threads`` threads would see it:
    ``jobs`` spawned processes (environment ``env`` added) time every configuration at once, and each
    configuration's figure is the median over them. One process of this interpreter's threads for jobs = 1."""
    payload = [(policy, cfg.to_dict(), bf16) for policy, cfg, bf16 in configs]
    saved = {k: os.environ.get(k) for k in (env or {})}
    os.environ.update(env or {})  # read by the workers' OpenMP when they import torch
    try:
        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
            barrier = manager.Barrier(jobs) if jobs > 1 else None
            results = [f.result() for f in [pool.submit(_worker, payload, threads, steps, barrier)
                                            for _ in range(jobs)]]
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    out = []
    for i in range(len(payload)):
        per_job = [r[i] for r in results]
        out.append({"seconds": statistics.median(r["seconds"] for r in per_job),
                    "channels_last": per_job[0]["channels_last"], "device": per_job[0]["device"]})
    return out
