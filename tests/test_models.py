"""The shipped models (models/, issue 29): they load and pass their checksums, roll out in both scenes, and the
commands run on them never write inside models/; the quickstart's first part runs end to end at one episode.

The tests of the shipped folders themselves skip while models/ does not hold them; the rest run on tiny
checkpoints laid out as shipped models in a temporary models/ folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from causal_act.cli.main import main
from causal_act.evaluation.episode import make_env
from causal_act.evaluation.graphs import resolve_graphs
from causal_act.evaluation.policy_runner import PolicyRunner
from causal_act.evaluation.shipped import SHIPPED_POLICIES, is_shipped_model, outputs_folder
from causal_act.evaluation.showcase import committed_study, preset_differences, run_showcase
from causal_act.policies.act import ACTConfig, ACTPolicy
from causal_act.policies.causal_act import CausalACTConfig, CausalACTPolicy
from causal_act.policies.causal_act.graph_io import BEST_GRAPH_FILE, save_graph
from causal_act.policies.checkpoint import load_checkpoint
from causal_act.policies.loaded import load_policy
from causal_act.sim import constants as C
from causal_act.sim.scene import load_scene

from conftest import SMALL
from test_search import TINY, make_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [pytest.param(p, id=p.folder) for p in SHIPPED_POLICIES]
ROLLOUT_STEPS = 5  # env steps of the shipped-policy smoke rollout (the first query and a few actions)
SHORT_EPISODE = 30  # steps of the quickstart test's episodes (in this process: one worker)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _shipped_or_skip(policy) -> Path:
    path = policy.path(ROOT / "models")
    if not (path / "model.safetensors").is_file():
        pytest.skip(f"{path.relative_to(ROOT)} is not in the repository yet")
    return path


@pytest.mark.parametrize("policy", SHIPPED)
def test_shipped_model_loads_and_rolls_out_in_both_scenes(policy):
    path = _shipped_or_skip(policy)
    model, config, extra = load_checkpoint(path)  # verifies the weights' sha256 against config.json
    assert extra.get("preset") == "cpu" and config.hidden_dim == 128
    assert (path / "README.md").is_file(), "a shipped model has a model card"
    loaded = load_policy(path)
    graph = None if policy.graph is None else resolve_graphs(policy.graph, loaded)[0][1]
    runner = PolicyRunner(model, graph=graph)
    pipeline = loaded.image_pipeline()
    for scene in ("distractors", "clean"):
        env = make_env(load_scene(scene), pipeline)
        obs, _ = env.reset(seed=300_000)
        runner.reset()
        for t in range(ROLLOUT_STEPS):
            action = runner.select_action(t, obs["qpos"], lambda: env.render_camera(C.TOP_CAMERA), env.cube_pose)
            assert np.isfinite(action).all()
            obs, *_ = env.step(action)
        env.close()


def write_tiny_models(root: Path) -> Path:
    """root/models laid out as the shipped models, with tiny untrained checkpoints (the Causal-ACT with an
    all-ones graph_best.npy); returns that models/ folder."""
    models = root / "models"
    make_checkpoint(models / "act-cpu", ACTPolicy, ACTConfig(**TINY))
    config = CausalACTConfig(**TINY, graph_granularity="token")
    make_checkpoint(models / "causal-act-cpu", CausalACTPolicy, config)
    save_graph(models / "causal-act-cpu" / BEST_GRAPH_FILE, np.ones(config.graph_shape(), np.uint8),
               meta={"granularity": config.graph_granularity})
    return models


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    return write_tiny_models(tmp_path_factory.mktemp("repo"))


def _files(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*"))}


def test_a_shipped_model_is_read_only_and_its_outputs_go_to_outputs(models, tmp_path, monkeypatch):
    monkeypatch.chdir(models.parent)
    assert is_shipped_model(models / "act-cpu") and not is_shipped_model(make_checkpoint(
        tmp_path / "run" / "best", ACTPolicy, ACTConfig(**TINY)).parent)
    assert outputs_folder("models/act-cpu") == Path("outputs/models/act-cpu")
    before = _files(models)
    ood_log = str(tmp_path / "ood.jsonl")
    assert main(["eval", "--ckpt", "models/act-cpu", "--scene", "clean", "--episodes", "1", "--workers", "1",
                 "--videos", "0", "--ood-log", ood_log]) == 0
    assert (models.parent / "outputs/models/act-cpu/eval/clean_300000_1/summary.json").is_file()
    assert main(["eval", "--ckpt", "models/causal-act-cpu", "--scene", "distractors", "--graph", "best",
                 "--episodes", "1", "--workers", "1", "--videos", "0"]) == 0  # finds the shipped graph
    assert (models.parent / "outputs/models/causal-act-cpu/eval/distractors_300000_1_graph-best/summary.json").is_file()
    assert main(["search", "--ckpt", "models/causal-act-cpu", "--iterations", "1", "--workers", "1",
                 "--ood-log", ood_log]) == 0
    assert (models.parent / "outputs/models/causal-act-cpu/search_distractors" / BEST_GRAPH_FILE).is_file()
    assert _files(models) == before, "a command wrote inside models/"


def test_quickstart_part_one_at_one_episode(models, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(C, "EPISODE_STEPS", SHORT_EPISODE)  # short films: each video frame is a render
    out = tmp_path / "qs"
    result = run_showcase(out / "shipped", episodes=1, workers=1, models_dir=models, results_root=ROOT / "results",
                          progress=False)
    assert [row["policy"] for row in result["rows"]] == ["ACT", "Causal-ACT"]
    with imageio.get_reader(result["video"]) as video:  # 2 x 2 tiles, one frame a step and the last state
        assert sum(1 for _ in video) == SHORT_EPISODE + 1
    sheet = imageio.imread(result["sheet"])
    assert sheet.shape[0] > 4 * SMALL[0] and sheet.shape[1] > 6 * SMALL[1]  # 4 rollouts x 6 frames
    log = [json.loads(line) for line in (out / "shipped" / "ood_log.jsonl").read_text().splitlines()]
    assert [r["scene"] for r in log] == ["clean"] * 4  # 2 evaluations, 2 films; the quickstart's own log
    assert result["film"]["seed"] == 300_000  # these policies never transfer: the rule falls back to the first
    assert "| ACT (" in result["table"] and (out / "shipped" / "table.md").is_file()
    # The command: part 1 only, on the same (resumed) evaluations.
    assert main(["quickstart", "--out", str(out), "--episodes", "1", "--workers", "1", "--models", str(models),
                 "--no-pipeline", "--no-videos"]) == 0
    assert "| Causal-ACT (" in capsys.readouterr().out
    # A newer clone ships another Causal-ACT under the same name: its old evaluations are moved aside, not refused.
    newer = write_tiny_models(tmp_path / "newer")
    make_checkpoint(newer / "causal-act-cpu", CausalACTPolicy,
                    CausalACTConfig(**{**TINY, "hidden_dim": 16}, graph_granularity="token"))
    assert main(["quickstart", "--out", str(out), "--episodes", "1", "--workers", "1", "--models", str(newer),
                 "--no-pipeline", "--no-videos"]) == 0
    assert "held the evaluation of an older causal-act-cpu" in capsys.readouterr().out
    assert len(list((out / "shipped" / "causal-act-cpu").glob("distractors.superseded-*"))) == 1
    assert not list((out / "shipped" / "act-cpu").glob("*.superseded-*"))  # the same ACT resumed


def test_committed_study_numbers_are_read_from_the_results():
    act = committed_study(ROOT / "results" / "cpu", "ACT")
    table = json.loads((ROOT / "results" / "cpu" / "table1.json").read_text())
    row = next(r for r in table["rows"] if r["method"] == "ACT")
    assert act["ID"]["rate"] == row["id"]["transfer"]
    assert act["OOD"]["t95"] == row["ood_intervals"]["transfer"]["seed_t95"]
    assert committed_study(ROOT / "results" / "none", "ACT") is None
    extras = json.loads((ROOT / "results" / "cpu" / "extras.json").read_text())
    mask = next(r for r in extras["rows"] if r["method"] == "Causal-ACT (masking only)")
    assert committed_study(ROOT / "results" / "cpu", "Causal-ACT (masking only)")["OOD"]["rate"] == \
        mask["ood"]["transfer"]  # a row outside the paper's tables: from extras.json
    for shipped in SHIPPED_POLICIES:  # every shipped policy has its committed rows, in its own study if it names one
        preset = json.loads((shipped.path(ROOT / "models") / "config.json").read_text())["extra"]["preset"]
        rows = committed_study(ROOT / "results" / (shipped.study or preset), shipped.study_row)
        assert rows is not None and rows["ID"]["rate"] > 0 and rows["OOD"]["rate"] > 0, shipped.folder


def test_the_model_cards_rates_are_read_for_the_quickstart():
    from causal_act.evaluation.showcase import card_rates

    for name in ("act-cpu", "causal-act-cpu"):
        card = card_rates(ROOT / "models" / name)
        evaluations = json.loads((ROOT / "models" / name / "rates.json").read_text())["evaluations"]
        final = {e["scene"]: e["transferred"]["rate"] for e in evaluations if e["first_seed"] == 300_000}
        assert card["ID"]["rate"] == final["distractors"] and card["OOD"]["rate"] == final["clean"]
        assert card["ID"]["episodes"] == 200
        readme = (ROOT / "models" / name / "README.md").read_text()
        assert f"{final['clean']:.3f}" in readme  # the card and its rates.json tell the same numbers


def test_quickstart_without_the_models_is_a_clear_error(tmp_path, capsys):
    assert main(["quickstart", "--out", str(tmp_path), "--models", str(tmp_path / "none")]) == 2
    assert "act-cpu not found" in capsys.readouterr().err


def test_quickstart_part_two_plans_every_kind_of_stage_and_moves_its_bar(models, tmp_path, monkeypatch, capsys):
    from causal_act.study import runner
    from causal_act.study.config import QUICKSTART_STUDY, StudyConfig
    from causal_act.study.plan import plan_stages

    cfg = StudyConfig(**QUICKSTART_STUDY, out=tmp_path / "results", work=tmp_path / "work")
    assert {s.kind for s in plan_stages(cfg)} == {"record", "train", "search", "eval", "tables"}
    settled = []

    def fake_study(cfg, jobs, log, progress):  # the stages themselves are tested in test_study.py
        for n in (1, 2):
            progress(n, 2)
            settled.append(n)
        return runner.StudyRun(ran=["a", "b"])

    monkeypatch.setattr(runner, "run_study", fake_study)
    monkeypatch.setattr(C, "EPISODE_STEPS", SHORT_EPISODE)
    assert main(["quickstart", "--out", str(tmp_path), "--episodes", "1", "--workers", "1", "--models", str(models),
                 "--no-videos"]) == 0
    printed = capsys.readouterr().out
    assert settled == [1, 2] and "its numbers are noise" in printed
    assert printed.rindex("| Causal-ACT (") > printed.index("its numbers are noise")  # part 1's table, last


def test_preset_differences_name_what_sets_a_model_apart_from_its_preset():
    from causal_act.policies.factory import policy_config

    config = json.loads(json.dumps(policy_config("act", "cpu").to_dict()))
    meta = {"policy_type": "act", "config": {**config, "hidden_dim": 64}, "extra": {"preset": "cpu"}}
    assert preset_differences(meta) == {"hidden_dim": [64, config["hidden_dim"]]}
    assert preset_differences({**meta, "extra": {}}) == {}
