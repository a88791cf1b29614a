"""The rollout runner: episodes of a loaded policy in one scene, through one image pipeline, in worker processes.

    with RolloutRunner(scene, policy.image_pipeline(), workers=4, out_dir="runs/act/eval/clean", videos=3) as rollouts:
        records = rollouts.run(policy, seeds, graph)    # one record per seed, in the order of `seeds`

diffusion_policy's env-runner shape: built once from what the environment needs (scene, image pipeline, workers,
output folder, query mode), then `run(policy, seeds, graph=None)`. Every job that rolls a policy out uses it:
`causal_act.evaluation.evaluate` (resumable, with an out_dir) and `causal_act.search.run` (one batch of
(seed, graph) episodes per iteration, no out_dir).

What it guarantees:
- With an out_dir, each finished episode is a line of out_dir/episodes.jsonl carrying the settings key of the
  run (`settings`: the checkpoint's weights and config.json, the scene by content (`Scene.identity`), the graph,
  the query mode, the image pipeline); a rerun skips the seeds already there for the same key, so a killed job
  resumes. The first `videos` seeds of a run are filmed to out_dir/videos/seed_<seed>.mp4.
- The worker processes (spawned: a GL context must not cross a fork) each load the checkpoint once; with one
  worker the episodes run here, with the caller's copy of the policy. They start at the first run and stay
  while inside the runner's ``with`` block (a search's iterations reuse them); a run outside a block starts and
  ends its own.
- Each process's simulator and policy is an `EpisodeWorker` (`causal_act.evaluation.episode`), handed to every
  task (`utils.workers.TaskRunner`): no module state.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

from tqdm import tqdm

from causal_act.evaluation.episode import EpisodeWorker
from causal_act.evaluation.ledger import resumed_records
from causal_act.evaluation.policy_runner import PolicyRunner
from causal_act.policies.causal_act.graph_io import describe_graph
from causal_act.policies.loaded import LoadedPolicy
from causal_act.sim.pipeline import ImagePipeline
from causal_act.sim.scene import load_scene  # no MuJoCo
from causal_act.utils.io import append_jsonl, settings_key
from causal_act.utils.workers import TaskRunner

EPISODES_FILE = "episodes.jsonl"
VIDEO_DIR = "videos"


def note(message: str) -> None:
    """A line for the user that does not break the progress bar."""
    tqdm.write(message, file=sys.stderr)


class RolloutRunner:
    """Episodes of a policy in one scene (see the module docstring).

    Args:
        scene: a scene name (clean, distractors, randomized:K), a JSON file or a Scene.
        pipeline: the ImagePipeline the environment renders through (`LoadedPolicy.image_pipeline()`).
        workers: parallel worker processes (spawned; 1 = run here).
        out_dir: where episodes.jsonl and videos/ go; None = nothing is written and nothing resumed.
        query_every / temporal_ensemble: the inference mode (see PolicyRunner).
        videos: with an out_dir, MP4s of the first this-many seeds of a run.
        progress: a progress bar over a run's episodes.
    """

    def __init__(self, scene, pipeline: ImagePipeline, workers: int = 1, out_dir: str | Path | None = None,
                 query_every: int | None = None, temporal_ensemble: bool = False, videos: int = 0,
                 progress: bool = True) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1; got {workers}")
        self.scene = load_scene(scene)
        self.pipeline = pipeline
        self.workers = workers
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.query_every, self.temporal_ensemble = query_every, temporal_ensemble
        self.videos, self.progress = videos, progress
        self._in_block = False
        self._open: tuple[LoadedPolicy, TaskRunner] | None = None  # the workers kept for a block's runs

    @property
    def episodes_path(self) -> Path | None:
        return None if self.out_dir is None else self.out_dir / EPISODES_FILE

    def query(self, policy: LoadedPolicy, graph=None, graph_name: str | None = None) -> dict:
        """The query mode as results record it ({mode, query_every, chunk_size[, ensemble_k]}), checked by a
        PolicyRunner of `policy` under `graph` (a bad graph is named by `graph_name`, if given)."""
        try:
            probe = PolicyRunner(policy.model, query_every=self.query_every,
                                 temporal_ensemble=self.temporal_ensemble, graph=graph)
        except ValueError as exc:  # name the graph (file) at fault, not only its shape
            raise ValueError(f"graph {graph_name!r}: {exc}" if graph_name else str(exc)) from None
        query = {"mode": "temporal_ensemble" if probe.temporal_ensemble else "chunk",
                 "query_every": probe.query_every, "chunk_size": probe.chunk_size}
        if probe.temporal_ensemble:
            query["ensemble_k"] = probe.ensemble_k
        return query

    def settings(self, policy: LoadedPolicy, graph=None) -> dict:
        """What makes two runs the same: a run resumes only the episodes of the same `settings_key`."""
        graph_info = describe_graph(graph)
        return {"ckpt_sha256": policy.weights_sha, "ckpt_config_sha256": policy.config_sha,
                "scene": self.scene.identity.settings, "graph": graph_info and graph_info["sha256"],
                "query": self.query(policy, graph), "image_pipeline": self.pipeline.to_dict()}

    def pending(self, policy: LoadedPolicy, seeds: Sequence[int], graph=None) -> list[int]:
        """The seeds of `seeds` whose episode out_dir does not hold yet for these settings (all without one)."""
        done = self._resumed(policy, graph)[0] if self.out_dir is not None else {}
        return [int(s) for s in seeds if int(s) not in done]

    def run(self, policy: LoadedPolicy, seeds: Sequence[int], graph=None) -> list[dict]:
        """One record per seed (see `EpisodeWorker.rollout`), in the order of `seeds`: run now, or resumed from out_dir.

        graph: the graph of every episode (None for a policy that takes none), or, without an out_dir, a list
        with one graph per seed (a search's proposals; a paired search repeats seeds)."""
        seeds = [int(s) for s in seeds]
        if isinstance(graph, (list, tuple)):
            if self.out_dir is not None:
                raise ValueError("one graph per seed only without an out_dir: a resumed run is keyed by one graph")
            if len(graph) != len(seeds):
                raise ValueError(f"{len(graph)} graphs for {len(seeds)} seeds")
            graphs = list(graph)
        else:
            graphs = [graph] * len(seeds)
        done: dict[int, dict] = {}  # by position in `seeds`
        key = None
        if self.out_dir is not None:
            key = settings_key(self.settings(policy, graph))
            self.out_dir.mkdir(parents=True, exist_ok=True)
            resumed, others = self._resumed(policy, graph)
            done = {i: resumed[s] for i, s in enumerate(seeds) if s in resumed}
            if others:
                note(f"note: {self.episodes_path} also holds episodes of other settings; they are ignored here")
            if done:
                note(f"resuming: {len(done)} of {len(seeds)} episodes already in {self.episodes_path}")
        todo = [i for i in range(len(seeds)) if i not in done]
        filmed = set(seeds[: max(0, self.videos)]) if self.out_dir is not None else set()
        bar = tqdm(total=len(todo), desc=f"eval {self.scene.name}", unit="ep", disable=not self.progress)
        try:
            if todo:
                with self._tasks(policy, len(todo)) as tasks:
                    jobs = [(i, seeds[i], self._video(seeds[i]) if seeds[i] in filmed else None, graphs[i])
                            for i in todo]
                    for i, record in tasks.run(EpisodeWorker.numbered_episode, jobs):
                        if key is not None:
                            record.update(settings_key=key, ckpt=str(policy.ckpt_dir), scene=self.scene.name)
                            append_jsonl(self.episodes_path, record)
                        done[i] = record
                        bar.update(1)
                        bar.set_postfix(transferred=f"{sum(r['transferred'] for r in done.values())}/{len(done)}")
        finally:
            bar.close()
        return [done[i] for i in range(len(seeds))]

    def __enter__(self) -> "RolloutRunner":
        self._in_block = True
        return self

    def __exit__(self, *exc) -> None:
        self._in_block = False
        self._close()

    def _resumed(self, policy: LoadedPolicy, graph) -> tuple[dict[Any, dict], int]:
        return resumed_records(self.episodes_path, settings_key(self.settings(policy, graph)), by="seed")

    def _video(self, seed: int) -> str:
        return str(self.out_dir / VIDEO_DIR / f"seed_{seed}.mp4")

    @contextmanager
    def _tasks(self, policy: LoadedPolicy, episodes: int) -> Iterator[TaskRunner]:
        """The worker processes for `episodes` episodes of `policy`: those a block keeps, or new ones (kept for
        the block's next runs, else ended after this one)."""
        if self._open is not None and self._open[0] is policy:
            yield self._open[1]
            return
        self._close()
        workers = min(self.workers, episodes)
        runner_kwargs = {"query_every": self.query(policy)["query_every"], "temporal_ensemble": self.temporal_ensemble}
        # Pool workers load the checkpoint themselves and share the cores (one thread each); here, this
        # process's copy of the policy and the caller's threads.
        source, threads = (str(policy.ckpt_dir), 1) if workers > 1 else (policy, None)
        tasks = TaskRunner(workers, EpisodeWorker, (source, self.scene, self.pipeline.to_dict(), runner_kwargs,
                                                    threads)).__enter__()
        if self._in_block:
            self._open = (policy, tasks)
            yield tasks
            return
        try:
            yield tasks
        finally:
            tasks.__exit__(None, None, None)

    def _close(self) -> None:
        if self._open is not None:
            _, tasks = self._open
            self._open = None
            tasks.__exit__(None, None, None)
