"""A stage of the study (one job), when it is done or changed, and which stages of a plan must run now.

A stage is *done* when its small result JSON exists under OUT/stages/ and was made with the parameters the
stage has now; see `plan` for how the stages are laid out.
"""

from __future__ import annotations

import glob
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from causal_act.policies.factory import policy_config, policy_config_class
from causal_act.training.presets import schedule_preset

KINDS = ("record", "train", "search", "eval", "tables", "graph", "suite", "release")  # release: `causal-act robust`
REPORT_KINDS = ("tables", "suite")  # what the plan works backwards from: the study's reports, rebuilt every run
STAGES_DIR = "stages"  # OUT/stages/NAME.json: a stage's result, its presence = done
WEIGHTS_KEY = "weights_sha256"  # a training's result: the SHA-256 of the model its dependents read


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
            record = json.loads(Path(self.result).read_text())
            old = record.get("params", {})
        except (OSError, ValueError):
            return True
        if self.kind == "train":
            old = with_new_field_defaults(_with_trained_config(old), self.params)
            if "precision" not in old and "precision" in record.get("result", {}):
                old = {**old, "precision": record["result"]["precision"]}  # from before precision was a parameter
        return _what(old) != _what(json.loads(json.dumps(self.params)))

    def recorded_weights(self) -> str | None:
        """A done training's weights digest as its record has it (None: not done, or recorded before digests)."""
        try:
            return json.loads(Path(self.result).read_text())["result"].get(WEIGHTS_KEY)
        except (OSError, ValueError, KeyError, AttributeError):
            return None

    def outputs_ready(self) -> bool:
        """Whether what dependents read is on disk."""
        if self.kind == "record":
            return len(glob.glob(str(Path(self.outputs[0]) / "episode_*.hdf5"))) >= self.params["episodes"]
        return all(Path(p).exists() for p in self.outputs)

    def to_dict(self) -> dict:
        return asdict(self)


# Where a stage reads and writes, not what it computes: a study moved to other folders (another clone, another
# --out or --work) is the same study, so these keys are left out when a stage's parameters are compared.
LOCATION_KEYS = frozenset({"data", "run", "eval_dir", "file", "ood_log", "graph_file", "search_dir", "graph", "out",
                           "anchor_graph"})


def _what(params: dict) -> dict:
    return {k: v for k, v in params.items() if k not in LOCATION_KEYS}


def trained_config(policy: str, preset: str, overrides: dict) -> dict:
    """What a training stage trains, fully resolved: a change of preset shows up as changed parameters."""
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


def with_new_field_defaults(old: dict, params: dict) -> dict:
    """A training result from before some policy config fields existed: those fields, where the plan has them at
    their defaults (which reproduce what the run trained, e.g. graph_site="features"), count as unchanged."""
    old_config, new_config = old.get("policy_config"), params.get("policy_config")
    if not isinstance(old_config, dict) or not isinstance(new_config, dict):
        return old
    defaults = {f.name: f.default for f in fields(policy_config_class(params["policy"]))}
    added = {k: v for k, v in new_config.items()
             if k not in old_config and k in defaults and json.loads(json.dumps(defaults[k])) == v}
    return {**old, "policy_config": {**old_config, **added}} if added else old


# Status of a stage in a plan.
DONE = "done"
NEEDED = "needed"
RERUN = "rerun (outputs missing)"
CHANGED = "rerun (parameters changed)"
RETRAINED = "rerun (its model is trained again)"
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
        if s.kind not in REPORT_KINDS and s.is_done() and (s.is_changed() or changed & set(s.deps)):
            changed.add(s.name)
    # A training rerun because its checkpoint is gone (a fresh machine) makes a new model: bit-exact only on the
    # same kind of CPU, so whatever measured the old model (its search, its evaluations) is measured again.
    retrained: set[str] = set()
    while True:
        status = _backwards(stages, dependents, changed, retrained)
        more = {d.name for s in stages if s.kind == "train" and status[s.name] == RERUN
                for d in dependents_of(s.name, stages)} - retrained
        if not more:
            return status
        retrained |= more


def _backwards(stages, dependents, changed, retrained) -> dict[str, str]:
    status: dict[str, str] = {}
    for s in reversed(stages):  # dependents come later in topological order: they are decided first
        done = s.is_done() and s.name not in changed
        wanted = s.kind in REPORT_KINDS or any(status[t] in TO_RUN for t in dependents[s.name])
        if s.name in changed:  # its result is stale, whatever needs it now
            status[s.name] = CHANGED
        elif s.name in retrained:
            status[s.name] = RETRAINED if done else NEEDED
        elif not wanted:
            status[s.name] = DONE if done else NOT_NEEDED
        elif s.kind in REPORT_KINDS or not done:  # the tables are rebuilt on every run: they are cheap
            status[s.name] = NEEDED
        elif not s.outputs_ready():
            status[s.name] = RERUN
        else:
            status[s.name] = DONE
    return status


def dependents_of(name: str, stages) -> list[Stage]:
    """Stages (among ``stages``) that need ``name`` directly or indirectly, except the reports (tables, suite)."""
    stages = list(stages)
    out: list[Stage] = []
    frontier = {name}
    while frontier:
        nxt = {s.name for s in stages if s.kind not in REPORT_KINDS and frontier & set(s.deps) and s not in out}
        out += [s for s in stages if s.name in nxt and s not in out]
        frontier = nxt
    return out


TO_RUN = (NEEDED, RERUN, CHANGED, RETRAINED)


def stage_ready(stage: Stage, names: set[str], settled: set[str]) -> bool:
    """Whether ``stage`` may start when ``names`` are the stages of this run and ``settled`` have finished: its
    dependencies among them are settled; the reports (the tables, the suite's; each named after its kind), built
    from whatever rows exist, once everything else is. The runner's rule, and the --dry-run's simulation of it."""
    if stage.kind in REPORT_KINDS:
        return all(n in settled for n in names if n not in REPORT_KINDS)
    return all(d in settled for d in stage.deps if d in names)


def needed_stages(stages: list[Stage]) -> list[Stage]:
    status = plan_status(stages)
    return [s for s in stages if status[s.name] in TO_RUN]
