"""Evaluate a policy checkpoint in the simulator: success rates with intervals, resumable, in parallel.

    summary = evaluate("runs/act", scene="clean", seeds=range(300_000, 300_050), out_dir="runs/act/eval/clean")

What it guarantees:
- The environment makes images exactly as the checkpoint's training data did (its image pipeline); a
  different pipeline asked for by the user is an error naming both.
- No evaluation seed is one the checkpoint was trained on (unless allowed), and seeds outside the final-eval
  range are flagged.
- out_dir/episodes.jsonl gets one line per finished episode; a rerun skips the seeds already there for the same
  settings (checkpoint file, scene, graph, query mode, image pipeline), so a killed evaluation resumes.
- out_dir/summary.json (written atomically) has the rates of touched / lifted / transferred with 95% Wilson
  intervals and everything needed to know what was measured (checkpoint, scene, seeds, versions, machine).
- Every evaluation in the `clean` scene, the out-of-distribution test scene, is logged with a reason to an
  OOD log, so that how often the test scene was looked at is on record.

Worker processes use the spawn start method: a GL context must not cross a fork.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from causal_act.evaluation.ledger import (
    DEFAULT_OOD_LOG,
    held_out_scene,
    log_ood,
    resumed_records,
    settings_key,
)
from causal_act.evaluation.policy_runner import PolicyRunner
from causal_act.evaluation.stats import rate_with_interval
from causal_act.interop import is_lerobot_policy, is_onnx, load_any
from causal_act.policies.causal_act.graph_io import as_graph_array, describe_graph
from causal_act.policies.checkpoint import CONFIG_FILE, MODEL_FILE, load_checkpoint, read_checkpoint_metadata
from causal_act.seeds import SEED_RANGES, purpose_of
from causal_act.sim.scene import builtin_scene_of, load_scene, scene_content_key  # no MuJoCo
from causal_act.utils.io import append_jsonl, file_sha256, supersede, write_json_atomic
from causal_act.utils.provenance import provenance
from causal_act.utils.workers import TaskRunner

EPISODES_FILE = "episodes.jsonl"
SUMMARY_FILE = "summary.json"
VIDEO_DIR = "videos"
VIDEO_FPS = 50  # the control rate: videos play in real time
LEROBOT_LAST = Path("checkpoints") / "last" / "pretrained_model"  # in a lerobot-train output folder


def note(message: str) -> None:
    """A line for the user that does not break the progress bar."""
    tqdm.write(message, file=sys.stderr)


# ----------------------------------------------------------------------------------------------------------
# Checkpoint, image pipeline, graph, seeds: everything checked before any episode runs.
# ----------------------------------------------------------------------------------------------------------
def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory or ONNX file, a run folder (whose best/ checkpoint is used), or a lerobot-train
    output folder (its checkpoints/last/pretrained_model)."""
    path = Path(path)
    if (path / CONFIG_FILE).exists() or (path / MODEL_FILE).exists() or (is_onnx(path) and path.is_file()):
        return path
    if (path / "best").is_dir():
        return path / "best"
    if (path / LEROBOT_LAST).is_dir():  # a lerobot-train output folder: its last checkpoint
        return path / LEROBOT_LAST
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    raise FileNotFoundError(
        f"{path} is neither a checkpoint directory (with {CONFIG_FILE} and {MODEL_FILE}) nor a run folder "
        "with a best/ checkpoint"
    )


def run_folder(ckpt: str | Path) -> Path:
    """Where a checkpoint's default outputs go: the run folder RUN for RUN, RUN/best or RUN/last; else the
    checkpoint directory itself."""
    ckpt = Path(ckpt)
    if is_onnx(ckpt):  # an exported file: a folder beside it, named after it
        return ckpt.with_name(f"{ckpt.stem}-onnx")
    return ckpt.parent if ckpt.name in ("best", "last") else ckpt


def checkpoint_pipeline(extra: dict, config, requested=None, fallback: dict | None = None):
    """The ImagePipeline to evaluate with: the one of the checkpoint's training data.

    `requested` (an ImagePipeline or a dict of some of its fields, None entries ignored) is what the user asked
    for; any field that differs from the checkpoint's is an error. A checkpoint without pipeline metadata uses
    `fallback` (a whole stored pipeline, e.g. a dataset's) or else `requested`; for an image policy one of the
    three is required. The pipeline must make the images the policy reads.
    """
    from causal_act.sim.env import ImagePipeline  # MuJoCo: imported only when needed

    if isinstance(requested, ImagePipeline):
        requested = requested.to_dict()
    requested = {k: v for k, v in (requested or {}).items() if v is not None}
    stored = (extra.get("dataset") or {}).get("image_pipeline") or fallback
    if stored is not None:
        pipeline = ImagePipeline.from_dict(stored)
        have = pipeline.to_dict()
        diffs = [f"{k}: {_plain(v)} vs {have.get(k)}" for k, v in requested.items() if _plain(v) != have.get(k)]
        if diffs:
            raise ValueError(
                f"the requested image pipeline {requested} differs from the checkpoint's training pipeline {have} "
                f"({'; '.join(diffs)}); a policy must see images made exactly as in training"
            )
    elif requested:
        pipeline = ImagePipeline(requested.get("image_size", config.image_size), requested.get("render_size"),
                                 requested.get("quality", "fast"))
    elif config.input_mode == "image":
        raise ValueError(
            "the checkpoint's metadata has no extra['dataset']['image_pipeline'], so the images its policy was "
            "trained on are unknown; give the pipeline explicitly (image size, render size, quality)"
        )
    else:  # blind / oracle policies read no image: the pipeline only shapes the videos
        pipeline = ImagePipeline(tuple(config.image_size))
    if config.input_mode == "image" and tuple(pipeline.image_size) != tuple(config.image_size):
        raise ValueError(f"the image pipeline {pipeline.to_dict()} makes {pipeline.image_size} images but the "
                         f"policy reads {tuple(config.image_size)}")
    return pipeline


def _plain(value):
    """Tuples -> lists, so that requested values compare with JSON-loaded ones."""
    return list(value) if isinstance(value, tuple) else value


def check_seeds(seeds: list[int], extra: dict, allow_seed_overlap: bool) -> None:
    """Refuse seeds the checkpoint's demonstrations used; flag seeds outside the final-eval range."""
    if len(set(seeds)) != len(seeds):
        raise ValueError("the evaluation seeds contain duplicates")
    train_seeds = (extra.get("dataset") or {}).get("seeds")
    if train_seeds is None:
        note("warning: the checkpoint does not list its training seeds (extra['dataset']['seeds']); "
             "train/eval seed overlap not checked")
    else:
        overlap = sorted(set(seeds) & {int(s) for s in train_seeds})
        if overlap and not allow_seed_overlap:
            raise ValueError(
                f"{len(overlap)} evaluation seed(s) were used by the checkpoint's training data "
                f"(e.g. {overlap[:5]}); use the eval range {SEED_RANGES['eval'][0]}..{SEED_RANGES['eval'][1] - 1} "
                "or pass allow_seed_overlap / --allow-seed-overlap"
            )
        if overlap:
            note(f"warning: {len(overlap)} evaluation seed(s) are training seeds (allowed by the caller)")
    outside = {}
    for s in seeds:
        if purpose_of(s) != "eval":
            outside[purpose_of(s)] = outside.get(purpose_of(s), 0) + 1
    if outside:
        lo, hi = SEED_RANGES["eval"]
        note(f"warning: {sum(outside.values())} seed(s) lie outside the final-eval range {lo}..{hi - 1} "
             f"(by purpose: {outside}); fine for development, not for reported results")


# ----------------------------------------------------------------------------------------------------------
# Episodes.
# ----------------------------------------------------------------------------------------------------------
def make_env(scene, pipeline):
    """The simulator with no cameras in its observations: images are rendered only when needed."""
    from causal_act.sim import TransferCubeEnv  # MuJoCo: imported only when needed

    return TransferCubeEnv(scene, image_size=pipeline.image_size, render_size=pipeline.render_size,
                           render_quality=pipeline.quality, cameras=())


def checkpoint_identity(ckpt_dir: Path) -> tuple[str, str]:
    """(weights hash, config hash) of a checkpoint: the SHA-256 of model.safetensors and a settings key of the
    whole config.json (normalization and extra included), so that no change of either resumes old episodes."""
    if is_onnx(ckpt_dir):  # the whole file is the model; its metadata holds the config
        from causal_act.interop.onnx import read_onnx_metadata

        return file_sha256(ckpt_dir)[:16], settings_key(read_onnx_metadata(ckpt_dir))
    meta = json.loads((ckpt_dir / CONFIG_FILE).read_text()) if is_lerobot_policy(ckpt_dir) \
        else read_checkpoint_metadata(ckpt_dir)
    return file_sha256(ckpt_dir / MODEL_FILE)[:16], settings_key(meta)


def load_model(path: str | Path, notes: bool = True):
    """(model, config, extra) of one of our checkpoints (`notes`: say what an older one lacks), or of an ONNX
    export or a LeRobot plugin folder (`causal_act.interop.load_any`)."""
    if is_onnx(path) or is_lerobot_policy(path):
        return load_any(path)
    return load_checkpoint(path, notes=notes)


@dataclass(frozen=True)
class LoadedPolicy:
    """A checkpoint read once: what every rollout job (evaluation, search, sensitivity) needs of it.

    `load_policy` makes one; `evaluate`, `evaluate_graphs`, `resolve_graphs`, `run_search` and `sensitivity` take
    one (or a path, which they load), so a command that runs several jobs of one checkpoint reads it once, and a
    job that runs here (one worker) reuses this process's copy instead of loading its own."""

    ckpt_dir: Path  # the checkpoint directory (RUN/best for a run folder)
    model: nn.Module  # the policy, in eval mode
    config: Any  # its config (ACTConfig / CausalACTConfig)
    extra: dict  # its training metadata (step, seed, dataset)
    weights_sha: str  # checkpoint_identity: the weights' and the whole config.json's hashes, which resumed
    config_sha: str  # results must share

    @property
    def run_dir(self) -> Path:
        """Where the checkpoint's default outputs go (`run_folder`)."""
        return run_folder(self.ckpt_dir)

    @property
    def takes_graph(self) -> bool:
        return self.model.takes_graph


def load_policy(ckpt: "str | Path | LoadedPolicy") -> LoadedPolicy:
    """Read a checkpoint directory or run folder (its best/) once; a LoadedPolicy is returned as it is."""
    if isinstance(ckpt, LoadedPolicy):
        return ckpt
    ckpt_dir = resolve_checkpoint(ckpt)
    model, config, extra = load_model(ckpt_dir)  # fails early, with the file named, on a bad checkpoint
    weights_sha, config_sha = checkpoint_identity(ckpt_dir)
    return LoadedPolicy(ckpt_dir, model, config, extra, weights_sha, config_sha)


def evaluation_of_another_checkpoint(folder: Path, ckpt_sha: str, config_sha: str) -> dict | None:
    """The summary in ``folder`` if it evaluated another checkpoint (other weights or config.json), else None."""
    try:
        summary = json.loads((Path(folder) / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict):
        return None
    if summary.get("ckpt_sha256") != ckpt_sha or summary.get("ckpt_config_sha256", config_sha) != config_sha:
        return summary
    return None


def scene_identity(scene) -> dict | str:
    """The scene as an evaluation's settings know it: by its content, not its name. A scene with a built-in
    scene's content (whatever its file calls it) is that scene's `to_dict()` (the keys of the evaluations written
    before issue 48, which so still resume), randomized:K its own (a canonical name no file can take); any other
    scene its `scene_content_key`."""
    name = builtin_scene_of(scene)
    if name is not None:
        return load_scene(name).to_dict()
    return scene.to_dict() if scene.is_randomized else scene_content_key(scene)


def _checkpoint_difference(other: dict, ckpt_dir: Path, ckpt_sha: str, config_sha: str) -> str:
    """What tells the checkpoint of summary `other` from this one: its weights, or its config.json."""
    there = f"{other.get('ckpt')}" if str(other.get("ckpt")) != str(ckpt_dir) else "the same path"
    if other.get("ckpt_sha256") != ckpt_sha:
        return (f"its weights differ ({there}, model.safetensors {other.get('ckpt_sha256')}; this one: {ckpt_dir}, "
                f"{ckpt_sha})")
    return (f"the weights are the same but config.json differs ({there}, config.json key "
            f"{other.get('ckpt_config_sha256')}; this one: {ckpt_dir}, {config_sha})")


def _settings_difference(folder: Path, scene, graph_info: dict | None, query: dict, pipeline: dict) -> list[str]:
    """What the evaluation summarized in ``folder`` (of the same checkpoint) did otherwise: its scene's content,
    graph, query mode or image pipeline, each named (empty if none, or if there is no summary)."""
    try:
        summary = json.loads((Path(folder) / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(summary, dict):
        return []
    out = []
    theirs = summary.get("scene")
    if isinstance(theirs, dict) and scene_content_key(theirs) != scene_content_key(scene):
        same_name = theirs.get("name") == scene.name
        out.append(f"scene: {theirs.get('name')!r} there, {scene.name!r} here"
                   + (" (the same name, another layout)" if same_name else ""))
    their_graph = (summary.get("graph") or {}).get("sha256")
    if "graph" in summary and their_graph != (graph_info and graph_info["sha256"]):
        out.append(f"graph: {(summary.get('graph') or {}).get('name')!r} there, "
                   f"{graph_info and graph_info.get('name')!r} here")
    if "query" in summary and summary["query"] != json.loads(json.dumps(query)):
        out.append(f"query: {summary['query']} there, {query} here")
    if "image_pipeline" in summary and summary["image_pipeline"] != json.loads(json.dumps(pipeline)):
        out.append(f"image pipeline: {summary['image_pipeline']} there, {pipeline} here")
    return out


def supersede_evaluation_of_another_checkpoint(eval_dir: str | Path, ckpt: str | Path) -> Path | None:
    """An evaluation folder (or one of its random:N subfolders) of another checkpoint than ``ckpt`` (one since
    retrained, or a shipped model since replaced) is moved aside (`utils.io.supersede`); its new name, or None."""
    eval_dir = Path(eval_dir)
    identity = checkpoint_identity(resolve_checkpoint(ckpt))
    folders = [eval_dir, *(d for d in eval_dir.iterdir() if d.is_dir())] if eval_dir.is_dir() else []
    if any(evaluation_of_another_checkpoint(folder, *identity) for folder in folders):
        return supersede(eval_dir)
    return None


def run_episode(env, runner, seed: int, video_path: str | Path | None = None) -> dict:
    """One 400-step episode of `runner`'s policy; renders every step only when a video is written."""

    from causal_act.sim import constants as C  # MuJoCo: imported only when needed

    start = time.perf_counter()
    obs, info = env.reset(seed=seed)
    runner.reset()
    writer = tmp_video = None
    if video_path is not None:
        video_path = Path(video_path)
        video_path.parent.mkdir(parents=True, exist_ok=True)
        tmp_video = video_path.with_name(video_path.stem + ".partial.mp4")  # renamed when complete
        writer = imageio.get_writer(tmp_video, fps=VIDEO_FPS, macro_block_size=8)
    total_reward = 0.0
    try:
        for t in range(C.EPISODE_STEPS):
            if writer is not None:
                frame = env.render_camera(C.TOP_CAMERA)  # one render serves the video and the policy
                writer.append_data(frame)
                image_fn = lambda: frame  # noqa: E731 - called within this iteration only
            else:
                image_fn = lambda: env.render_camera(C.TOP_CAMERA)  # noqa: E731
            action = runner.select_action(t, obs["qpos"], image_fn, env.cube_pose)
            obs, reward, _, _, info = env.step(action)
            total_reward += reward
        if writer is not None:
            writer.append_data(env.render_camera(C.TOP_CAMERA))  # the final state
            writer.close()
            writer = None
            os.replace(tmp_video, video_path)
    finally:
        if writer is not None:
            writer.close()
        if tmp_video is not None and tmp_video.exists():
            tmp_video.unlink()
    max_reward = int(info["max_reward"])
    return {
        "seed": int(seed),
        "max_reward": max_reward,
        "return": float(total_reward),
        "touched": max_reward >= 1,
        "lifted": max_reward >= 2,
        "transferred": max_reward == C.MAX_REWARD,
        "queries": runner.num_queries,
        "video": None if video_path is None else str(video_path),
        "seconds": round(time.perf_counter() - start, 3),
    }


# The per-process state of an evaluation or a search: one environment and one loaded policy, built once by
# `init_worker` (in each pool worker, or here when the job runs in this process; see `TaskRunner`).
_WORKER: dict = {}


def init_worker(policy: "str | LoadedPolicy", scene, pipeline_dict: dict, runner_kwargs: dict, graph=None,
                threads: int | None = None) -> None:
    """Make the policy and the environment of this process: a pool worker loads the checkpoint directory it is
    given (once, for all its episodes); a job run here is given the caller's LoadedPolicy. `graph` is the one of
    every episode that does not bring its own (see `worker_episode`). threads: torch's threads (pool workers
    share the cores)."""
    from causal_act.sim.env import ImagePipeline  # MuJoCo: imported only when needed

    if threads:
        torch.set_num_threads(threads)  # workers share the cores; oversubscribed threads stall every op
    model = policy.model if isinstance(policy, LoadedPolicy) else load_model(policy, notes=False)[0]
    close_worker()
    _WORKER.update(model=model, runner_kwargs=runner_kwargs,
                   runner=PolicyRunner(model, graph=graph, **runner_kwargs),
                   env=make_env(scene, ImagePipeline.from_dict(pipeline_dict)))


def close_worker() -> None:
    """Release this process's environment and policy (a job run here; a pool worker's end with it)."""
    env = _WORKER.pop("env", None)
    if env is not None:
        env.close()
    _WORKER.clear()


def worker_episode(seed: int, video_path: str | None = None, graph=None) -> dict:
    """One episode under this process's graph, or under `graph` if given (a search's proposal)."""
    runner = _WORKER["runner"] if graph is None else PolicyRunner(_WORKER["model"], graph=graph,
                                                                  **_WORKER["runner_kwargs"])
    return run_episode(_WORKER["env"], runner, seed, video_path)


def episode_tasks(policy: LoadedPolicy, scene, pipeline, runner_kwargs: dict, graph, workers: int) -> TaskRunner:
    """The `TaskRunner` of a rollout job: `worker_episode` tasks in `workers` processes (each loads the
    checkpoint once), or here (with `policy` as it is)."""
    if workers > 1:  # pool workers share the cores: one thread each
        source, threads = str(policy.ckpt_dir), 1
    else:  # here: this process's copy and the caller's threads
        source, threads = policy, None
    return TaskRunner(workers, init_worker, (source, scene, pipeline.to_dict(), runner_kwargs, graph, threads),
                      close=close_worker)


# ----------------------------------------------------------------------------------------------------------
# The evaluation.
# ----------------------------------------------------------------------------------------------------------
def evaluate(
    ckpt: "str | Path | LoadedPolicy",
    scene,
    seeds,
    out_dir: str | Path,
    workers: int = 1,
    query_every: int | None = None,
    temporal_ensemble: bool = False,
    videos: int = 3,
    graph=None,
    graph_name: str | None = None,
    image_pipeline=None,
    allow_seed_overlap: bool = False,
    ood_log: str | Path | None = DEFAULT_OOD_LOG,
    why: str = "unspecified",
    progress: bool = True,
) -> dict:
    """Run (or resume) an evaluation and return its summary (also written to out_dir/summary.json).

    Args:
        ckpt: a `LoadedPolicy`, or a checkpoint directory or run folder (its best/ checkpoint) to load.
        scene: a scene name (clean, distractors, randomized:K), a JSON file or a Scene.
        seeds: the episode seeds (one episode each).
        out_dir: where episodes.jsonl, summary.json and videos/ go.
        workers: parallel worker processes (spawned; 1 = run here).
        query_every / temporal_ensemble: the inference mode (see PolicyRunner).
        videos: MP4s of the first this-many seeds.
        graph: an optional feature mask (array or .npy path): for a Causal-ACT policy a compact graph of its
            granularity (`policy.graph_shape()`), or any mask broadcastable to (1, D, H', W'); graph_name
            describes it in the results. A Causal-ACT policy needs one (e.g. the searched g* or all ones).
        image_pipeline: the pipeline the caller expects (ImagePipeline or a dict of some of its fields); it must
            match the checkpoint's.
        allow_seed_overlap: allow seeds the checkpoint's training data used.
        ood_log: JSONL file that records every evaluation in the clean (OOD) scene; None = do not record.
        why: the reason for an OOD evaluation, written to ood_log.
    """
    from causal_act.sim import constants as C  # MuJoCo: imported only when needed
    from causal_act.sim.env import SimulationUnstable  # MuJoCo: imported only when needed
    from causal_act.sim.scene import load_scene  # MuJoCo: imported only when needed

    wall_start = time.perf_counter()
    policy = load_policy(ckpt)
    ckpt_dir, model, config, extra = policy.ckpt_dir, policy.model, policy.config, policy.extra
    policy_type = model.policy_type
    scene = load_scene(scene)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("no evaluation seeds given")
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    check_seeds(seeds, extra, allow_seed_overlap)
    if (held := held_out_scene(scene)) is not None and why == "unspecified":
        note(f"note: evaluating in {held!r}, a test scene, without a reason; "
             "say why (--why) so that the OOD log stays meaningful")
    pipeline = checkpoint_pipeline(extra, config, image_pipeline)
    graph = as_graph_array(graph)
    if graph is None and model.takes_graph:
        raise ValueError(
            f"a causal_act policy needs a graph: its compact graph has shape {tuple(model.graph_shape())} "
            f"({config.graph_granularity!r} granularity); pass the searched g* or an all-ones graph"
        )
    try:
        runner = PolicyRunner(model, query_every=query_every, temporal_ensemble=temporal_ensemble, graph=graph)
    except ValueError as exc:  # name the graph (file) at fault, not only its shape
        raise ValueError(f"graph {graph_name!r}: {exc}" if graph_name else str(exc)) from None
    graph_info = describe_graph(graph, graph_name)
    if graph_info is not None and model.takes_graph and tuple(graph.shape) == tuple(model.graph_shape()):
        graph_info["granularity"] = config.graph_granularity  # a compact graph; absent for an expanded mask
    query = {"mode": "temporal_ensemble" if runner.temporal_ensemble else "chunk",
             "query_every": runner.query_every, "chunk_size": runner.chunk_size}
    if runner.temporal_ensemble:
        query["ensemble_k"] = runner.ensemble_k

    # What makes two evaluations the same: resuming only reuses episodes with the same key.
    ckpt_sha, config_sha = policy.weights_sha, policy.config_sha  # the weights and the whole config.json
    settings = {"ckpt_sha256": ckpt_sha, "ckpt_config_sha256": config_sha, "scene": scene_identity(scene),
                "graph": graph_info and graph_info["sha256"], "query": query, "image_pipeline": pipeline.to_dict()}
    key = settings_key(settings)

    out_dir = Path(out_dir)
    other = evaluation_of_another_checkpoint(out_dir, ckpt_sha, config_sha)
    if other is not None:
        raise ValueError(f"{out_dir} holds the evaluation of another checkpoint: "
                         + _checkpoint_difference(other, ckpt_dir, ckpt_sha, config_sha)
                         + "; choose another --out, or move that folder away")
    differs = _settings_difference(out_dir, scene, graph_info, query, pipeline.to_dict())
    if differs:
        raise ValueError(f"{out_dir} holds an evaluation of other settings ({'; '.join(differs)}), whose "
                         f"{SUMMARY_FILE} this one would replace: choose another --out, or move that folder away")
    out_dir.mkdir(parents=True, exist_ok=True)
    episodes_path = out_dir / EPISODES_FILE
    resumed, others = resumed_records(episodes_path, key, by="seed")
    wanted = set(seeds)
    records = {seed: r for seed, r in resumed.items() if seed in wanted}
    if others:
        note(f"note: {episodes_path} also holds episodes of other settings; they are ignored here")
    todo = [s for s in seeds if s not in records]
    video_seeds = set(seeds[: max(0, videos)])
    if records:
        note(f"resuming: {len(records)} of {len(seeds)} episodes already in {episodes_path}")

    def video_for(seed: int) -> str | None:
        return str(out_dir / VIDEO_DIR / f"seed_{seed}.mp4") if seed in video_seeds else None

    def account(record: dict) -> None:
        record.update(settings_key=key, ckpt=str(ckpt_dir), scene=scene.name)
        append_jsonl(episodes_path, record)
        records[record["seed"]] = record
        bar.update(1)
        bar.set_postfix(transferred=f"{sum(r['transferred'] for r in records.values())}/{len(records)}")

    run_start = time.perf_counter()
    bar = tqdm(total=len(todo), desc=f"eval {scene.name}", unit="ep", disable=not progress)
    del runner  # validated the graph and the query mode; the job's processes make their own
    runner_kwargs = {"query_every": query["query_every"], "temporal_ensemble": temporal_ensemble}
    if todo:
        try:
            with episode_tasks(policy, scene, pipeline, runner_kwargs, graph, min(workers, len(todo))) as tasks:
                for record in tasks.run(worker_episode, [(seed, video_for(seed)) for seed in todo]):
                    account(record)
        except SimulationUnstable as exc:  # a failure, not a result: no summary; the finished episodes stay
            bar.close()
            finished = len(records)
            log_ood(ood_log, scene, {
                "time": datetime.now(timezone.utc).isoformat(timespec="seconds"), "ckpt": str(ckpt_dir),
                "ckpt_sha256": ckpt_sha, "scene": scene.name,
                "seeds": {"first": min(seeds), "last": max(seeds), "count": len(seeds)},
                "why": why, "failed": str(exc), "episodes_finished": finished, "out_dir": str(out_dir),
            })  # the episodes run before the failure were looked at
            raise SimulationUnstable(
                f"{exc}; {ckpt_dir} was not evaluated: no {SUMMARY_FILE} written ({finished} of {len(seeds)} "
                f"episodes finished, in {episodes_path})") from None
    bar.close()
    run_seconds = time.perf_counter() - run_start

    # The summary covers every requested seed, whether run now or resumed.
    done = [records[s] for s in seeds]
    n = len(done)
    summary = {
        "ckpt": str(ckpt_dir),
        "ckpt_sha256": ckpt_sha,
        "ckpt_config_sha256": config_sha,
        "policy_type": policy_type,
        "input_mode": config.input_mode,
        "backbone_init": getattr(config, "backbone_init", None),
        "train_step": extra.get("step"),
        "train_seed": extra.get("train_seed"),
        "train_data": {k: v for k, v in (extra.get("dataset") or {}).items() if k != "seeds"} or None,
        "scene": scene.to_dict(),
        "n": n,
        "touched": rate_with_interval(sum(r["touched"] for r in done), n),
        "lifted": rate_with_interval(sum(r["lifted"] for r in done), n),
        "transferred": rate_with_interval(sum(r["transferred"] for r in done), n),
        "mean_max_reward": float(np.mean([r["max_reward"] for r in done])),
        "mean_return": float(np.mean([r["return"] for r in done])),
        "seeds": {"first": min(seeds), "last": max(seeds), "count": n,
                  "purposes": sorted({purpose_of(s) for s in seeds}), "list": seeds},
        "query": query,
        "graph": graph_info,
        "image_pipeline": pipeline.to_dict(),
        "settings_key": key,
        "workers": workers,
        "episodes_run_now": len(todo),
        "episodes_resumed": n - len(todo),
        "eval_wall_seconds": round(time.perf_counter() - wall_start, 2),
        "wall_seconds_per_new_episode": round(run_seconds / len(todo), 3) if todo else None,
        "seconds_per_episode": round(float(np.mean([r["seconds"] for r in done])), 3),
        "episode_steps": C.EPISODE_STEPS,
        "videos": sorted(r["video"] for r in done if r.get("video")),
        "out_dir": str(out_dir),
        **provenance(),
    }
    write_json_atomic(out_dir / SUMMARY_FILE, summary)

    log_ood(ood_log, scene, {
        "time": summary["created"], "ckpt": str(ckpt_dir), "ckpt_sha256": ckpt_sha, "scene": scene.name,
        "seeds": {"first": min(seeds), "last": max(seeds), "count": n}, "why": why,
        "transferred": summary["transferred"]["rate"], "episodes_run_now": len(todo), "out_dir": str(out_dir),
    })
    if progress:
        print(markdown_table([summary]))
    return summary


def _rate_cell(entry: dict) -> str:
    lo, hi = entry["wilson95"]
    return f"{entry['rate']:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown_table(summaries: list[dict]) -> str:
    """Rates with 95% Wilson intervals, one row per summary."""
    lines = ["| ckpt | scene | query | graph | n | touched | lifted | transferred |",
             "|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        q = s["query"]
        mode = "ensemble" if q["mode"] == "temporal_ensemble" else f"every {q['query_every']}"
        graph = "-" if s["graph"] is None else s["graph"]["name"]
        lines.append(f"| {s['ckpt']} | {s['scene']['name']} | {mode} | {graph} | {s['n']} | "
                     f"{_rate_cell(s['touched'])} | {_rate_cell(s['lifted'])} | {_rate_cell(s['transferred'])} |")
    return "\n".join(lines)
