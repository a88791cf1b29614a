"""`causal-act robust`: from demonstrations to a robust policy in one resumable command.

The recipe is the study's recommended row (`methods.RECOMMENDED`): its model's stages exactly as the study plans
them for one training seed (`plan.plan_stages`; for the row `dp`: ACT, the demonstrations' graph, one fine-tune
from ACT under it; for `se`: ACT, stage 1 fine-tuned from it, the wide search, stage 3 on g*),
trained on the user's demonstrations instead of a recording stage, then a ``release`` stage (`stages.EXECUTORS`)
that makes OUT/policy, a normal checkpoint folder with its graph and model card, evaluated on development seeds
of the training scene. OUT holds what the study's WORK and OUT would: runs/, search/, graphs/, stages/ (a stage's
result there makes it done) and robust.json (the settings; a rerun with others is refused, naming them).

Each stage shows its own progress bar; before each, the time left is estimated: trainings from their steps timed
on this machine (`plan.measure_training_costs`), rollouts from the preset's record, both scaled by what the
stages already run here took against their estimates.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from causal_act.presets import get_preset
from causal_act.seeds import ID_SCENE, SEED_RANGES
from causal_act.study.config import StudyConfig
from causal_act.study.costs import EPISODE_SECONDS, format_duration
from causal_act.study.methods import RECOMMENDED, Recipe, search_model
from causal_act.study.plan import OOD_LOG_FILE, measure_training_costs, model_name, plan_stages
from causal_act.study.stage import STAGES_DIR, Stage
from causal_act.utils.io import supersede, write_json_atomic
from causal_act.utils.provenance import git_commit, machine_info

SETTINGS_FILE = "robust.json"
POLICY_DIR = "policy"
CARD_EVAL_DIR = "card_eval"
DEFAULT_CARD_EPISODES = 100
RELEASE_STAGE = "release-policy"
# A stage's estimate is scaled by what the finished stages of its group took against theirs.
GROUPS = {"train": "train", "graph": "graph", "search": "rollouts", "release": "rollouts"}
MADE_IN = {"train": "run", "search": "search_dir"}  # the folder a stage makes
OPTION = {"data": "--data", "preset": "--preset", "seed": "--seed", "steps": "--steps",
          "search_iterations": "--search-iterations", "card_episodes": "--card-episodes", "episodes": "--data",
          "overrides": "--set", "recipe": "--recipe"}


@dataclass(frozen=True)
class RobustConfig:
    """What fixes a `causal-act robust` run (``threads``/``workers`` only say how fast it runs)."""

    data: Path
    out: Path
    preset: str = "cpu"
    seed: int = 0
    steps: int | None = None  # ACT's training steps (the fine-tunings take the recipe's fraction); None: preset's
    search_iterations: int | None = None  # the search's; None: the recipe's (its scale x the study's 50)
    card_episodes: int = DEFAULT_CARD_EPISODES  # development seeds of the training scene for the model card
    threads: int | None = None  # None: what the machine gives (utils/cpu_share.py)
    overrides: dict = field(default_factory=dict, hash=False)  # config fields of every training (tiny runs, tests)
    recipe: Recipe = RECOMMENDED

    def __post_init__(self):
        object.__setattr__(self, "data", Path(self.data))
        object.__setattr__(self, "out", Path(self.out))
        get_preset(self.preset)  # ValueError naming the valid presets
        for name in ("steps", "search_iterations", "card_episodes", "threads"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{OPTION.get(name, '--' + name)} must be >= 1; got {value}")
        if self.card_episodes > SEED_RANGES["dev"][1] - SEED_RANGES["dev"][0]:
            raise ValueError(f"--card-episodes {self.card_episodes} exceeds the development seed range")

    def study(self, episodes: int) -> StudyConfig:
        """The study whose stages for this seed make the recipe's model (WORK and OUT both this OUT)."""
        return StudyConfig(preset=self.preset, train_seeds=(self.seed,), out=self.out, work=self.out,
                           episodes=episodes, eval_episodes=1, steps=self.steps, methods=(self.recipe.row.name,),
                           overrides=dict(self.overrides))

    def command(self) -> list[str]:
        """The `causal-act robust` command of these settings (DATA and OUT for the folders)."""
        argv = ["causal-act", "robust", "--data", "DATA", "--out", "OUT", "--preset", self.preset,
                "--seed", str(self.seed)]
        for name in ("steps", "search_iterations"):
            if getattr(self, name) is not None:
                argv += [OPTION[name], str(getattr(self, name))]
        if self.card_episodes != DEFAULT_CARD_EPISODES:
            argv += ["--card-episodes", str(self.card_episodes)]
        if self.recipe != RECOMMENDED:
            argv += ["--recipe", self.recipe.method]
        for key, value in self.overrides.items():
            argv += ["--set", f"{key}={json.dumps(value)}"]
        return argv

    def workers(self) -> int:
        """Rollout processes of the search and the card's evaluation."""
        from causal_act.utils.cpu_share import allowed_workers

        return self.threads or allowed_workers()

    def settings(self, episodes: int) -> dict:
        """What a rerun in the same OUT must repeat."""
        return {"data": str(self.data.resolve()), "episodes": episodes, "preset": self.preset, "seed": self.seed,
                "steps": self.steps, "search_iterations": self.search_iterations,
                "card_episodes": self.card_episodes, "overrides": json.loads(json.dumps(self.overrides)),
                "recipe": self.recipe.method}


def read_demonstrations(data: Path, scene: str = ID_SCENE):
    """The demonstrations of a dataset folder (HDF5 or LeRobotDataset v3), as the trainer reads them; they must
    be of ``scene`` (the recipe's training scene, where it was chosen and where its card is measured)."""
    from causal_act.data.training_set import load_demonstrations  # torch: only when planned

    if not Path(data).is_dir():
        raise FileNotFoundError(f"--data {data}: no such folder (record it with `causal-act record`)")
    demos = load_demonstrations(data, in_memory=False)
    if len(demos) < 2:
        raise ValueError(f"--data {data}: {len(demos)} episode(s); training needs at least 2 (one to validate on)")
    recorded_in = (demos.scene or {}).get("name")
    if recorded_in != scene:
        raise ValueError(f"--data {data}: demonstrations of scene {recorded_in!r}; the recipe trains on {scene!r} "
                         f"(`causal-act record --scene {scene} --preset PRESET`)")
    return demos


def plan_robust(cfg: RobustConfig, episodes: int | None = None) -> list[Stage]:
    """The recipe's stages in order: the study's stages that make its model (for ``cfg.seed``, on ``cfg.data``),
    then the release of OUT/policy."""
    row, model = cfg.recipe.row, cfg.recipe.model
    episodes = len(read_demonstrations(cfg.data, model.scene)) if episodes is None else episodes
    by_name = {s.name: s for s in plan_stages(cfg.study(episodes))}
    target = f"train-{model_name(model.key, cfg.seed)}"
    needed: list[str] = []

    def visit(name: str) -> None:
        if name not in needed and by_name[name].kind != "record":  # the user's demonstrations stand for it
            for dep in by_name[name].deps:
                visit(dep)
            needed.append(name)

    visit(target)
    stages = []
    for name in needed:
        s = by_name[name]
        params = {**s.params, "data": str(cfg.data)} if "data" in s.params else dict(s.params)
        if s.kind == "search":
            params["iterations"] = cfg.search_iterations or params["iterations"]
        s = replace(s, params=params, deps=tuple(d for d in s.deps if d in needed))
        stages.append(replace(s, cost_s=rollout_cost(s, EPISODE_SECONDS[cfg.preset], cfg.workers()))
                      if s.kind == "search" else s)
    graph = graph_stage(stages, cfg.recipe, cfg.seed)
    first = SEED_RANGES["dev"][0]
    policy = cfg.out / POLICY_DIR
    release = {"model": model_name(model.key, cfg.seed), "run": by_name[target].params["run"],
               "graph_file": graph.params["graph"], "search_dir": graph.params.get("search_dir"), "out": str(policy),
               "scene": model.scene, "seeds": [first, first + cfg.card_episodes - 1],
               "label": "development, training scene", "eval_dir": str(cfg.out / CARD_EVAL_DIR),
               "ood_log": str(cfg.out / OOD_LOG_FILE),
               "notes": [f"made by `{shlex.join(cfg.command())}`: {cfg.recipe.summary} (the study's row "
                         f"{row.name!r}, docs/causal_act.md); SOURCE is the model it was fine-tuned from"]}
    card = Stage(RELEASE_STAGE, "release", release, deps=(target, graph.name),
                 outputs=tuple(str(policy / f) for f in ("model.safetensors", "graph_best.npy", "README.md")),
                 result=str(cfg.out / STAGES_DIR / f"{RELEASE_STAGE}.json"))
    return stages + [replace(card, cost_s=rollout_cost(card, EPISODE_SECONDS[cfg.preset], cfg.workers()))]


def graph_stage(stages: list[Stage], recipe: Recipe, seed: int) -> Stage:
    """The stage that makes the graph the recipe's model runs under: its fixed graph's (`ModelSpec.anchor`, e.g.
    the demonstrations') or the search whose g* it was adapted to (or that searched the model itself)."""
    model = recipe.model
    name = (f"graph-{model_name(model.key, seed)}" if model.anchor is not None
            else f"search-{model_name(search_model(model.key), seed)}")
    return next(s for s in stages if s.name == name)


def rollout_episodes(stage: Stage) -> tuple[int, int]:
    """(episodes, how many of them can run at once) of a search or a card's evaluation: a search runs an
    iteration's graphs side by side, one a rollout worker; an evaluation its episodes."""
    p = stage.params
    if stage.kind == "search":
        per = (p.get("search_options") or {}).get("graphs_per_iteration", 1)
        return p["iterations"] * per, per
    first, last = p["seeds"]
    return last - first + 1, last - first + 1


def rollout_cost(stage: Stage, episode_seconds: float, workers: int) -> float:
    episodes, at_once = rollout_episodes(stage)
    return round(episode_seconds * episodes / max(1, min(at_once, workers)), 1)


def time_episode(demos, stages: list[Stage], preset: str, seed: int) -> float:
    """Seconds of one rollout of the recipe's final model on this machine, as a one-thread worker runs it: an
    episode of the training scene (always its full length) by a fresh model of that configuration, after one
    untimed episode (the renderer's start)."""
    import torch

    from causal_act.evaluation.episode import EpisodeWorker, make_env
    from causal_act.evaluation.policy_runner import PolicyRunner
    from causal_act.policies.factory import policy_config
    from causal_act.sim.pipeline import ImagePipeline
    from causal_act.training.speed import build_for_timing

    final = [s for s in stages if s.kind == "train"][-1].params
    config = policy_config(final["policy"], preset, final["overrides"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model = build_for_timing(final["policy"], config, channels_last=False, seed=seed).eval()
        graph = np.ones(config.graph_shape(), np.float32) if getattr(model, "takes_graph", False) else None
        runner = PolicyRunner(model, graph=graph)
        env = make_env(demos.scene["name"], ImagePipeline.from_dict(demos.image_pipeline or {}))
        try:
            with torch.no_grad():
                return min(EpisodeWorker.rollout(env, runner, seed=SEED_RANGES["dev"][0] + i)["seconds"]
                           for i in range(2))
        finally:
            env.close()
    finally:
        torch.set_num_threads(threads)


def describe(stage: Stage, train_steps: int) -> str:
    """What a stage does, in a few words (``train_steps``: a training's steps where it has the study's)."""
    p = stage.params
    if stage.kind == "train":
        source = f", from {Path(p['init_from']).parent.name}" if p.get("init_from") else ""
        fixed = p.get("anchor_graph", "").endswith("_anchor.npy")  # a graph stage's (plan.anchor_file), not g*
        anchor = (", on its fixed graph" if fixed else ", on g*") if p.get("anchor_graph") else ""
        return f"{p['policy']} {p['steps'] or train_steps} steps{source}{anchor}"
    if stage.kind == "graph":
        return "the demonstrations' graph (no rollout)" if p["anchor"] == "demo" else f"graph {p['anchor']}"
    if stage.kind == "search":
        per = (p.get("search_options") or {}).get("graphs_per_iteration", 1)
        return f"{p['iterations']} iterations x {per} graphs = {p['iterations'] * per} episodes"
    first, last = p["seeds"]
    return f"OUT/{POLICY_DIR}, card on {last - first + 1} development episodes of {p['scene']}"


# ------------------------------------------------------------------------------------------- status and settings

DONE, TO_RUN, AGAIN = "done", "to run", "to run again (its input is made anew)"


def stage_status(stages: list[Stage]) -> dict[str, str]:
    """Each stage's status along the chain; a stage run with other parameters (the code's recipe or preset
    changed) is refused, naming the parameters: its OUT belongs to another recipe."""
    status: dict[str, str] = {}
    again = False
    for s in stages:
        if s.is_changed():
            old = json.loads(Path(s.result).read_text()).get("params", {})
            keys = sorted(k for k in set(old) | set(s.params) if old.get(k) != s.params.get(k))
            raise ValueError(f"{s.result}: stage {s.name} was run with other parameters ({', '.join(keys)}); "
                             "use another --out for this recipe")
        if again and s.is_done():
            status[s.name] = AGAIN
        elif s.is_done() and s.outputs_ready():
            status[s.name] = DONE
        else:
            status[s.name] = TO_RUN
            again = True  # a stage made anew makes what reads it stale
    return status


def check_settings(cfg: RobustConfig, episodes: int, write: bool = True) -> None:
    """OUT/robust.json holds the settings OUT was made with: a rerun with others is refused, naming each one."""
    path = cfg.out / SETTINGS_FILE
    new = cfg.settings(episodes)
    try:
        old = json.loads(path.read_text())["settings"]
    except (OSError, ValueError, KeyError):
        old = None
    if old is not None and old != new:
        diff = "; ".join(f"{OPTION.get(k, k)}{' (its episodes)' if k == 'episodes' else ''}: {old.get(k)!r} then, "
                         f"{new.get(k)!r} now" for k in new if old.get(k) != new.get(k))
        raise ValueError(f"{cfg.out} was made with other settings ({diff}); rerun with the same ones to resume, "
                         "or use another --out")
    if old is None and write:
        write_json_atomic(path, {"settings": new, "config": {**asdict(cfg), "data": str(cfg.data),
                                                             "out": str(cfg.out), "recipe": cfg.recipe.method}})


# ----------------------------------------------------------------------------------------------------- estimates

def recorded(stage: Stage) -> dict:
    try:
        return json.loads(Path(stage.result).read_text())
    except (OSError, ValueError):
        return {}


def estimate(stages: list[Stage], status: dict[str, str]) -> dict[str, float]:
    """Seconds each stage takes: a finished one what it took; the others their cost scaled by the finished
    stages of their group (trainings; rollouts: search and card) that ran in one piece: sum taken / sum
    estimated."""
    taken, estimated = {}, {}
    for s in stages:
        r = recorded(s)
        if status[s.name] == DONE and r.get("estimated_s") and not (r.get("result") or {}).get("resumed"):
            group = GROUPS[s.kind]
            taken[group] = taken.get(group, 0.0) + r["wall_seconds"]
            estimated[group] = estimated.get(group, 0.0) + r["estimated_s"]
    out = {}
    for s in stages:
        if status[s.name] == DONE and recorded(s).get("wall_seconds") is not None:
            out[s.name] = float(recorded(s)["wall_seconds"])
        else:
            group = GROUPS[s.kind]
            out[s.name] = s.cost_s * (taken[group] / estimated[group] if estimated.get(group) else 1.0)
    return out


def timed(stages: list[Stage], status: dict[str, str], threads: int, log=print) -> list[Stage]:
    """The trainings still to run costed by their step timed on this machine at ``threads`` threads."""
    return measure_training_costs(stages, jobs=1, threads=threads, log=log,
                                  only={s.name for s in stages if status[s.name] != DONE})


def act_training(stages: list[Stage]) -> Stage:
    return next(s for s in stages if s.kind == "train" and s.params["policy"] == "act")


def format_robust_plan(stages: list[Stage], status: dict[str, str], seconds: dict[str, float], basis: str,
                       train_steps: int) -> str:
    """The --dry-run table: each stage, what it does, its status and time; the total left, and the whole way
    against ACT's training alone."""
    width = max(len(s.name) for s in stages)
    what = {s.name: describe(s, train_steps) for s in stages}
    wide = max(len(w) for w in what.values())
    lines = [f"{'stage':<{width}}  {'what':<{wide}}  {'time':>7}  status"]
    for s in stages:
        lines.append(f"{s.name:<{width}}  {what[s.name]:<{wide}}  {format_duration(seconds[s.name]):>7}  "
                     f"{status[s.name]}")
    left = sum(seconds[s.name] for s in stages if status[s.name] != DONE)
    total = sum(seconds.values())
    act = seconds[act_training(stages).name]
    lines.append(f"{sum(status[s.name] != DONE for s in stages)} of {len(stages)} stages to run, about "
                 f"{format_duration(left)} left; the whole way {format_duration(total)}, {total / act:.1f}x ACT's "
                 f"training alone ({format_duration(act)}) ({basis})")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------- run

def run_robust(cfg: RobustConfig, timing: bool = True, dry_run: bool = False, log=print) -> dict:
    """Plan, then (unless ``dry_run``) run the stages not done, in order, each with its progress bar; returns
    {"ran": [...], "skipped": [...], "policy": OUT/policy, "seconds": {stage: s}}."""
    from causal_act.study.runner import execute_stage, write_stage_result  # torch: only when run
    from causal_act.utils.cpu_share import initial_thread_choice

    demos = read_demonstrations(cfg.data, cfg.recipe.model.scene)
    episodes = len(demos)
    check_settings(cfg, episodes, write=not dry_run)
    stages = plan_robust(cfg, episodes)
    status = stage_status(stages)
    threads = cfg.threads or initial_thread_choice().threads
    basis = "from the preset's record: its training step and episode times"
    if timing and any(status[s.name] != DONE for s in stages):
        stages = timed(stages, status, threads, log=log)
        episode_s = time_episode(demos, stages, cfg.preset, cfg.seed)
        log(f"  an episode: {episode_s:.2f} s (one thread; {cfg.workers()} rollout worker(s))")
        stages = [replace(s, cost_s=rollout_cost(s, episode_s, cfg.workers())) if s.kind in ("search", "release")
                  and status[s.name] != DONE else s for s in stages]
        basis = f"timed on this machine now: training steps at {threads} thread(s), an episode"
    seconds = estimate(stages, status)
    train_steps = cfg.study(episodes).train_steps()
    log(format_robust_plan(stages, status, seconds, basis, train_steps))
    report = {"ran": [], "skipped": [s.name for s in stages if status[s.name] == DONE],
              "policy": str(cfg.out / POLICY_DIR), "seconds": seconds}
    if dry_run:
        return report
    started = _now()
    for i, s in enumerate(stages, 1):
        if status[s.name] == DONE:
            continue
        if status[s.name] == AGAIN:  # its input was made anew: what it made is of another model, moved aside
            if s.kind in MADE_IN:  # (the card's evaluation is moved aside by its checkpoint's checksum)
                supersede(s.params[MADE_IN[s.kind]])
            Path(s.result).unlink()
        left = sum(seconds[t.name] for t in stages[i - 1:] if status[t.name] != DONE)
        log(f"[{i}/{len(stages)}] {s.name}: {describe(s, train_steps)}; about {format_duration(seconds[s.name])}, "
            f"{format_duration(left)} left in all")
        record = execute_stage(s.to_dict(), cfg.threads or 0, {}, progress=True)
        write_stage_result(s, {**record, "estimated_s": round(seconds[s.name], 1)})
        status[s.name] = DONE
        report["ran"].append(s.name)
        seconds = estimate(stages, status)
        log(f"[{i}/{len(stages)}] {s.name} done in {format_duration(record['wall_seconds'])}")
    total = sum(seconds.values())
    act = seconds[act_training(stages).name]
    log(f"{cfg.out / POLICY_DIR}: the policy, its graph (graph_best.npy) and model card (README.md); the whole way "
        f"{format_duration(total)} of stage time, {total / act:.1f}x ACT's training ({format_duration(act)})")
    report["seconds"] = seconds
    _add_session(cfg.out / SETTINGS_FILE, {
        "started": started, "finished": _now(), "ran": report["ran"], "stage_seconds": seconds,
        "total_seconds": round(total, 1), "act_training_seconds": act, "over_act_training": round(total / act, 3),
        "machine": machine_info(), "commit": git_commit()})
    return report


def _add_session(path: Path, session: dict) -> None:
    """robust.json keeps one entry a run: what it ran, every stage's time (a finished one's measured), the
    whole way against ACT's training, on which machine."""
    doc = json.loads(path.read_text())
    write_json_atomic(path, {**doc, "sessions": [*doc.get("sessions", []), session]})


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")

