"""The study's job graph: every stage the paper's two tables need, and which of them must run now.

A stage is *done* when its small result JSON exists under OUT/stages/ (committed with the results) and was
made with the parameters the stage has now. A training's parameters include the fully resolved policy
config and schedule, so changing a preset makes its trainings *changed*, and with them every stage downstream
(searches, evaluations): they rerun, and the superseded run folders are moved aside, never deleted. Planning
is make-like and goes backwards from the tables: a stage is needed when a needed stage depends on it and it is
not done, or is done but its outputs are gone (a fresh clone has OUT but not the datasets and checkpoints
under WORK). So a finished evaluation never retrains its model, and a missing one retrains only what it reads.
"""

from __future__ import annotations

import glob
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from causal_act.seeds import SEED_RANGES

KINDS = ("record", "train", "search", "eval", "tables")
STAGES_DIR = "stages"
GRAPHS_DIR = "graphs"
EVALS_DIR = "evals"
OOD_LOG_FILE = "ood_log.jsonl"
STUDY_FILE = "study.json"
ID_SCENE = "distractors"  # the training scene of ACT and Causal-ACT
OOD_SCENE = "clean"  # the paper's out-of-distribution test scene
CAMERA_SIZE = (480, 640)  # the paper's top camera: every preset renders at this size, then area-downsamples
DR_KS = ("inf", "6", "3", "0")  # the paper's domain-randomization exponents, in its table order
DEFAULT_EPISODES = 50
DEFAULT_EVAL_EPISODES = 200
DEFAULT_SEARCH_ITERATIONS = 50
DEFAULT_RANDOM_GRAPHS = 5

# Rough costs on the 2-core CPU machine (docs/benchmarks.md, docs/cpu_preset.md), only for --dry-run estimates.
RECORD_SECONDS_PER_EPISODE = 10.0  # renders at 480 x 640 every step
TRAIN_SECONDS_PER_STEP = {"cpu": 0.4, "cpu-3k": 1.14, "paper": 9.6}
EPISODE_SECONDS = {"cpu": 1.0, "cpu-3k": 1.0, "paper": 3.0}  # one policy rollout (eval or search)
TABLES_SECONDS = 5.0


@dataclass(frozen=True)
class ModelSpec:
    """A trained model of the study: which policy, on which scene's demonstrations."""

    key: str
    policy: str
    scene: str


@dataclass(frozen=True)
class MethodSpec:
    """A row of the paper's tables: a model, the graph it is evaluated under, and whether it has an ID column."""

    name: str
    alias: str
    model: str
    graph: str | None = None
    with_id: bool = True


MODELS: dict[str, ModelSpec] = {
    "act": ModelSpec("act", "act", ID_SCENE),
    "causal": ModelSpec("causal", "causal-act", ID_SCENE),
    **{f"dr{k}": ModelSpec(f"dr{k}", "act", f"randomized:{k}") for k in DR_KS},
}
METHODS: tuple[MethodSpec, ...] = (
    MethodSpec("ACT", "act", "act"),
    MethodSpec("Causal-ACT", "causal", "causal", graph="best"),
    *(MethodSpec(f"ACT + DR (k={k})", f"dr{k}", f"dr{k}") for k in DR_KS),
    MethodSpec("Causal-ACT (random graph)", "random", "causal", graph="random", with_id=False),
    MethodSpec("Causal-ACT (full graph)", "full", "causal", graph="full", with_id=False),
)
TABLE1_METHODS = ("ACT", "Causal-ACT")
METHOD_NAMES = tuple(m.name for m in METHODS)


def method_by_name(text: str) -> MethodSpec:
    """A method by its paper name or short alias (case-insensitive); ValueError naming the valid ones."""
    for m in METHODS:
        if text.lower() in (m.name.lower(), m.alias):
            return m
    valid = ", ".join(f"{m.alias} ({m.name!r})" for m in METHODS)
    raise ValueError(f"unknown method {text!r}; one of {valid}")


def scene_tag(scene: str) -> str:
    return scene.replace(":", "_")


def recording_pipeline(preset: str, overrides: dict | None = None) -> dict:
    """How a preset's demonstrations are imaged: its policy's image size, rendered at the camera's 480 x 640 and
    area-downsampled (the one place the study decides this; the checkpoint then carries it to evaluation)."""
    from causal_act.policies.factory import policy_config

    size = tuple(policy_config("act", preset, {k: v for k, v in (overrides or {}).items()
                                               if k == "image_size"}).image_size)
    factor = min(CAMERA_SIZE[0] // size[0], CAMERA_SIZE[1] // size[1])
    render = (size[0] * factor, size[1] * factor) if factor >= 1 else size
    return {"image_size": size, "render_size": render, "quality": "fast"}


@dataclass(frozen=True)
class Stage:
    """One job of the study. ``result`` is its small JSON under OUT/stages (its presence = done); ``outputs``
    are what its dependents read (a done stage whose outputs are missing is rerun when something needs it)."""

    name: str
    kind: str
    params: dict = field(hash=False)
    deps: tuple[str, ...] = ()
    cost_s: float = 0.0
    outputs: tuple[str, ...] = ()
    result: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"stage {self.name}: kind must be one of {KINDS}, got {self.kind!r}")

    def is_done(self) -> bool:
        return Path(self.result).is_file()

    def is_changed(self) -> bool:
        """Done, but with other parameters than the stage has now (JSON-compared)."""
        if not self.is_done():
            return False
        try:
            old = json.loads(Path(self.result).read_text()).get("params", {})
        except (OSError, ValueError):
            return True
        if self.kind == "train":
            old = _with_trained_config(old)
        return old != json.loads(json.dumps(self.params))

    def outputs_ready(self) -> bool:
        """Whether what dependents read is on disk."""
        if self.kind == "record":
            return len(glob.glob(str(Path(self.outputs[0]) / "episode_*.hdf5"))) >= self.params["episodes"]
        return all(Path(p).exists() for p in self.outputs)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class StudyConfig:
    """Everything that fixes a study's stages. ``overrides``/``pipeline`` exist for tiny studies (tests)."""

    preset: str
    train_seeds: tuple[int, ...]
    out: Path
    work: Path
    episodes: int = DEFAULT_EPISODES
    eval_episodes: int = DEFAULT_EVAL_EPISODES
    search_iterations: int = DEFAULT_SEARCH_ITERATIONS
    random_graphs: int = DEFAULT_RANDOM_GRAPHS
    steps: int | None = None
    methods: tuple[str, ...] = METHOD_NAMES
    overrides: dict = field(default_factory=dict, hash=False)
    pipeline: dict | None = field(default=None, hash=False)

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "work", Path(self.work))
        object.__setattr__(self, "train_seeds", tuple(int(s) for s in self.train_seeds))
        object.__setattr__(self, "methods", tuple(method_by_name(m).name for m in self.methods))
        if not self.train_seeds or len(set(self.train_seeds)) != len(self.train_seeds):
            raise ValueError(f"train seeds must be distinct and at least one; got {list(self.train_seeds)}")
        for name in ("episodes", "eval_episodes", "search_iterations", "random_graphs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1; got {self.steps}")
        if self.preset not in TRAIN_SECONDS_PER_STEP:
            raise ValueError(f"unknown preset {self.preset!r}; one of {sorted(TRAIN_SECONDS_PER_STEP)}")
        if self.eval_episodes > SEED_RANGES["eval"][1] - SEED_RANGES["eval"][0]:
            raise ValueError(f"eval_episodes {self.eval_episodes} exceeds the final-evaluation seed range")

    def image_pipeline(self) -> dict:
        return dict(self.pipeline) if self.pipeline is not None else recording_pipeline(self.preset, self.overrides)

    def eval_seeds(self) -> list[int]:
        """The same seeds for every row and scene: paired comparisons."""
        first = SEED_RANGES["eval"][0]
        return list(range(first, first + self.eval_episodes))

    def search_seeds(self) -> tuple[int, int]:
        first = SEED_RANGES["search"][0]
        return first, first + self.search_iterations - 1

    def data_seeds(self) -> tuple[int, int]:
        first = SEED_RANGES["data"][0]
        return first, first + self.episodes - 1  # the expert succeeds on every seed; failures would extend it

    def train_steps(self) -> int:
        from causal_act.data.training_set import split_episodes
        from causal_act.policies.factory import policy_config
        from causal_act.training.presets import schedule_preset

        if self.steps is not None:
            return self.steps
        batch = policy_config("act", self.preset, self.overrides).batch_size
        return schedule_preset(self.preset).total_steps(len(split_episodes(self.episodes)[0]), batch)

    def describe(self) -> dict:
        d = asdict(self)
        d.update(out=str(self.out), work=str(self.work), image_pipeline=self.image_pipeline(),
                 train_steps=self.train_steps())
        return d


def build_plan(preset: str, train_seeds, out, work, episodes: int = DEFAULT_EPISODES,
               eval_episodes: int = DEFAULT_EVAL_EPISODES, **options) -> list[Stage]:
    """Every stage the tables need for the selected methods, in dependency order (options: StudyConfig's)."""
    return plan_stages(StudyConfig(preset=preset, train_seeds=tuple(train_seeds), out=out, work=work,
                                   episodes=episodes, eval_episodes=eval_episodes, **options))


def trained_config(policy: str, preset: str, overrides: dict) -> dict:
    """What a training stage trains, fully resolved: a change of preset shows up as changed parameters."""
    from causal_act.policies.factory import policy_config
    from causal_act.training.presets import schedule_preset

    return json.loads(json.dumps({"policy_config": policy_config(policy, preset, overrides).to_dict(),
                                  "schedule": schedule_preset(preset).to_dict()}))


def run_trained_config(run: Path) -> dict | None:
    """What a run folder really trained (from its run.json), in `trained_config`'s form; None if unknown."""
    try:
        info = json.loads((Path(run) / "run.json").read_text())
        return {"policy_config": info["policy_config"], "schedule": info["plan"]["schedule"]}
    except (OSError, ValueError, KeyError):
        return None


def _with_trained_config(params: dict) -> dict:
    """A training result from before the resolved config was part of the parameters: take it from the run's
    own run.json, so an unchanged preset does not retrain it."""
    if "policy_config" in params:
        return params
    return {**params, **(run_trained_config(params["run"]) or {})}


def model_name(model: str, seed: int) -> str:
    return f"{model}_s{seed}"


def eval_file(out: Path, method: MethodSpec, seed: int, split: str) -> Path:
    return out / EVALS_DIR / f"{method.alias}_s{seed}_{split}.json"


def plan_stages(cfg: StudyConfig) -> list[Stage]:
    """The full job graph of ``cfg`` (records, trainings, searches, evaluations, tables)."""
    out, work, preset = cfg.out, cfg.work, cfg.preset
    methods = [method_by_name(m) for m in cfg.methods]
    pipeline = cfg.image_pipeline()
    episode_s = EPISODE_SECONDS[preset]
    stages: dict[str, Stage] = {}

    def add(name: str, kind: str, params: dict, deps=(), cost=0.0, outputs=()) -> str:
        if name not in stages:
            stages[name] = Stage(name, kind, params, tuple(deps), round(float(cost), 1), tuple(str(p) for p in outputs),
                                 str(out / STAGES_DIR / f"{name}.json"))
        return name

    def record(scene: str) -> str:
        data = work / "data" / scene_tag(scene)
        return add(f"record-{scene_tag(scene)}", "record",
                   {"scene": scene, "episodes": cfg.episodes, "data": str(data), "seed_start": cfg.data_seeds()[0],
                    **pipeline},
                   cost=RECORD_SECONDS_PER_EPISODE * cfg.episodes, outputs=[data])

    def train(model: ModelSpec, seed: int) -> str:
        name = model_name(model.key, seed)
        run = work / "runs" / name
        steps = cfg.train_steps()
        return add(f"train-{name}", "train",
                   {"model": name, "policy": model.policy, "preset": preset, "seed": seed, "steps": cfg.steps,
                    "data": str(work / "data" / scene_tag(model.scene)), "run": str(run),
                    "overrides": dict(cfg.overrides), **trained_config(model.policy, preset, cfg.overrides)},
                   deps=[record(model.scene)], cost=TRAIN_SECONDS_PER_STEP[preset] * steps,
                   outputs=[run / "best" / "config.json", run / "summary.json"])

    def search(model: ModelSpec, seed: int) -> str:
        name = model_name(model.key, seed)
        graph = out / GRAPHS_DIR / f"{name}.npy"
        return add(f"search-{name}", "search",
                   {"model": name, "run": str(work / "runs" / name), "iterations": cfg.search_iterations,
                    "seed_start": cfg.search_seeds()[0], "search_dir": str(work / "search" / name),
                    "graph": str(graph), "ood_log": str(out / OOD_LOG_FILE)},
                   deps=[train(model, seed)], cost=episode_s * cfg.search_iterations, outputs=[graph])

    rows = []
    for method in methods:
        model = MODELS[method.model]
        for seed in cfg.train_seeds:
            splits = (("id", model.scene), ("ood", OOD_SCENE)) if method.with_id else (("ood", OOD_SCENE),)
            for split, scene in splits:
                deps = [train(model, seed)]
                params = {"method": method.name, "train_seed": seed, "split": split, "scene": scene,
                          "run": str(work / "runs" / model_name(model.key, seed)), "graph_spec": method.graph,
                          "seeds": [cfg.eval_seeds()[0], cfg.eval_seeds()[-1]],
                          "eval_dir": str(work / "evals" / f"{method.alias}_s{seed}_{split}"),
                          "file": str(eval_file(out, method, seed, split)), "ood_log": str(out / OOD_LOG_FILE),
                          "why": f"study {preset}: final {split.upper()} row {method.name!r}, train seed {seed}"}
                graphs = 1
                if method.graph == "best":
                    deps.append(search(model, seed))
                    params["graph_file"] = str(out / GRAPHS_DIR / f"{model_name(model.key, seed)}.npy")
                elif method.graph == "random":
                    params["graph_spec"] = f"random:{cfg.random_graphs}"
                    graphs = cfg.random_graphs
                name = add(f"eval-{method.alias}_s{seed}-{split}", "eval", params, deps=deps,
                           cost=episode_s * cfg.eval_episodes * graphs, outputs=[params["file"]])
                rows.append(name)
    all_rows = [{"method": m.name, "train_seed": s, "split": split, "file": str(eval_file(out, m, s, split))}
                for m in METHODS for s in cfg.train_seeds for split in (("id", "ood") if m.with_id else ("ood",))]
    add("tables", "tables", {"out": str(out), "rows": all_rows, "preset": preset,
                             "train_seeds": list(cfg.train_seeds)},
        deps=rows, cost=TABLES_SECONDS, outputs=[out / "table1.md", out / "table2.md"])
    return _topological(list(stages.values()))


def _topological(stages: list[Stage]) -> list[Stage]:
    by_name = {s.name: s for s in stages}
    order: list[Stage] = []
    seen: set[str] = set()

    def visit(s: Stage) -> None:
        if s.name in seen:
            return
        seen.add(s.name)
        for d in s.deps:
            visit(by_name[d])
        order.append(s)

    for s in stages:
        visit(s)
    return order


# Status of a stage in a plan.
DONE = "done"
NEEDED = "needed"
RERUN = "rerun (outputs missing)"
CHANGED = "rerun (parameters changed)"
NOT_NEEDED = "not needed (its dependents are done)"


def plan_status(stages: list[Stage]) -> dict[str, str]:
    """Backwards from the tables: each stage's status (DONE, NEEDED, RERUN, CHANGED or NOT_NEEDED)."""
    dependents: dict[str, list[str]] = {s.name: [] for s in stages}
    for s in stages:
        for d in s.deps:
            dependents[d].append(s.name)
    # Forwards first: a changed stage makes everything downstream of it changed too.
    changed: set[str] = set()
    for s in stages:
        if s.kind != "tables" and s.is_done() and (s.is_changed() or changed & set(s.deps)):
            changed.add(s.name)
    status: dict[str, str] = {}
    for s in reversed(stages):  # dependents come later in topological order: they are decided first
        done = s.is_done() and s.name not in changed
        wanted = s.kind == "tables" or any(status[t] in TO_RUN for t in dependents[s.name])
        if s.name in changed:  # its result is stale, whatever needs it now
            status[s.name] = CHANGED
        elif not wanted:
            status[s.name] = DONE if done else NOT_NEEDED
        elif s.kind == "tables" or not done:  # the tables are rebuilt on every run: they are cheap
            status[s.name] = NEEDED
        elif not s.outputs_ready():
            status[s.name] = RERUN
        else:
            status[s.name] = DONE
    return status


TO_RUN = (NEEDED, RERUN, CHANGED)


def needed_stages(stages: list[Stage]) -> list[Stage]:
    status = plan_status(stages)
    return [s for s in stages if status[s.name] in TO_RUN]


def format_plan(stages: list[Stage]) -> str:
    """The --dry-run table: every stage, its status and estimated cost, and the total still to run."""
    status = plan_status(stages)
    width = max(len(s.name) for s in stages)
    lines = [f"{'stage':<{width}}  {'est. cost':>10}  status"]
    todo = 0.0
    for s in stages:
        st = status[s.name]
        if st in TO_RUN:
            todo += s.cost_s
        lines.append(f"{s.name:<{width}}  {format_duration(s.cost_s):>10}  {st}")
    n = sum(1 for s in stages if status[s.name] in TO_RUN)
    lines.append(f"{n} of {len(stages)} stages to run, about {format_duration(todo)} of work, one job at a time "
                 f"(estimated from the benchmarks of the 2-core CPU machine)")
    return "\n".join(lines)


def format_duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# The quickstart's study: every kind of stage, small enough for ~10 minutes on 2 CPU cores. Its numbers are noise.
QUICKSTART_STUDY = dict(
    preset="cpu", train_seeds=(0,), episodes=3, eval_episodes=5, steps=100, search_iterations=5, random_graphs=2,
    methods=("ACT", "Causal-ACT", "ACT + DR (k=0)", "Causal-ACT (random graph)", "Causal-ACT (full graph)"),
)
