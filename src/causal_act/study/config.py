"""What fixes a study: its preset, training seeds, folders and sizes (`StudyConfig`), and how it images data."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from causal_act.policies.factory import policy_config
from causal_act.presets import get_preset
from causal_act.seeds import SEED_RANGES
from causal_act.sim.constants import CAMERA_SIZE  # every preset renders at the camera's size, then area-downsamples
from causal_act.study.methods import METHOD_NAMES, method_by_name
from causal_act.training.presets import schedule_preset

DEFAULT_EPISODES = 50
DEFAULT_EVAL_EPISODES = 200
DEFAULT_SEARCH_ITERATIONS = 50
# Graphs of the random-graph row, each on all the row's seeds: enough to place the searched graph's OOD transfer
# within the distribution of random graphs of the training distribution (its percentile), not only against
# their mean (search_vs_random.md).
STUDY_RANDOM_GRAPHS = 20  # (`eval --graph random` alone defaults to fewer)


def study_precision(preset: str) -> str:
    """The precision every training of a study runs at (the preset record's `study_precision`), fixed per preset
    so that its models are trained alike on any machine: `--precision auto` would pick bf16 on a CPU with AMX
    (3.5x fp32's matmul speed there) and fp32 elsewhere, and a study's seeds would then differ in more than their
    seed. The cpu studies train in fp32, as every finished training of results/cpu did; the paper preset runs on
    CUDA, where auto means bf16."""
    return get_preset(preset).study_precision


def recording_pipeline(preset: str, overrides: dict | None = None) -> dict:
    """How a preset's demonstrations are imaged: its policy's image size, rendered at the camera's 480 x 640 and
    area-downsampled (the one place the study decides this; the checkpoint then carries it to evaluation)."""
    size = tuple(policy_config("act", preset, {k: v for k, v in (overrides or {}).items()
                                               if k == "image_size"}).image_size)
    factor = min(CAMERA_SIZE[0] // size[0], CAMERA_SIZE[1] // size[1])
    render = (size[0] * factor, size[1] * factor) if factor >= 1 else size
    return {"image_size": size, "render_size": render, "quality": "fast"}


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
    random_graphs: int = STUDY_RANDOM_GRAPHS
    steps: int | None = None
    methods: tuple[str, ...] = METHOD_NAMES
    # Issue 44: every row also on each shift of the suite's final split (suite_episodes of the final seeds, the
    # first ones of eval_episodes': paired with the ID and clean rows), and suite.json
    suite: bool = False
    suite_episodes: int | None = None  # None: eval_episodes
    overrides: dict = field(default_factory=dict, hash=False)
    pipeline: dict | None = field(default=None, hash=False)

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "work", Path(self.work))
        object.__setattr__(self, "train_seeds", tuple(int(s) for s in self.train_seeds))
        object.__setattr__(self, "methods", tuple(method_by_name(m).name for m in self.methods))
        if not self.train_seeds or len(set(self.train_seeds)) != len(self.train_seeds):
            raise ValueError(f"train seeds must be distinct and at least one; got {list(self.train_seeds)}")
        if self.suite_episodes is None:
            object.__setattr__(self, "suite_episodes", self.eval_episodes)
        for name in ("episodes", "eval_episodes", "search_iterations", "random_graphs", "suite_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1; got {self.steps}")
        get_preset(self.preset)  # ValueError naming the valid presets
        if self.eval_episodes > SEED_RANGES["eval"][1] - SEED_RANGES["eval"][0]:
            raise ValueError(f"eval_episodes {self.eval_episodes} exceeds the final-evaluation seed range")
        if self.suite_episodes > self.eval_episodes:
            raise ValueError(f"suite_episodes {self.suite_episodes} must be <= eval_episodes {self.eval_episodes} "
                             "(the suite's seeds are the first of the rows' final seeds)")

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
        # Here, not at the top: training_set imports torch, and `causal-act --help` imports this module.
        from causal_act.data.training_set import split_episodes

        if self.steps is not None:
            return self.steps
        batch = policy_config("act", self.preset, self.overrides).batch_size
        return schedule_preset(self.preset).total_steps(len(split_episodes(self.episodes)[0]), batch)

    def describe(self) -> dict:
        d = asdict(self)
        d.update(out=str(self.out), work=str(self.work), image_pipeline=self.image_pipeline(),
                 train_steps=self.train_steps())
        return d


# The quickstart's second part: every kind of stage at the smallest sizes that run them (2 demonstrations: one to
# train on, one to validate), rendered directly at the cpu preset's 120 x 160 (the study renders 480 x 640 and
# downsamples), so that with the shipped policies' part 1 the quickstart fits 10 minutes on the slowest 2-core
# machine (here: about 65 s of CPU, against 136 s at 3 demonstrations, 100 steps and 5 episodes). Its numbers are
# noise.
QUICKSTART_STUDY = dict(
    preset="cpu", train_seeds=(0,), episodes=2, eval_episodes=3, steps=20, search_iterations=3, random_graphs=2,
    methods=("ACT", "Causal-ACT", "ACT + DR (k=0)", "Causal-ACT (random graph)", "Causal-ACT (full graph)"),
    pipeline={"image_size": (120, 160), "render_size": (120, 160), "quality": "fast"},
)
