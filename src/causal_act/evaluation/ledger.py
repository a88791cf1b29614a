"""The bookkeeping every rollout job (an evaluation, a graph search) shares: its settings key, its resumable
JSONL ledger of episodes, and the OOD log.

- The settings key (`utils.io.settings_key`) is a short hash of everything that makes two jobs the same
  (checkpoint, scene, graph, query mode, image pipeline, ...). Each ledger line carries it; a rerun reuses only
  the lines of its own key, so a killed job resumes and a job with other settings in the same folder starts
  afresh.
- The OOD log records every look at a test scene (`clean`, the shift suite's final split) and at the
  development shift (`DEV_SHIFT_SCENE`) with a reason, so that how often each was looked at is on record. A scene
  is one of them by its content (`logged_scene`), not by its name: a scene file with the layout of ``clean`` is
  logged as ``clean``, a file that only calls itself ``clean`` is not.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from causal_act.seeds import LOGGED_SCENES, is_test_scene
from causal_act.sim.scene import Scene, load_scene, scene_content_key
from causal_act.utils.io import append_jsonl, read_jsonl

DEFAULT_OOD_LOG = Path("results/ood_log.jsonl")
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
    return _logged_content_keys().get(scene_content_key(scene))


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
