"""Train a policy on recorded demonstrations.

One loop for every device: Hugging Face accelerate places the model, runs DDP when launched with
``accelerate launch`` (each process samples its own batch, so the effective batch is batch x processes), and
applies bf16 autocast when asked. Checkpoints are safetensors + JSON: RUN/best (lowest validation loss),
RUN/last (with optimizer and RNG state: ``--resume`` continues from it exactly), RUN/snapshots/step_N.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from accelerate import Accelerator
from torch import nn
from tqdm import tqdm

from causal_act.data.erasing import ImageErasing
from causal_act.data.static_objects import find_static_objects
from causal_act.data.training_set import (
    ChunkSampler,
    load_demonstrations,
    normalization_stats,
    require_cube_pose,
    split_episodes,
)
from causal_act.policies.checkpoint import WEIGHTS_SHA256, load_checkpoint, read_checkpoint_metadata, save_checkpoint
from causal_act.policies.factory import make_policy, policy_config
from causal_act.training.init_from import init_from_checkpoint
from causal_act.training.optim import make_optimizer
from causal_act.training.presets import Schedule, schedule_preset
from causal_act.training.resume import check_resume_matches
from causal_act.training.state import load_training_state, save_training_state
from causal_act.utils.cpu_share import ThreadGovernor, initial_thread_choice
from causal_act.utils.io import append_jsonl, atomic_dir, read_jsonl, recover_dir, rewrite_jsonl, write_json_atomic
from causal_act.utils.provenance import git_commit, machine_info, package_versions

log = logging.getLogger(__name__)
PRECISIONS = ("auto", "fp32", "bf16")


@dataclass
class TrainConfig:
    data: Path
    out: Path
    policy: str = "act"
    preset: str = "cpu"
    seed: int = 0
    overrides: dict = field(default_factory=dict)  # policy config fields, e.g. {"input_mode": "blind"}
    steps: int | None = None  # override the preset's training length
    precision: str = "auto"  # auto: bf16 where it is known (CUDA) or measured (CPU probe) to be faster, else fp32
    channels_last: bool | None = None  # None: measured on a CPU (this run's step both ways), off on CUDA
    threads: int | None = None  # torch CPU threads; None: what the machine gives, watched (utils/cpu_share.py)
    val_every: int | None = None
    ckpt_every: int | None = None
    snapshot_steps: tuple[int, ...] | None = None  # override the preset's snapshot steps (learning curves)
    resume: bool = False
    lerobot_keys: str | None = None  # a LeRobot dataset's features, e.g. "image=observation.images.cam_high"
    init_from: Path | None = None  # a checkpoint whose weights the training starts from (training/init_from.py)

    def __post_init__(self):
        self.data, self.out = Path(self.data), Path(self.out)
        self.init_from = Path(self.init_from) if self.init_from is not None else None
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got '{self.precision}'")


def resolve_precision(precision: str, step_speedup: Callable[[], float] | None = None) -> tuple[str, str]:
    """(precision, why): "auto" becomes bf16 only where bf16 is known or measured to be faster than fp32.

    On a CPU, a matmul probe first: without AVX-512-BF16 or AMX a bf16 matmul is emulated and slower, so fp32.
    Where it passes, ``step_speedup`` (this run's own training step timed both ways) decides: a fast bf16 matmul
    does not make the step fast (AMX: matmul 7.6x fp32, the cpu preset's step 0.8x, bench/results/
    train_speed_cpu_amx.json). Without ``step_speedup`` the matmul probe decides alone.
    """
    if precision != "auto":
        return precision, "asked for"
    if torch.cuda.is_available():
        if torch.cuda.is_bf16_supported():
            return "bf16", "CUDA device with bf16 support"
        return "fp32", "CUDA device without bf16 support"
    ratio = cpu_bf16_speedup()
    if ratio < BF16_MIN_SPEEDUP:
        return "fp32", (f"bf16 matmul measured {ratio:.2f}x the speed of fp32 on this CPU "
                        f"(bf16 needs >= {BF16_MIN_SPEEDUP}x)")
    if step_speedup is None:
        return "bf16", f"bf16 matmul measured {ratio:.1f}x faster than fp32 on this CPU"
    step = step_speedup()
    if step >= BF16_MIN_STEP_SPEEDUP:
        return "bf16", f"bf16 matmul {ratio:.1f}x and this run's training step {step:.2f}x faster than fp32 here"
    return "fp32", (f"bf16 matmul measured {ratio:.1f}x faster than fp32 on this CPU, but this run's training "
                    f"step only {step:.2f}x (bf16 needs >= {BF16_MIN_STEP_SPEEDUP}x)")


BF16_MIN_SPEEDUP = 1.3  # below this the autocast casts eat the gain
BF16_MIN_STEP_SPEEDUP = 1.15  # bf16 changes the numerics: only worth it for a clear gain of the whole step


@functools.lru_cache(maxsize=1)
def cpu_bf16_speedup(n: int = 512, reps: int = 8) -> float:
    """bf16 over fp32 matmul throughput on this CPU (a probe of about 0.1 s, cached per process)."""
    def rate(dtype: torch.dtype) -> float:
        a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
        a @ b  # warm-up (kernel selection, oneDNN primitive cache)
        best = math.inf
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(reps):
                a @ b
            best = min(best, time.perf_counter() - start)
        return 1.0 / best

    return rate(torch.bfloat16) / rate(torch.float32)


class LossModule(nn.Module):
    """forward(batch) -> (loss, metrics): lets DDP see the loss computation as the wrapped forward. In training
    mode the batch's images are erased first (`erasing`, the config's `data.erasing.ImageErasing`, if any)."""

    def __init__(self, policy: nn.Module, erasing: ImageErasing | None = None):
        super().__init__()
        self.policy = policy
        self.erasing = erasing

    def forward(self, batch):
        if self.training and self.erasing is not None:
            batch = self.erasing(batch, self.policy)
        return self.policy.compute_loss(batch)


def _config_for_dataset(cfg: TrainConfig, data_size: tuple[int, int]):
    """(policy config, where its image size came from). Like LeRobot's features, the image size is the dataset's:
    a model trains on the frames that were recorded. Only an explicit ``image_size`` override pins another size,
    and then the dataset must have it."""
    preset_config = policy_config(cfg.policy, cfg.preset, cfg.overrides)
    if preset_config.input_mode != "image":
        return preset_config, "not used"
    size = tuple(preset_config.image_size)
    if "image_size" in cfg.overrides:
        if data_size != size:
            raise ValueError(
                f"dataset {cfg.data} stores {data_size[0]}x{data_size[1]} images but image_size={size[0]}x{size[1]} "
                f"was asked for: record the data with --image-size {size[0]}x{size[1]}, or drop the override to "
                f"train on the dataset's size")
        return preset_config, "asked for"
    if data_size == size:
        return preset_config, f"the dataset's (= preset '{cfg.preset}')"
    config = policy_config(cfg.policy, cfg.preset, {**cfg.overrides, "image_size": data_size})
    return config, (f"the dataset's; preset '{cfg.preset}' was chosen at {size[0]}x{size[1]} "
                    f"(`record --preset {cfg.preset}` records that size)")


class Plan:
    """Everything a run will do, computed before any training (``--dry-run`` prints it)."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.demos = load_demonstrations(cfg.data, lerobot_keys=cfg.lerobot_keys)
        self.train_eps, self.val_eps = split_episodes(len(self.demos))
        self.policy_config, self.image_size_source = _config_for_dataset(cfg, tuple(self.demos.image_shape))
        pc = self.policy_config
        if pc.input_mode == "oracle":
            require_cube_pose(self.demos)  # before the model: set_normalization would only say KeyError
        sched = schedule_preset(cfg.preset)
        changes = {k: v for k, v in (("steps", cfg.steps), ("val_every", cfg.val_every),
                                     ("ckpt_every", cfg.ckpt_every),
                                     ("snapshot_steps", cfg.snapshot_steps)) if v is not None}
        self.schedule = Schedule(**{**sched.to_dict(), **changes})
        self.total_steps = self.schedule.total_steps(len(self.train_eps), pc.batch_size)
        self.stats = normalization_stats(self.demos, self.train_eps)
        # the static objects erasing and pasting use, found in the training episodes' frames (the same on resume)
        self.static_objects = find_static_objects(self.demos, self.train_eps) \
            if getattr(pc, "static_erasing", 0) or getattr(pc, "static_paste", 0) else None
        self.erasing = ImageErasing.for_policy(pc, self.static_objects)  # of the training images (LossModule)
        # A run keeps the memory format and precision it started with: "auto" is not measured again on resume
        # (another choice would change the arithmetic, and the bit-exact resume with it).
        started = _started_plan(cfg)
        if cfg.channels_last is None and "channels_last" in started:
            self.channels_last = started["channels_last"]
            self.channels_last_reason = f"the memory format the run started with ({cfg.out}/run.json)"
        elif cfg.channels_last is None and pc.input_mode != "image":  # no image convolutions: nothing to time
            self.channels_last, self.channels_last_reason = False, f"input_mode {pc.input_mode!r} reads no images"
        else:
            self.channels_last, self.channels_last_reason = resolve_channels_last(
                cfg.channels_last, step_speedup=lambda: channels_last_step_speedup(self))
        if cfg.precision == "auto" and "precision" in started:
            self.precision, self.precision_reason = started["precision"], \
                f"the precision the run started with ({cfg.out}/run.json)"
        else:
            self.precision, self.precision_reason = resolve_precision(
                cfg.precision, step_speedup=lambda: bf16_step_speedup(self))

    def sampler(self, episodes: list[int], channels_last: bool | None = None) -> ChunkSampler:
        """Chunks of ``episodes`` (training or validation) with what this policy reads, images in the run's memory
        format (or ``channels_last`` where given). On CUDA the images stay the frames' channels_last view, as
        they always were there (so cuDNN keeps running channels_last convolutions; not measured otherwise)."""
        pc = self.policy_config
        if channels_last is None:
            channels_last = self.channels_last or torch.cuda.is_available()
        return ChunkSampler(self.demos, episodes, pc.chunk_size, use_images=pc.input_mode == "image",
                            use_cube_pose=pc.input_mode == "oracle", channels_last=channels_last)

    def dataset_info(self) -> dict:
        return {"path": str(self.cfg.data), "scene": self.demos.scene, "seeds": self.demos.seeds,
                "episodes": len(self.demos), "train_episodes": self.train_eps, "val_episodes": self.val_eps,
                "image_pipeline": self.demos.image_pipeline}

    def describe(self) -> dict:
        pc = self.policy_config
        return {
            "policy": self.cfg.policy, "preset": self.cfg.preset, "seed": self.cfg.seed,
            "data": str(self.cfg.data), "episodes": len(self.demos),
            "train_val_episodes": [len(self.train_eps), len(self.val_eps)],
            "steps": self.total_steps, "batch_size": pc.batch_size,
            "epochs_equivalent": round(self.total_steps / math.ceil(len(self.train_eps) / pc.batch_size), 1),
            "image_size": list(pc.image_size), "image_size_source": self.image_size_source,
            "precision": self.precision, "precision_reason": self.precision_reason,
            "channels_last": self.channels_last, "channels_last_reason": self.channels_last_reason,
            "schedule": self.schedule.to_dict(),
            **({"static_objects": {"count": self.static_objects.count, "pixels": self.static_objects.sizes()}}
               if self.static_objects is not None else {}),
            **({"init_from": str(self.cfg.init_from)} if self.cfg.init_from is not None else {}),
        }


def _build(plan: Plan, seed: int, channels_last: bool | None = None):
    """The run's model from ``seed``, in the plan's memory format (or ``channels_last`` where given)."""
    torch.manual_seed(seed)
    model = make_policy(plan.cfg.policy, plan.policy_config)
    model.set_normalization(plan.stats)
    if plan.channels_last if channels_last is None else channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model


def _started_plan(cfg: TrainConfig) -> dict:
    """The plan a run to be resumed started with (its run.json), or {} for a new run."""
    if not cfg.resume:
        return {}
    try:
        return json.loads((cfg.out / "run.json").read_text())["plan"]
    except (OSError, ValueError, KeyError):
        return {}


CONTIGUOUS_MIN_SPEEDUP = 1.03  # channels_last stays on unless the contiguous step is clearly faster


def resolve_channels_last(asked: bool | None, step_speedup: Callable[[], float]) -> tuple[bool, str]:
    """(channels_last, why): None is measured on a CPU. channels_last made the cpu step 1.08-1.13x faster on Xeons
    (bench/results/train_speed_cpu_amx.json) and 0.90-0.96x as fast on an AMD EPYC with AVX2 (docs/benchmarks.md):
    which one wins depends on the CPU's convolution kernels, so the run's own step decides. Off on CUDA."""
    if asked is not None:
        return asked, "asked for"
    if torch.cuda.is_available():
        return False, "CUDA device"
    speedup = step_speedup()
    if speedup >= 1.0 / CONTIGUOUS_MIN_SPEEDUP:
        return True, f"this run's training step measured {speedup:.2f}x as fast in channels_last as contiguous here"
    return False, (f"this run's training step measured {1.0 / speedup:.2f}x as fast contiguous as in channels_last "
                   f"here (contiguous needs >= {CONTIGUOUS_MIN_SPEEDUP}x)")


def _step_times(plan: Plan, variants: dict[str, tuple[bool, bool]], repeats: int) -> dict[str, float]:
    """Fastest time of this run's own training step (forward and backward on one real batch, throwaway models
    from one seed) under each variant ``name: (channels_last, bf16 autocast)``, variants interleaved, fastest of
    ``repeats`` after a warm-up round; the training's random streams are left as they were."""
    with torch.random.fork_rng(devices=[]):
        models = {name: _build(plan, seed=0, channels_last=cl).train() for name, (cl, _) in variants.items()}
        indices = plan.sampler(plan.train_eps, True).sample_indices(plan.policy_config.batch_size,
                                                                    np.random.default_rng(0))
        batches = {cl: plan.sampler(plan.train_eps, cl).batch(indices) for cl in {cl for cl, _ in variants.values()}}
        best = dict.fromkeys(variants, math.inf)
        for i in range(repeats + 1):
            for name, (cl, bf16) in variants.items():
                model = models[name]
                start = time.perf_counter()
                with torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext():
                    loss, _ = LossModule(model, plan.erasing)(batches[cl])
                loss.backward()
                model.zero_grad(set_to_none=True)
                if i > 0:  # the first round pays kernel selection
                    best[name] = min(best[name], time.perf_counter() - start)
    return best


def bf16_step_speedup(plan: Plan, repeats: int = 3) -> float:
    """fp32 over bf16-autocast time of this run's own step, in the plan's memory format (`_step_times`)."""
    t = _step_times(plan, {"fp32": (plan.channels_last, False), "bf16": (plan.channels_last, True)}, repeats)
    return t["fp32"] / t["bf16"]


def channels_last_step_speedup(plan: Plan, repeats: int = 3) -> float:
    """Contiguous over channels_last time of this run's own fp32 step (`_step_times`)."""
    t = _step_times(plan, {"contiguous": (False, False), "channels_last": (True, False)}, repeats)
    return t["contiguous"] / t["channels_last"]


def train(cfg: TrainConfig, dry_run: bool = False, progress: bool = True) -> dict:
    governor = None
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    elif not torch.cuda.is_available():  # what the machine gives now, and again when the step time says it changed
        choice = initial_thread_choice()
        torch.set_num_threads(choice.threads)
        governor = ThreadGovernor(choice)
        log.info(choice.describe())
    plan = Plan(cfg)
    out = cfg.out
    last_dir, best_dir = out / "last", out / "best"
    for directory in (last_dir, best_dir):
        recover_dir(directory)  # a kill while a checkpoint set was being replaced: the previous set comes back
    if not cfg.resume and (last_dir / "config.json").exists() and not dry_run:
        raise ValueError(f"{out} already holds a run; pass --resume to continue it or choose another --out")

    accelerator = Accelerator(mixed_precision="bf16" if plan.precision == "bf16" else "no",
                              cpu=not torch.cuda.is_available())
    main = accelerator.is_main_process
    model = _build(plan, cfg.seed)
    started_from = None
    if cfg.init_from is not None and not cfg.resume:  # a resumed run's weights come from its last checkpoint
        started_from = init_from_checkpoint(model, cfg.init_from)
    sampler = plan.sampler(plan.train_eps)
    val_sampler = plan.sampler(plan.val_eps)
    val_indices = val_sampler.fixed_indices(every=20)
    rank = accelerator.process_index
    optimizer = make_optimizer(model)
    base_lrs = [g["lr"] for g in optimizer.param_groups]
    n_params = model.num_parameters()
    backbone_init = model.config.backbone_init

    if dry_run:
        return _dry_run(plan, model, optimizer, sampler, np.random.default_rng(cfg.seed), n_params, backbone_init)

    state = {"step": 0, "best_val": math.inf, "best_step": None, "train_seconds": 0.0}
    if cfg.resume:
        if not (last_dir / "config.json").exists():
            raise ValueError(f"--resume: {out} has no last checkpoint to continue")
        resumed, resumed_config, resumed_extra = load_checkpoint(last_dir)
        check_resume_matches(last_dir, resumed.policy_type, resumed_config.to_dict(), resumed_extra, cfg.policy,
                             model.config.to_dict(), plan.dataset_info())  # before torch's state-dict errors
        model.load_state_dict(resumed.state_dict())
        state.update(load_training_state(last_dir, optimizer))
        check_checkpoint_set(last_dir, state["step"], state.pop(WEIGHTS_SHA256, None), resumed_extra, cfg)
        if main:  # lines logged after the checkpoint are logged again by the resumed run
            rewrite_jsonl(out / "metrics.jsonl", metrics_until(read_jsonl(out / "metrics.jsonl"), state["step"]))
        log.info("resuming %s at step %d", out, state["step"])
    elif main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.jsonl").unlink(missing_ok=True)  # the lines of an attempt killed before its first checkpoint
        write_json_atomic(out / "run.json", {
            "plan": plan.describe(), "policy_config": model.config.to_dict(), "train_config": _jsonable_cfg(cfg),
            "parameters": n_params, "backbone_init": backbone_init, "dataset": plan.dataset_info(),
            "commit": git_commit(), "machine": machine_info(), "versions": package_versions(),
            "init_from": started_from,
        })
        print(f"training {cfg.policy} ({cfg.preset}, {n_params / 1e6:.1f} M parameters, backbone {backbone_init}, "
              f"{plan.precision}) for {plan.total_steps} steps -> {out}")
        if started_from is not None:
            print(f"starting from {cfg.init_from} (step {started_from['step']}); zero-initialised: "
                  f"{', '.join(started_from['zeroed']) or 'none'}")
        if model.config.input_mode == "image":
            h, w = model.config.image_size
            print(f"images {h}x{w}: {plan.image_size_source}")

    wrapped, optimizer = accelerator.prepare(LossModule(model, plan.erasing), optimizer)
    extra = {"train_seed": cfg.seed, "preset": cfg.preset, "dataset": plan.dataset_info(),
             "parameters": n_params, "precision": plan.precision}

    def checkpoint(directory: Path, step: int, with_state: bool) -> None:
        if not main:
            return
        with atomic_dir(directory) as tmp:  # the set appears whole, replacing the previous one, or not at all
            save_checkpoint(tmp, model, extra={**extra, "step": step})
            if with_state:
                weights = read_checkpoint_metadata(tmp)[WEIGHTS_SHA256]
                save_training_state(tmp, optimizer, {**state, "step": step, WEIGHTS_SHA256: weights})

    bar = tqdm(total=plan.total_steps, initial=state["step"], desc=f"train {cfg.policy}", unit="step",
               disable=not (progress and main), dynamic_ncols=True)
    samples_per_step = plan.policy_config.batch_size * accelerator.num_processes
    window_start, window_steps = time.perf_counter(), 0
    run_start = time.perf_counter() - state["train_seconds"]
    wrapped.train()
    for step in range(state["step"], plan.total_steps):
        factor = plan.schedule.lr_factor(step, plan.total_steps)
        for group, base in zip(optimizer.param_groups, base_lrs):
            group["lr"] = base * factor
        rng = step_random_streams(cfg.seed, rank, step)  # samples, dropout, z and graphs of this step
        batch = {k: v.to(accelerator.device) for k, v in sampler.batch(
            sampler.sample_indices(plan.policy_config.batch_size, rng)).items()}
        step_start = time.perf_counter()
        loss, metrics = wrapped(batch)
        optimizer.zero_grad(set_to_none=True)
        accelerator.backward(loss)
        optimizer.step()
        window_steps += 1
        done = step + 1
        bar.update(1)
        if governor is not None and (threads := governor.step(time.perf_counter() - step_start)) is not None:
            torch.set_num_threads(threads)
            change = governor.changes[-1]
            bar.write(f"step {done}: the machine changed ({change['step_s']:.2f} s a step, others want "
                      f"{change['busy']:.1f} cores): {change['from']} -> {threads} thread(s)")
            if main:
                append_jsonl(out / "metrics.jsonl", {"step": done, "threads": threads, **change})

        if done % plan.schedule.log_every == 0 or done == plan.total_steps:
            rate = window_steps * samples_per_step / (time.perf_counter() - window_start)
            window_start, window_steps = time.perf_counter(), 0
            bar.set_postfix(loss=f"{metrics['loss']:.3f}", samples_s=f"{rate:.1f}")
            if main:
                append_jsonl(out / "metrics.jsonl", {"step": done, **metrics, "lr": base_lrs[0] * factor,
                                                    "samples_per_s": round(rate, 2),
                                                    "elapsed_s": round(time.perf_counter() - run_start, 1)})
        if done % plan.schedule.val_every == 0 or done == plan.total_steps:
            val = validate(model, val_sampler, val_indices, accelerator)
            wrapped.train()
            if main:
                append_jsonl(out / "metrics.jsonl", {"step": done, **{f"val_{k}": v for k, v in val.items()}})
            if val["loss"] < state["best_val"]:
                state.update(best_val=val["loss"], best_step=done)
                checkpoint(best_dir, done, with_state=False)
        state["train_seconds"] = time.perf_counter() - run_start
        if done in plan.schedule.snapshot_steps:
            checkpoint(out / "snapshots" / f"step_{done}", done, with_state=False)
        if done % plan.schedule.ckpt_every == 0 or done == plan.total_steps:
            state["step"] = done
            checkpoint(last_dir, done, with_state=True)
    bar.close()

    summary = {
        "steps": plan.total_steps, "best_val_loss": state["best_val"], "best_step": state["best_step"],
        "train_seconds": round(state["train_seconds"], 1), "parameters": n_params, "backbone_init": backbone_init,
        "precision": plan.precision, "processes": accelerator.num_processes,
        "samples_per_s": _mean_rate(out / "metrics.jsonl"),
    }
    if main:
        write_json_atomic(out / "summary.json", summary)
        print(f"done: best validation loss {state['best_val']:.4f} at step {state['best_step']}; "
              f"{summary['train_seconds'] / 60:.1f} min; {out / 'best'}")
    return summary


def check_checkpoint_set(directory: Path, step: int, weights_sha: str | None, extra: dict, cfg: TrainConfig) -> None:
    """Refuse to resume from a checkpoint set whose files disagree, or that another command wrote."""
    state_file, config_file = directory / "trainer_state.json", directory / "config.json"
    problems = []
    if extra.get("step") != step:
        problems.append(f"{state_file} is at step {step} but {config_file} (extra.step) at step {extra.get('step')}")
    meta_sha = read_checkpoint_metadata(directory).get(WEIGHTS_SHA256)
    if weights_sha is not None and meta_sha is not None and weights_sha != meta_sha:
        problems.append(f"{state_file} was saved with other weights than {directory / 'model.safetensors'}")
    for key, want in (("train_seed", cfg.seed), ("preset", cfg.preset)):
        if key in extra and extra[key] != want:
            problems.append(f"{config_file} was trained with {key} {extra[key]!r}, this command asks for {want!r}")
    if problems:
        raise ValueError(f"cannot resume from {directory}: " + "; ".join(problems) +
                         ". Its files do not form one checkpoint of this run: start a new run (another --out)")


def metrics_until(records: list[dict], step: int) -> list[dict]:
    """The metrics lines up to ``step``, one per step and kind (training / validation / a thread change), the
    last one logged."""
    kept: dict[tuple, dict] = {}
    for r in records:
        if isinstance(r.get("step"), int) and r["step"] <= step:
            kind = "val" if any(k.startswith("val_") for k in r) else "threads" if "threads" in r else "train"
            kept[(r["step"], kind)] = r
    return list(kept.values())


def step_random_streams(seed: int, rank: int, step: int) -> np.random.Generator:
    """Seed torch and return a numpy generator, both determined by (seed, rank, step) alone.

    So a resumed run draws exactly what the uninterrupted one would, and DDP ranks draw different batches,
    with no random state to save.
    """
    seq = np.random.SeedSequence([seed, rank, step])
    torch.manual_seed(int(seq.generate_state(1, dtype=np.uint64)[0] % (2**63)))
    return np.random.default_rng(seq)


@torch.no_grad()
def validate(model: nn.Module, sampler: ChunkSampler, indices: list, accelerator, batch_size: int = 16) -> dict:
    """Loss on a fixed set of validation samples (z = posterior mean, no dropout): comparable across steps."""
    model.eval()
    totals: dict[str, float] = {}
    count = 0
    for i in range(0, len(indices), batch_size):
        chunk = indices[i : i + batch_size]
        batch = {k: v.to(accelerator.device) for k, v in sampler.batch(chunk).items()}
        with accelerator.autocast():
            _, metrics = model.compute_loss(batch)
        for k, v in metrics.items():
            totals[k] = totals.get(k, 0.0) + v * len(chunk)
        count += len(chunk)
    return {k: round(v / count, 6) for k, v in totals.items()}


def _dry_run(plan, model, optimizer, sampler, rng, n_params, backbone_init) -> dict:
    """Time two real steps on a throwaway copy of the state, print the plan and an estimate, train nothing."""
    desc = plan.describe()
    ctx = torch.autocast("cpu", dtype=torch.bfloat16) if plan.precision == "bf16" else contextlib.nullcontext()
    times = []
    model.train()
    loss_of = LossModule(model, plan.erasing)
    for _ in range(3):
        batch = sampler.batch(sampler.sample_indices(plan.policy_config.batch_size, rng))
        start = time.perf_counter()
        with ctx:
            loss, _ = loss_of(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
    per_step = float(np.median(times[1:]))  # the first step pays one-off costs
    desc.update(parameters=n_params, backbone_init=backbone_init, seconds_per_step=round(per_step, 3),
                samples_per_s=round(plan.policy_config.batch_size / per_step, 2),
                estimated_minutes=round(per_step * plan.total_steps / 60, 2))
    for k, v in desc.items():
        print(f"{k:>18}: {v}")
    return desc


def _jsonable_cfg(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    d["data"], d["out"] = str(cfg.data), str(cfg.out)
    d["init_from"] = str(cfg.init_from) if cfg.init_from is not None else None
    return d


def _mean_rate(metrics_path: Path) -> float | None:
    rates = [r["samples_per_s"] for r in read_jsonl(metrics_path) if "samples_per_s" in r]
    return round(float(np.mean(rates[1:] or rates)), 2) if rates else None
