"""The bookkeeping every rollout job (an evaluation, a graph search) shares: its settings key, its resumable
JSONL ledger of episodes, and the OOD log.

- The settings key (`utils.io.settings_key`) is a short hash of everything that makes two jobs the same
  (checkpoint, scene, graph, query mode, image pipeline, ...). Each ledger line carries it; a rerun reuses only
  the lines of its own key, so a killed job resumes and a job with other settings in the same folder starts
  afresh.
- An evaluation's folder holds one evaluation: `check_out_dir` refuses a folder whose summary is of another
  checkpoint (`evaluation_of_another_checkpoint`) or of the same one under other settings.
- The OOD log records every look at a test scene (`clean`, the shift suite's final split) and at the
  development shift (`DEV_SHIFT_SCENE`) with a reason, so that how often each was looked at is on record. A scene
  is one of them by its content (`logged_scene`), not by its name: a scene file with the layout of ``clean`` is
  logged as ``clean``, a file that only calls itself ``clean`` is not.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

from causal_act.policies.loaded import LoadedPolicy
from causal_act.seeds import LOGGED_SCENES, is_test_scene
from causal_act.sim.scene import Scene, load_scene, scene_content_key
from causal_act.utils.io import append_jsonl, read_jsonl

DEFAULT_OOD_LOG = Path("results/ood_log.jsonl")
SUMMARY_FILE = "summary.json"  # an evaluation's summary (`causal_act.evaluation.evaluate`), in its out_dir
SETTINGS_KEY = "settings_key"  # the ledger field that names a line's settings


def resumed_records(path: str | Path, key: str, by: str) -> tuple[dict[Any, dict], int]:
    """The ledger lines of settings `key`, by their field `by` (a repeated one: the last line wins), and how
    many lines of other settings the ledger also holds."""
    lines = read_jsonl(path)
    same = [r for r in lines if r.get(SETTINGS_KEY) == key]
    return {r.get(by): r for r in same}, len(lines) - len(same)


@functools.cache
def _logged_content_keys() -> dict[str, str]:
    from causal_act.sim.suite import suite_scenes  # the suite's final split: test scenes too

    names = (*LOGGED_SCENES, *suite_scenes("final"))
    return {scene_content_key(load_scene(name)): name for name in reversed(names)}


def logged_scene(scene: Scene | str) -> str | None:
    """The logged scene (the OOD test scene, the development shift, a shift of the suite's final split) whose
    content `scene` (a Scene, or a scene name or file for `load_scene`) has, whatever it is called; else None."""
    scene = scene if isinstance(scene, Scene) else load_scene(scene)
    return _logged_content_keys().get(scene.identity.content_key)


def held_out_scene(scene: Scene | str) -> str | None:
    """The test scene (`clean`, a final suite shift) whose content `scene` has, else None: nothing may be chosen
    there (a search refuses it), and every use is logged."""
    name = logged_scene(scene)
    return name if name is not None and is_test_scene(name) else None


def log_ood(ood_log: str | Path | None, scene: Scene | str, record: dict[str, Any]) -> None:
    """Append `record` to the OOD log when the scene has the content of a logged scene (`logged_scene`) and a
    log is given; its "scene" is that scene's name (with the name the scene gave itself as "scene_name" when that
    differs)."""
    if ood_log is None:
        return
    scene = scene if isinstance(scene, Scene) else load_scene(scene)
    name = logged_scene(scene)
    if name is not None:
        append_jsonl(ood_log, {**record, "scene": name} | ({"scene_name": scene.name} if scene.name != name else {}))


# ----------------------------------------------------------------------------------------------------------
# An evaluation's folder: its summary must be of this checkpoint and these settings, or it is refused.
# ----------------------------------------------------------------------------------------------------------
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


def _checkpoint_difference(other: dict, ckpt_dir: Path, ckpt_sha: str, config_sha: str) -> str:
    """What tells the checkpoint of summary `other` from this one: its weights, or its config.json."""
    there = f"{other.get('ckpt')}" if str(other.get("ckpt")) != str(ckpt_dir) else "the same path"
    if other.get("ckpt_sha256") != ckpt_sha:
        return (f"its weights differ ({there}, model.safetensors {other.get('ckpt_sha256')}; this one: {ckpt_dir}, "
                f"{ckpt_sha})")
    return (f"the weights are the same but config.json differs ({there}, config.json key "
            f"{other.get('ckpt_config_sha256')}; this one: {ckpt_dir}, {config_sha})")


def _settings_difference(folder: Path, scene: Scene, graph_info: dict | None, query: dict, pipeline: dict) -> list[str]:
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
    if isinstance(theirs, dict) and scene_content_key(theirs) != scene.identity.content_key:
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


def check_out_dir(out_dir: Path, policy: LoadedPolicy, scene: Scene, graph_info: dict | None, query: dict,
                  pipeline: dict) -> None:
    """Refuse an out_dir whose summary is of another checkpoint, or of the same one under other settings (this
    evaluation would replace it)."""
    other = evaluation_of_another_checkpoint(out_dir, policy.weights_sha, policy.config_sha)
    if other is not None:
        raise ValueError(f"{out_dir} holds the evaluation of another checkpoint: "
                         + _checkpoint_difference(other, policy.ckpt_dir, policy.weights_sha, policy.config_sha)
                         + "; choose another --out, or move that folder away")
    differs = _settings_difference(out_dir, scene, graph_info, query, pipeline)
    if differs:
        raise ValueError(f"{out_dir} holds an evaluation of other settings ({'; '.join(differs)}), whose "
                         f"{SUMMARY_FILE} this one would replace: choose another --out, or move that folder away")
