"""Record scripted demonstrations: resumable, atomic, optionally in parallel worker processes.

``episode_<i>.hdf5`` holds the episode of seed ``seed_start + i``. Only successful episodes are kept by
default, so a failed seed leaves a gap in the numbering; ``recording.jsonl`` logs every attempted seed, which
is how a rerun knows what is done, and what the success rate was.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from causal_act.data.hdf5 import DatasetError, Episode, read_attrs, write_episode
from causal_act.expert.scripted import ScriptedExpert
from causal_act.sim import TransferCubeEnv
from causal_act.sim import constants as C
from causal_act.sim.pipeline import ImagePipeline
from causal_act.sim.scene import load_scene
from causal_act.utils.io import append_jsonl, read_jsonl
from causal_act.utils.provenance import package_versions
from causal_act.utils.workers import TaskRunner

LOG_NAME = "recording.jsonl"


@dataclass(frozen=True)
class RecordConfig:
    scene: str
    episodes: int
    out: Path
    seed_start: int = 0
    image_size: tuple[int, int] = C.CAMERA_SIZE
    render_size: tuple[int, int] | None = None
    quality: str = "fast"
    physical: bool = False
    keep_failed: bool = False
    workers: int = 1
    max_attempts_factor: float = 2.0  # give up after this many seeds per requested episode

    def env_kwargs(self) -> dict:
        return dict(
            scene=self.scene, image_size=self.image_size, render_size=self.render_size,
            render_quality=self.quality, physical=self.physical,
        )


@dataclass
class RecordSummary:
    out: str
    scene: str
    episodes: int  # episodes in the dataset now
    attempted: int  # seeds tried, this run and earlier ones
    succeeded: int
    success_rate: float
    recorded_now: int
    seconds: float
    mean_episode_bytes: float | None


def rollout_expert(env, expert, seed: int, images: bool = True) -> Episode:
    """One scripted episode in the joint-control environment; observation t is what preceded action t."""
    obs, info = env.reset(seed=seed)
    expert.reset(info["cube_pose"])
    steps = C.EPISODE_STEPS
    qpos = np.zeros((steps, C.STATE_DIM))
    qvel = np.zeros((steps, C.STATE_DIM))
    action = np.zeros((steps, C.ACTION_DIM))
    reward = np.zeros(steps)
    cube = np.zeros((steps, 7))
    sim_qpos = np.zeros((steps, env.model.nq))
    sim_qvel = np.zeros((steps, env.model.nv))
    frames = {cam: [] for cam in env.cameras} if images else {}
    for t in range(steps):
        qpos[t], qvel[t], cube[t] = obs["qpos"], obs["qvel"], env.cube_pose
        sim_qpos[t], sim_qvel[t] = env.sim_state()
        for cam in frames:
            frames[cam].append(obs["images"][cam])
        action[t] = expert.select_action(t, env.cube_pose)
        obs, reward[t], _, _, info = env.step(action[t])
    attrs = {
        "seed": int(seed),
        "max_reward": int(info["max_reward"]),
        "success": bool(info["is_success"]),
        "scene": env.scene.to_dict(),
        "distractors": [{"pos": list(d.pos), "size": d.size, "rgba": list(d.rgba)} for d in env.distractors],
        "image_pipeline": env.pipeline.to_dict(),
        "versions": package_versions(),
        "expert": asdict(expert.params),
        "num_steps": steps,
    }
    return Episode(
        qpos, qvel, action, {cam: np.stack(f) for cam, f in frames.items()}, cube, sim_qpos, sim_qvel, attrs
    )


class Recorder:
    """One process's environment and expert, built once (in each pool worker, or here; see `TaskRunner`). A GL
    context must not cross a fork: pool workers are spawned."""

    def __init__(self, env_kwargs: dict) -> None:
        self.env = TransferCubeEnv(**env_kwargs)
        self.expert = ScriptedExpert()

    def close(self) -> None:
        self.env.close()


def record_one(recorder: Recorder, seed: int, path: str, keep_failed: bool) -> dict:
    """Roll out the expert on `seed`; write the episode to `path` if it succeeded (or `keep_failed`)."""
    env, expert = recorder.env, recorder.expert
    start = time.perf_counter()
    episode = rollout_expert(env, expert, seed)
    success = episode.attrs["success"]
    size = None
    if success or keep_failed:
        write_episode(path, episode)
        size = Path(path).stat().st_size
    return {
        "seed": seed,
        "success": success,
        "max_reward": episode.attrs["max_reward"],
        "file": Path(path).name if size is not None else None,
        "bytes": size,
        "seconds": round(time.perf_counter() - start, 3),
    }


# ----------------------------------------------------------------------------------------------------------


def _existing_state(cfg: RecordConfig) -> tuple[dict[int, dict], set[int]]:
    """Seeds whose episode file is complete and valid, and seeds that failed before (from the log)."""
    done: dict[int, dict] = {}
    for path in cfg.out.glob("episode_*.hdf5"):
        try:
            attrs = read_attrs(path)
        except DatasetError:
            path.unlink()  # unreadable: a leftover of a kill in an older version, or corrupted; redo it
            continue
        if "seed" not in attrs:
            raise DatasetError(f"{path}: missing attribute 'seed'; {cfg.out} is not a causal-act recording")
        _check_same_recipe(cfg, path, attrs)
        done[int(attrs["seed"])] = {"success": bool(attrs.get("success", True)), "bytes": path.stat().st_size}
    failed = {r["seed"] for r in read_jsonl(cfg.out / LOG_NAME) if not r["success"] and r["seed"] not in done}
    return done, failed


def _check_same_recipe(cfg: RecordConfig, path: Path, attrs: dict) -> None:
    want_scene = load_scene(cfg.scene, physical=cfg.physical).to_dict()
    if attrs.get("scene") != want_scene:
        raise DatasetError(
            f"{path}: recorded with scene {attrs.get('scene', {}).get('name')!r}, not {cfg.scene!r}; "
            "use another --out folder"
        )
    want_pipe = ImagePipeline(cfg.image_size, cfg.render_size, cfg.quality).to_dict()
    if attrs.get("image_pipeline") != want_pipe:
        raise DatasetError(
            f"{path}: recorded with image pipeline {attrs.get('image_pipeline')}, not {want_pipe}; "
            "use another --out folder"
        )


def record_dataset(cfg: RecordConfig, progress: bool = True) -> RecordSummary:
    cfg.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    done, failed = _existing_state(cfg)
    kept = sum(1 for d in done.values() if d["success"])
    max_seed = cfg.seed_start + int(np.ceil(cfg.episodes * cfg.max_attempts_factor))
    candidates = (s for s in range(cfg.seed_start, max_seed) if s not in done and s not in failed)
    env_kwargs = cfg.env_kwargs()
    recorded_now = 0

    bar = tqdm(total=cfg.episodes, initial=min(kept, cfg.episodes), desc=f"record {cfg.scene}", unit="ep",
               disable=not progress)

    def path_for(seed: int) -> str:
        return str(cfg.out / f"episode_{seed - cfg.seed_start}.hdf5")

    def account(result: dict) -> None:
        nonlocal kept, recorded_now
        append_jsonl(cfg.out / LOG_NAME, result)
        if result["success"]:
            kept += 1
            bar.update(1)
        if result["file"]:
            done[result["seed"]] = {"success": result["success"], "bytes": result["bytes"]}
            recorded_now += 1
        else:
            failed.add(result["seed"])
        bar.set_postfix(success=f"{_rate(done, failed):.0%}")

    def more(in_flight: int) -> bool:  # start another seed only while the running ones may not be enough
        return kept + in_flight < cfg.episodes

    if kept < cfg.episodes:
        tasks = ((seed, path_for(seed), cfg.keep_failed) for seed in candidates)
        with TaskRunner(max(1, cfg.workers), Recorder, (env_kwargs,)) as runner:
            for result in runner.run(record_one, tasks, more=more):
                account(result)
    bar.close()

    sizes = [d["bytes"] for d in done.values() if d.get("bytes")]
    attempted = len(done) + len(failed)
    succeeded = sum(1 for d in done.values() if d["success"])
    if kept < cfg.episodes:
        tqdm.write(
            f"warning: only {kept} of {cfg.episodes} episodes succeeded within seeds "
            f"{cfg.seed_start}..{max_seed - 1}"
        )
    return RecordSummary(
        out=str(cfg.out), scene=cfg.scene, episodes=sum(1 for d in done.values() if d["success"] or cfg.keep_failed),
        attempted=attempted, succeeded=succeeded, success_rate=_rate(done, failed), recorded_now=recorded_now,
        seconds=round(time.perf_counter() - start, 2),
        mean_episode_bytes=float(np.mean(sizes)) if sizes else None,
    )


def _rate(done: dict, failed: set) -> float:
    attempted = len(done) + len(failed)
    return sum(1 for d in done.values() if d["success"]) / attempted if attempted else 0.0
