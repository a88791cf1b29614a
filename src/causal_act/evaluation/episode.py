"""One process's simulator and policy, and one episode of it: what a `RolloutRunner` worker runs.

    worker = EpisodeWorker(policy, scene, pipeline.to_dict(), {"query_every": 100, "temporal_ensemble": False})
    record = worker.episode(seed=300_000, video_path="videos/seed_300000.mp4", graph=graph)

`causal_act.utils.workers.TaskRunner` builds one `EpisodeWorker` per process (spawned pool workers load the
checkpoint themselves, once) and hands it to every task; `EpisodeWorker.rollout` is the episode loop itself (also
what a timing of one episode runs, `causal_act.study.robust.time_episode`).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import imageio.v2 as imageio
import torch

from causal_act.evaluation.policy_runner import PolicyRunner
from causal_act.policies.loaded import LoadedPolicy, load_model
from causal_act.sim.pipeline import ImagePipeline

VIDEO_FPS = 50  # the control rate: videos play in real time


def make_env(scene, pipeline: ImagePipeline):
    """The simulator with no cameras in its observations: images are rendered only when needed."""
    from causal_act.sim import TransferCubeEnv  # MuJoCo: imported only when needed

    return TransferCubeEnv(scene, image_size=pipeline.image_size, render_size=pipeline.render_size,
                           render_quality=pipeline.quality, cameras=())


class EpisodeWorker:
    """One process's simulator and policy, built once per process by `TaskRunner` and handed to each task.

    policy: the caller's LoadedPolicy (a job run here) or a checkpoint path (a pool worker loads it, once for
    all its episodes). runner_kwargs: PolicyRunner's query mode. threads: torch's threads (pool workers share
    the cores: one each)."""

    def __init__(self, policy: "str | LoadedPolicy", scene, pipeline: dict, runner_kwargs: dict,
                 threads: int | None = None) -> None:
        if threads:
            torch.set_num_threads(threads)  # workers share the cores; oversubscribed threads stall every op
        self.model = policy.model if isinstance(policy, LoadedPolicy) else load_model(policy, notes=False)[0]
        self.runner_kwargs = runner_kwargs
        self.env = make_env(scene, ImagePipeline.from_dict(pipeline))

    def close(self) -> None:
        self.env.close()

    def episode(self, seed: int, video_path: str | None = None, graph=None) -> dict:
        """One episode under `graph` (None: the policy takes none)."""
        return self.rollout(self.env, PolicyRunner(self.model, graph=graph, **self.runner_kwargs), seed, video_path)

    def numbered_episode(self, i: int, seed: int, video_path: str | None, graph) -> tuple[int, dict]:
        """(i, the episode's record): a pool returns results as they finish, and a paired search's episodes share
        their seeds, so the task's number puts them back in order."""
        return i, self.episode(seed, video_path, graph)

    @staticmethod
    def rollout(env, runner: PolicyRunner, seed: int, video_path: str | Path | None = None) -> dict:
        """One 400-step episode of `runner`'s policy in `env`; renders every step only when a video is written."""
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
