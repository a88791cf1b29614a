"""`causal-act robust`: one command from demonstrations to a robust policy, end to end at a tiny size (2
demonstrations at the cpu preset's 120 x 160, a few training steps, one search iteration, one card episode):
its outputs, that a rerun runs nothing, that a killed stage resumes, that other settings are refused, and that
its stages are the study's."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from causal_act.cli.main import main
from causal_act.data.record import RecordConfig, record_dataset
from causal_act.evaluation import model_card
from causal_act.seeds import SEED_RANGES
from causal_act.study import stages as S
from causal_act.study.methods import RECOMMENDED, Recipe
from causal_act.study.plan import plan_stages
from causal_act.study.robust import DONE, RELEASE_STAGE, TO_RUN, RobustConfig, plan_robust, stage_status
from causal_act.study.stage import LOCATION_KEYS

ROOT = Path(__file__).resolve().parents[1]
SIZE = "120x160"  # the cpu preset's images, rendered at that size (the study renders 480 x 640 and downsamples)
TINY_RUN = ["--steps", "4", "--search-iterations", "1", "--card-episodes", "1", "--threads", "1", "--no-timing"]
MODEL = RECOMMENDED.model.key  # the recommended row's model (`causal_dp` for `dp`)
STAGES = ["train-act_s0", f"graph-{MODEL}_s0", f"train-{MODEL}_s0", RELEASE_STAGE]  # no rollout before the card
SEARCHED = ["train-act_s0", "train-causal_ft3k_s0", "search-causal_wide_s0", "train-causal_se_s0", RELEASE_STAGE]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("robust_demos")
    record_dataset(RecordConfig(scene="distractors", episodes=2, out=out, image_size=(120, 160),
                                render_size=(120, 160)), progress=False)
    return out


def robust(data, out, *extra) -> int:
    return main(["robust", "--data", str(data), "--out", str(out), *TINY_RUN, *extra])


def test_robust_makes_a_policy_with_its_graph_and_card_resumes_and_refuses_other_settings(demos, tmp_path, capsys,
                                                                                         monkeypatch):
    """One run (about 20 s on 2 cores): its outputs; a rerun runs nothing; other settings are refused; a killed
    stage resumes and what reads it runs again."""
    out = tmp_path / "robust_cpu"
    assert robust(demos, out) == 0
    printed = capsys.readouterr().out
    n = len(STAGES)
    assert f"{n} of {n} stages to run" in printed and "x ACT's training alone" in printed
    for i, name in enumerate(STAGES, 1):  # a line before each stage, with the time left in all
        assert f"[{i}/{n}] {name}: " in printed and "left in all" in printed
    policy = out / "policy"
    for name in ("config.json", "model.safetensors", "graph_best.npy", "graph_best.json", "README.md", "rates.json"):
        assert (policy / name).is_file(), name
    # Its graph is the one it was fine-tuned under: the demonstrations' cells, made with no rollout.
    graph_stage = json.loads((out / "stages" / f"graph-{MODEL}_s0.json").read_text())
    assert np.array_equal(np.load(policy / "graph_best.npy"), np.load(graph_stage["result"]["graph"]))
    assert not (policy / "search_summary.json").exists()
    # ... the graph `causal-act graph` reads from the same demonstrations, by hand.
    assert main(["graph", "--data", str(demos), "--out", str(tmp_path / "demo.npy")]) == 0
    assert np.array_equal(np.load(tmp_path / "demo.npy"), np.load(policy / "graph_best.npy"))
    # The card: measured under g* on development seeds of the training scene only, never on the test scene.
    rates = json.loads((policy / "rates.json").read_text())["evaluations"]
    assert [(r["scene"], r["first_seed"], r["episodes"]) for r in rates] == [("distractors", SEED_RANGES["dev"][0],
                                                                              1)]
    card = (policy / "README.md").read_text()
    assert card.startswith("# robust_cpu\n") and "| development, training scene | `distractors` | 1 |" in card
    assert "--graph-anchor graph_best.npy" in card and "made by `causal-act robust" in card
    assert "the cells where the training demonstrations' frames change" in card and "no search" in card
    assert "`clean` |" not in card and not (out / "ood_log.jsonl").exists()  # nothing looked at a test scene
    # Each stage's result records its estimate beside what it took (the next estimates are scaled by them).
    for name in STAGES:
        record = json.loads((out / "stages" / f"{name}.json").read_text())
        assert record["wall_seconds"] > 0 and record["estimated_s"] > 0
    # robust.json: the settings, and each session's stage times, the whole way against ACT's training.
    session = json.loads((out / "robust.json").read_text())["sessions"][-1]
    assert session["ran"] == STAGES and set(session["stage_seconds"]) == set(STAGES)
    assert session["over_act_training"] == pytest.approx(session["total_seconds"] / session["act_training_seconds"],
                                                         rel=1e-2)
    assert "--steps 4 --search-iterations 1 --card-episodes 1" in card  # the card says how it was made
    # A normal checkpoint folder with its graph.
    assert main(["eval", "--ckpt", str(policy), "--graph", "best", "--scene", "distractors", "--episodes", "1",
                 "--workers", "1", "--videos", "0"]) == 0

    # Rerun: nothing runs again.
    for kind in ("train", "graph", "search", "release"):
        monkeypatch.setitem(S.EXECUTORS, kind, _must_not_run)
    capsys.readouterr()
    assert robust(demos, out) == 0
    assert f"0 of {n} stages to run" in capsys.readouterr().out

    # Other settings in the same OUT are refused, naming the difference.
    for option, value in (("--seed", "1"), ("--card-episodes", "2")):
        argv = ["robust", "--data", str(demos), "--out", str(out), *TINY_RUN, option, value]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{option}" in err and "other settings" in err, err

    # As if killed in stage 3: its result missing, its run folder (RUN/last) there; the card made before is stale.
    monkeypatch.undo()
    (out / "stages" / f"train-{MODEL}_s0.json").unlink()
    cfg = RobustConfig(data=demos, out=out, steps=4, search_iterations=1, card_episodes=1, threads=1)
    status = stage_status(plan_robust(cfg))
    assert [status[s] for s in STAGES[:2]] == [DONE] * 2 and status[STAGES[2]] == TO_RUN
    assert status[RELEASE_STAGE] != DONE
    ran = []
    for kind in ("train", "graph", "search", "release"):
        monkeypatch.setitem(S.EXECUTORS, kind, _recording(kind, S.EXECUTORS[kind], ran))
    assert robust(demos, out) == 0
    assert ran == ["train", "release"]
    record = json.loads((out / "stages" / f"train-{MODEL}_s0.json").read_text())
    assert record["result"]["resumed"] is True  # from OUT/runs/<model>_s0/last


def test_the_dry_run_estimates_every_stage_from_the_timed_steps_and_writes_nothing(demos, tmp_path, capsys,
                                                                                   monkeypatch):
    import causal_act.training.speed as speed

    monkeypatch.setattr(speed, "step_seconds_side_by_side", lambda configs, jobs, threads, steps=4, env=None: [
        {"seconds": 0.5, "channels_last": False, "device": "cpu"} for _ in configs])
    out = tmp_path / "dry"
    assert main(["robust", "--data", str(demos), "--out", str(out), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    lines = {line.split()[0]: line for line in printed.splitlines() if line.split() and line.split()[0] in STAGES}
    assert list(lines) == STAGES and all(line.endswith("to run") for line in lines.values())
    assert "act 12000 steps" in lines["train-act_s0"]  # the preset's, at the default sizes: the real recipe
    steps = round(12000 * RECOMMENDED.model.steps_fraction)  # a fraction of ACT's: 3,000 for `dp`
    assert f"causal-act {steps} steps, from act_s0, on its fixed graph" in lines[STAGES[2]]  # from ACT
    assert "the demonstrations' graph (no rollout)" in lines[STAGES[1]]
    assert "timed on this machine now" in printed and "an episode: " in printed and "x ACT's training alone" in printed
    # The trainings by the timed step (x the trainer's overheads), the rollouts by the timed episode.
    assert " 113 min  to run" in lines["train-act_s0"]  # 0.5 s x 12,000 steps x 1.13 (TRAIN_WALL_OVER_STEPS)
    assert not (out / "robust.json").exists() and not (out / "stages").exists()


def test_the_searched_recipe_is_one_option_away(demos, tmp_path, capsys):
    """`--recipe se`: issue 27's recipe (the shipped models/causal-act-cpu), its search in the plan."""
    assert main(["robust", "--data", str(demos), "--out", str(tmp_path / "se"), "--recipe", "se", "--dry-run",
                 "--no-timing"]) == 0
    printed = capsys.readouterr().out
    lines = {line.split()[0]: line for line in printed.splitlines() if line.split() and line.split()[0] in SEARCHED}
    assert list(lines) == SEARCHED
    assert "750 iterations x 4 graphs = 3000 episodes" in lines["search-causal_wide_s0"]
    assert "from causal_ft3k_s0, on g*" in lines["train-causal_se_s0"]


def test_demonstrations_of_another_scene_are_refused(demos, tmp_path, capsys, monkeypatch):
    from causal_act.data.training_set import Demonstrations

    monkeypatch.setattr(Demonstrations, "scene", property(lambda self: {"name": "clean"}))  # as if recorded there
    assert robust(demos, tmp_path / "out") == 2
    assert "demonstrations of scene 'clean'; the recipe trains on 'distractors'" in capsys.readouterr().err


@pytest.mark.parametrize("recipe, stages", [(RECOMMENDED, STAGES), (Recipe("se", "issue 27's"), SEARCHED)],
                         ids=["recommended", "searched"])
def test_its_stages_are_the_studys_for_the_row_and_its_graph_is_the_one_it_trained_under(demos, tmp_path, recipe,
                                                                                        stages):
    """The recommended row (`dp`: no rollout before the card) and a searched one (`se`, the shipped recipe)."""
    cfg = RobustConfig(data=demos, out=tmp_path / "o", recipe=recipe)
    mine = {s.name: s for s in plan_robust(cfg)}
    study = {s.name: s for s in plan_stages(cfg.study(2))}
    assert list(mine) == stages
    for name in stages[:-1]:
        what = {k: v for k, v in mine[name].params.items() if k not in LOCATION_KEYS}
        assert what == {k: v for k, v in study[name].params.items() if k not in LOCATION_KEYS}, name
        assert mine[name].params.get("data", str(demos)) == str(demos)
    trained_under = mine[stages[-2]].params["anchor_graph"]
    assert mine[RELEASE_STAGE].params["graph_file"] == trained_under == mine[stages[-3]].params["graph"]
    assert bool(mine[RELEASE_STAGE].params["search_dir"]) == (recipe.method == "se")


def test_the_release_bench_writes_its_card_with_the_packages_code():
    spec = importlib.util.spec_from_file_location("release_model", ROOT / "bench" / "release_model.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.model_card is model_card.model_card and bench.write_rates is model_card.write_rates


def _must_not_run(*args, **kwargs):
    raise AssertionError("a finished stage ran again")


def _recording(kind: str, run, ran: list):
    def wrapped(p, threads, **progress):
        ran.append(kind)
        return run(p, threads, **progress)
    return wrapped
