"""The study runner: job graph, make-like planning, resuming, parallel scheduling, tables, the CLI, and a tiny
study end to end through the real recorder, trainer, search and evaluation (~1 minute on 2 cores)."""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from causal_act.cli.main import main
from causal_act.study import stages as S
from causal_act.study.config import StudyConfig
from causal_act.study.methods import METHOD_NAMES, SUITE_ROWS
from causal_act.study.plan import build_plan, plan_stages
from causal_act.study.runner import run_stages, run_study
from causal_act.study.stage import (
    CHANGED,
    DONE,
    KINDS,
    NEEDED,
    NOT_NEEDED,
    RERUN,
    RETRAINED,
    needed_stages,
    plan_status,
)
from causal_act.study.tables import t_interval, write_tables
from causal_act.utils.io import read_jsonl, supersede

from conftest import SMALL
from test_training import TINY

FIXTURES = Path(__file__).parent / "fixtures" / "study"
EVAL0 = 300_000
QUIET = dict(log=lambda line: None)


def _cfg(tmp_path, **kw) -> StudyConfig:
    base = dict(preset="cpu", train_seeds=(0, 1), out=tmp_path / "out", work=tmp_path / "work", episodes=4,
                eval_episodes=3, search_iterations=2)
    return StudyConfig(**{**base, **kw})


# --------------------------------------------------------------------------------------------------------------
# The job graph.
# --------------------------------------------------------------------------------------------------------------
def test_plan_has_every_stage_of_both_tables(tmp_path):
    stages = build_plan("cpu", [0, 1], tmp_path / "out", tmp_path / "work", episodes=50, eval_episodes=200)
    kinds = {k: [s for s in stages if s.kind == k] for k in KINDS}
    assert sorted(s.params["scene"] for s in kinds["record"]) == sorted(
        ["distractors", "randomized:inf", "randomized:6", "randomized:3", "randomized:0"])
    assert all(s.params["episodes"] == 50 for s in kinds["record"])
    assert all(s.params["image_size"] == (120, 160) and s.params["render_size"] == (480, 640)
               for s in kinds["record"])  # the cpu preset: 120x160, area-downsampled from the camera's 480x640
    assert len(kinds["train"]) == 6 * 2 and len(kinds["search"]) == 2 and len(kinds["tables"]) == 1
    # ACT, Causal-ACT and 4 DR rows have ID + OOD, the two ablations OOD only: 2 x (6 x 2 + 2) evaluations.
    evals = kinds["eval"]
    assert len(evals) == 28
    assert {s.params["method"] for s in evals} == set(METHOD_NAMES) == {
        "ACT", "Causal-ACT", "ACT + DR (k=inf)", "ACT + DR (k=6)", "ACT + DR (k=3)", "ACT + DR (k=0)",
        "Causal-ACT (random graph)", "Causal-ACT (full graph)"}
    assert {tuple(s.params["seeds"]) for s in evals} == {(EVAL0, EVAL0 + 199)}  # paired: one seed range
    assert {s.params["scene"] for s in evals if s.params["split"] == "ood"} == {"clean"}
    assert {s.params["scene"] for s in evals if s.params["method"] == "ACT + DR (k=3)" and s.params["split"] == "id"} \
        == {"randomized:3"}
    assert all(s.params["seed_start"] == 200_000 and s.params["iterations"] == 50 for s in kinds["search"])
    # Datasets are shared by all training seeds; dependencies come first.
    names = [s.name for s in stages]
    assert all(names.index(d) < names.index(s.name) for s in stages for d in s.deps)
    by = {s.name: s for s in stages}
    assert by["train-act_s0"].deps == by["train-act_s1"].deps == ("record-distractors",)
    assert set(by["eval-causal_s1-id"].deps) == {"train-causal_s1", "search-causal_s1"}
    assert by["eval-random_s0-ood"].params["graph_spec"] == "random:20"  # the study places g* among 20 random graphs
    assert all(s.params["ood_log"] == str(tmp_path / "out" / "ood_log.jsonl") for s in evals)
    assert all(Path(s.result).parent == tmp_path / "out" / "stages" for s in stages)


def test_only_plans_what_the_rows_need(tmp_path):
    stages = plan_stages(_cfg(tmp_path, methods=("full", "ACT + DR (k=3)"), train_seeds=(0,)))
    assert [s.name for s in stages] == ["record-distractors", "train-causal_s0", "eval-full_s0-ood",
                                        "record-randomized_3", "train-dr3_s0", "eval-dr3_s0-id", "eval-dr3_s0-ood",
                                        "tables"]
    with pytest.raises(ValueError, match="unknown method 'nope'.*dr0"):
        _cfg(tmp_path, methods=("nope",))


def test_a_fine_tuned_model_trains_after_the_model_it_starts_from(tmp_path, monkeypatch):
    from causal_act.study import methods, plan

    tuned = methods.ModelSpec("tuned", "causal-act", "distractors", overrides=methods.IMAGE_SITE_OVERRIDES,
                              init_from="act", steps_fraction=0.5)
    row = methods.MethodSpec("tuned row", "tuned", "tuned", graph="full", with_id=False)
    monkeypatch.setitem(methods.MODELS, "tuned", tuned)
    monkeypatch.setattr(methods, "ALL_METHODS", methods.ALL_METHODS + (row,))
    monkeypatch.setattr(plan, "RUN_ORDER", methods.RUN_ORDER + ("tuned",))
    cfg = _cfg(tmp_path, methods=("tuned row",), train_seeds=(1,))
    by = {s.name: s for s in plan_stages(cfg)}
    assert list(by) == ["record-distractors", "train-act_s1", "train-tuned_s1", "eval-tuned_s1-ood", "tables"]
    assert by["train-tuned_s1"].deps == ("record-distractors", "train-act_s1")
    assert by["train-tuned_s1"].params["init_from"] == str(tmp_path / "work" / "runs" / "act_s1" / "best")
    assert by["train-tuned_s1"].params["steps"] == cfg.train_steps() // 2
    assert "init_from" not in by["train-act_s1"].params and by["train-act_s1"].params["steps"] is None



def test_a_model_adapted_to_a_searched_graph_trains_after_that_search_and_runs_under_its_graph(tmp_path):
    cfg = _cfg(tmp_path, methods=("anc",), train_seeds=(2,))
    by = {s.name: s for s in plan_stages(cfg)}
    assert list(by) == ["record-distractors", "train-act_s2", "train-causal_ft3k_s2", "search-causal_ft3k_s2",
                        "train-causal_anc_s2", "eval-anc_s2-id", "eval-anc_s2-ood", "tables"]
    graph = str(tmp_path / "out" / "graphs" / "causal_ft3k_s2.npy")
    train = by["train-causal_anc_s2"]
    assert train.deps == ("record-distractors", "train-causal_ft3k_s2", "search-causal_ft3k_s2")
    assert train.params["anchor_graph"] == graph
    assert train.params["init_from"] == str(tmp_path / "work" / "runs" / "causal_ft3k_s2" / "best")
    assert train.params["steps"] == by["train-causal_ft3k_s2"].params["steps"] == cfg.train_steps() // 4
    assert train.params["policy_config"]["graph_anchor"] is None  # filled in when it runs: the search's g*
    for split in ("id", "ood"):
        assert by[f"eval-anc_s2-{split}"].params["graph_file"] == graph
        assert "search-causal_ft3k_s2" in by[f"eval-anc_s2-{split}"].deps

def test_a_model_searched_on_another_models_run_is_not_trained_again(tmp_path):
    # Round 10's configuration: round 3's stage-1 run searched 15x the study's iterations with lcb:1.5, then
    # adapted to that g* with the static objects erased.
    cfg = _cfg(tmp_path, methods=("se",), train_seeds=(1,))
    by = {s.name: s for s in plan_stages(cfg)}
    assert list(by) == ["record-distractors", "train-act_s1", "train-causal_ft3k_s1", "search-causal_wide_s1",
                        "train-causal_se_s1", "eval-se_s1-id", "eval-se_s1-ood", "tables"]
    search, train = by["search-causal_wide_s1"], by["train-causal_se_s1"]
    assert search.params["run"] == str(tmp_path / "work" / "runs" / "causal_ft3k_s1")
    assert search.deps == ("train-causal_ft3k_s1",) and search.params["iterations"] == 15 * cfg.search_iterations
    assert search.params["search_options"]["rule"] == "lcb:1.5"
    graph = str(tmp_path / "out" / "graphs" / "causal_wide_s1.npy")
    assert train.params["anchor_graph"] == graph and by["eval-se_s1-id"].params["graph_file"] == graph
    assert train.params["init_from"] == str(tmp_path / "work" / "runs" / "causal_ft3k_s1" / "best")
    assert train.params["policy_config"]["static_erasing"] == 0.8 and train.params["policy_config"]["graph_p"] == 0


# Fake stages: instant, and writing exactly the outputs the real ones do.
def _fake_record(p, threads):
    Path(p["data"]).mkdir(parents=True, exist_ok=True)
    for i in range(p["episodes"]):
        (Path(p["data"]) / f"episode_{i}.hdf5").write_bytes(b"")
    return {"episodes": p["episodes"]}


def _fake_train(p, threads):
    run = Path(p["run"])
    (run / "best").mkdir(parents=True, exist_ok=True)
    (run / "best" / "config.json").write_text("{}")
    (run / "summary.json").write_text("{}")
    return {"run": p["run"]}


def _fake_search(p, threads):
    Path(p["graph"]).parent.mkdir(parents=True, exist_ok=True)
    np.save(p["graph"], np.ones(4, np.uint8))
    return {"graph": p["graph"]}


def _fake_eval(p, threads):
    n = p["seeds"][1] - p["seeds"][0] + 1
    rate = {"rate": 0.5, "successes": n // 2, "n": n}
    rec = {"method": p["method"], "train_seed": p["train_seed"], "split": p["split"], "episodes": n,
           **{k: dict(rate) for k in S.RATES}}
    Path(p["file"]).parent.mkdir(parents=True, exist_ok=True)
    Path(p["file"]).write_text(json.dumps(rec))
    return {"file": p["file"]}


@pytest.fixture
def fake_stages(monkeypatch):
    """Replace the stage executors by fakes; returns the list of stage kinds+models they were called for."""
    calls = []

    def logged(kind, fn):
        def wrapper(p, threads):
            calls.append((kind, p.get("model") or p.get("file") or p.get("scene")))
            return fn(p, threads)
        return wrapper

    for kind, fn in (("record", _fake_record), ("train", _fake_train), ("search", _fake_search),
                     ("eval", _fake_eval)):
        monkeypatch.setitem(S.EXECUTORS, kind, logged(kind, fn))
    return calls


def test_progress_is_told_each_settled_stage(tmp_path, fake_stages):
    cfg = _cfg(tmp_path, methods=("ACT",))
    settled = []
    report = run_study(cfg, pool="inline", progress=lambda done, total: settled.append((done, total)), **QUIET)
    n = len(plan_stages(cfg))
    assert report.ok and settled == [(k, n) for k in range(1, n + 1)]


def test_rerun_skips_finished_stages_and_a_fresh_clone_retrains_only_what_a_missing_row_needs(tmp_path, fake_stages,
                                                                                              capsys):
    cfg = _cfg(tmp_path, methods=("ACT", "Causal-ACT"))
    report = run_study(cfg, pool="inline", **QUIET)
    assert report.ok and len(report.ran) == len(plan_stages(cfg))  # 1 record, 4 trains, 2 searches, 8 evals
    assert (cfg.out / "table1.md").is_file() and (cfg.out / "study.json").is_file()
    stage = json.loads((cfg.out / "stages" / "train-act_s0.json").read_text())
    assert stage["wall_seconds"] >= 0 and {"commit", "machine", "started", "finished"} <= set(stage)

    # A rerun only rebuilds the tables.
    fake_stages.clear()
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["tables"]
    run_study(cfg, pool="inline", **QUIET)
    assert fake_stages == []

    # A fresh clone: OUT is there (committed), WORK is not. Nothing needs retraining...
    shutil.rmtree(cfg.work)
    status = plan_status(plan_stages(cfg))
    assert status["train-act_s0"] == DONE and status["record-distractors"] == DONE and status["tables"] == NEEDED
    # ... until a row is missing: its eval runs, its model is retrained (its checkpoint is gone) and its dataset
    # re-recorded. A retrained model is another model (bit-exact only on the same kind of CPU), so its search and
    # its other evaluation are measured again; the other models stay untouched.
    for name in ("eval-causal_s1-ood",):
        (cfg.out / "stages" / f"{name}.json").unlink()
    status = plan_status(plan_stages(cfg))
    assert status["eval-causal_s1-ood"] == NEEDED
    assert status["train-causal_s1"] == RERUN and status["record-distractors"] == RERUN
    assert status["search-causal_s1"] == status["eval-causal_s1-id"] == RETRAINED
    assert status["train-act_s0"] == status["search-causal_s0"] == status["eval-causal_s0-ood"] == DONE
    # Meanwhile the interim tables leave out seed 1's ID evaluation: it measured the model that is gone.
    argv = ["reproduce", "--out", str(cfg.out), "--work", str(cfg.work), "--seeds", "0", "1", "--only", "act",
            "causal", "--episodes", "4", "--eval-episodes", "3", "--search-iterations", "2", "--tables-only"]
    assert main(argv) == 0
    assert "Missing evaluations (not yet run): Causal-ACT: seed 1 ID." in (cfg.out / "table1.md").read_text()
    assert "left out, to be measured again: eval-causal_s1-id (rerun (its model is trained again))\n" in \
        capsys.readouterr().out
    run_study(cfg, pool="inline", **QUIET)
    evals = {("eval", str(cfg.out / "evals" / f"causal_s1_{split}.json")) for split in ("id", "ood")}
    assert fake_stages[:3] == [("record", "distractors"), ("train", "causal_s1"), ("search", "causal_s1")]
    assert set(fake_stages[3:]) == evals and len(fake_stages) == 5
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["tables"]


@pytest.mark.parametrize("same_weights", [True, False])
def test_a_model_trained_again_to_the_same_weights_keeps_what_measured_it(tmp_path, fake_stages, monkeypatch,
                                                                         same_weights):
    from causal_act.study.stage import WEIGHTS_KEY
    from causal_act.utils.io import file_sha256

    trainings = []

    def train(p, threads):  # a fake whose weights are its model's name (+ a count where they must differ)
        trainings.append(p["model"])
        _fake_train(p, threads)
        weights = Path(p["run"]) / "best" / "model.safetensors"
        weights.write_bytes(p["model"].encode() + (b"" if same_weights else bytes([len(trainings)])))
        return {"run": p["run"], WEIGHTS_KEY: file_sha256(weights)}

    monkeypatch.setitem(S.EXECUTORS, "train", train)
    cfg = _cfg(tmp_path, methods=("ACT", "Causal-ACT"))
    run_study(cfg, pool="inline", **QUIET)
    # A fresh clone with one evaluation missing: its model is trained again (its checkpoint is gone).
    shutil.rmtree(cfg.work)
    (cfg.out / "stages" / "eval-causal_s1-ood.json").unlink()
    fake_stages.clear()
    report = run_study(cfg, pool="inline", **QUIET)
    assert report.ok and fake_stages[0] == ("record", "distractors") and trainings[-1] == "causal_s1"
    rerun = {name for kind, name in fake_stages[1:]}
    ood, id_ = (str(cfg.out / "evals" / f"causal_s1_{split}.json") for split in ("ood", "id"))
    if same_weights:  # the same model: its search and its ID evaluation stand; only the missing cell is run
        assert rerun == {ood} and set(report.kept) == {"search-causal_s1", "eval-causal_s1-id"}
    else:  # another model: whatever measured the old one is measured again
        assert rerun == {"causal_s1", ood, id_} and report.kept == []
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["tables"]


def test_a_study_moved_to_other_folders_is_the_same_study(tmp_path, fake_stages):
    cfg = _cfg(tmp_path / "a", methods=("ACT", "Causal-ACT"), train_seeds=(0,))
    run_study(cfg, pool="inline", **QUIET)
    # Another clone at another path, with its own (empty) work folder: the committed OUT is all it has.
    moved = _cfg(tmp_path / "b", methods=("ACT", "Causal-ACT"), train_seeds=(0,))
    shutil.copytree(cfg.out, moved.out)
    status = plan_status(plan_stages(moved))
    assert {n for n, st in status.items() if st != DONE} == {"tables"}, status
    assert [s.name for s in needed_stages(plan_stages(moved))] == ["tables"]


def test_estimates_are_scaled_by_the_stages_measured_on_this_cpu(tmp_path, fake_stages):
    from causal_act.study.plan import calibrate, format_plan

    cfg = _cfg(tmp_path, methods=("ACT", "Causal-ACT"), train_seeds=(0,))
    run_study(cfg, pool="inline", threads=2, **QUIET)
    cfg = _cfg(tmp_path, methods=("ACT", "Causal-ACT"), train_seeds=(0, 1))  # seed 1: to run
    planned = {s.name: s for s in plan_stages(cfg)}
    evals = [(name, 4.0) for name in planned if name.startswith("eval-") and planned[name].is_done()]
    for name, measured in [("train-act_s0", 3.0), ("train-causal_s0", 1.5)] + evals:
        path = cfg.out / "stages" / f"{name}.json"
        record = json.loads(path.read_text())
        path.write_text(json.dumps({**record, "wall_seconds": measured * planned[name].cost_s}))
    cpu = json.loads((cfg.out / "stages" / "train-act_s0.json").read_text())["machine"]["cpu"]

    scaled, n = calibrate(list(planned.values()), threads=2, cpu=cpu)
    cost = {s.name: s.cost_s for s in scaled}
    assert cost["train-act_s1"] == pytest.approx(3.0 * planned["train-act_s1"].cost_s, abs=0.1)  # per policy
    assert cost["train-causal_s1"] == pytest.approx(1.5 * planned["train-causal_s1"].cost_s, abs=0.1)
    assert cost["eval-act_s1-ood"] == pytest.approx(4.0 * planned["eval-act_s1-ood"].cost_s, abs=0.1)
    assert n >= 2 + len(evals) == 2 + 4  # and the fakes' other stages, where they took a measurable time
    # Measured at other threads a job, or on another CPU: the built-in costs stand.
    for other in (dict(threads=1, cpu=cpu), dict(threads=2, cpu="another CPU")):
        assert [s.cost_s for s in calibrate(list(planned.values()), **other)[0]] == \
            [s.cost_s for s in planned.values()]
    assert "stages measured on this CPU at 2 thread(s)" in format_plan(list(planned.values()), threads=2)
    assert "2 jobs side by side" in format_plan(list(planned.values()), jobs=2)


def test_the_dry_run_costs_trainings_by_their_timed_steps_and_simulates_the_jobs(tmp_path, monkeypatch):
    from causal_act.study import plan as plan_module
    from causal_act.study.plan import TRAIN_WALL_OVER_STEPS, format_plan, measure_training_costs
    from causal_act.training import speed

    cfg = _cfg(tmp_path, methods=("ACT", "Causal-ACT"), train_seeds=(0, 1))
    stages = plan_stages(cfg)
    asked = []

    def fake_timing(configs, jobs, threads, steps=4, env=None):
        asked.append((sorted(p for p, _, _ in configs), jobs, threads, env))
        return [{"seconds": {"act": 0.25, "causal-act": 0.5}[p], "channels_last": False, "device": "cpu"}
                for p, _, _ in configs]
    monkeypatch.setattr(speed, "step_seconds_side_by_side", fake_timing)
    costed = {s.name: s for s in measure_training_costs(stages, jobs=2, threads=1, log=lambda _: None)}
    # One timing per distinct trained configuration, as the runner would share the cores (its OpenMP policy).
    assert asked == [(["act", "causal-act"], 2, 1, {"OMP_WAIT_POLICY": "PASSIVE"})]
    steps = cfg.train_steps()
    assert costed["train-act_s1"].cost_s == pytest.approx(0.25 * steps * TRAIN_WALL_OVER_STEPS, abs=0.1)
    assert costed["train-causal_s0"].cost_s == pytest.approx(0.5 * steps * TRAIN_WALL_OVER_STEPS, abs=0.1)
    assert all(costed[s.name].cost_s == s.cost_s for s in stages if s.kind != "train")

    # Elapsed time at 2 jobs, by the runner's rule: the trainings of both seeds run two at a time, then what
    # needs them; never less than the longest chain, never more than everything one after another.
    total = sum(s.cost_s for s in costed.values())
    wall = plan_module.simulated_wall_seconds(list(costed.values()), jobs=2)
    assert plan_module.simulated_wall_seconds(list(costed.values()), jobs=1) == pytest.approx(total)
    longest_chain = costed["train-causal_s0"].cost_s + costed["search-causal_s0"].cost_s + costed["tables"].cost_s
    assert longest_chain <= wall < total
    text = format_plan(list(costed.values()), jobs=2, threads=1, timed=True)
    assert "trainings timed on this machine now" in text and "2 jobs side by side: about" in text


def test_a_changed_preset_reruns_its_models_and_everything_downstream(tmp_path, fake_stages, monkeypatch):
    import dataclasses

    from causal_act.presets import PRESETS

    cfg = _cfg(tmp_path, methods=("ACT", "Causal-ACT"), train_seeds=(0,))
    run_study(cfg, pool="inline", **QUIET)
    # A result written before the resolved config was a parameter: matched through the run's own run.json.
    stage_file = cfg.out / "stages" / "train-act_s0.json"
    legacy = json.loads(stage_file.read_text())
    trained = {k: legacy["params"].pop(k) for k in ("policy_config", "schedule")}
    stage_file.write_text(json.dumps(legacy))
    run_json = Path(legacy["params"]["run"]) / "run.json"
    run_json.write_text(json.dumps({"policy_config": trained["policy_config"],
                                    "plan": {"schedule": trained["schedule"]}}))
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["tables"]

    # Causal-ACT's cpu preset changes: its training, search and evaluations rerun; ACT's stay done.
    cpu = PRESETS["cpu"]
    monkeypatch.setitem(PRESETS, "cpu", dataclasses.replace(cpu, graph={**cpu.graph, "graph_granularity": "token"}))
    status = plan_status(plan_stages(cfg))
    assert status["train-causal_s0"] == status["search-causal_s0"] == status["eval-causal_s0-id"] == CHANGED
    assert status["train-act_s0"] == status["eval-act_s0-ood"] == DONE and status["record-distractors"] == DONE
    fake_stages.clear()
    run_study(cfg, pool="inline", **QUIET)
    assert [c for c in fake_stages if c[0] != "eval"] == [("train", "causal_s0"), ("search", "causal_s0")]
    assert len([c for c in fake_stages if c[0] == "eval"]) == 2
    params = json.loads((cfg.out / "stages" / "train-causal_s0.json").read_text())["params"]
    assert params["policy_config"]["graph_granularity"] == "token"
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["tables"]


def test_every_training_of_a_cpu_study_runs_in_fp32_and_one_trained_otherwise_is_trained_again(tmp_path,
                                                                                               fake_stages):
    cfg = _cfg(tmp_path, methods=("ACT",), train_seeds=(0,))
    assert {s.params["precision"] for s in plan_stages(cfg) if s.kind == "train"} == {"fp32"}
    assert {s.params["precision"] for s in plan_stages(_cfg(tmp_path, preset="paper")) if s.kind == "train"} == \
        {"auto"}
    run_study(cfg, pool="inline", **QUIET)
    # A result from before precision was a parameter counts by the precision it records it trained at.
    stage_file = cfg.out / "stages" / "train-act_s0.json"
    record = json.loads(stage_file.read_text())
    del record["params"]["precision"]
    for trained_at, status in (("fp32", DONE), ("bf16", CHANGED)):
        stage_file.write_text(json.dumps({**record, "result": {**record["result"], "precision": trained_at}}))
        assert plan_status(plan_stages(cfg))["train-act_s0"] == status, trained_at


def test_a_superseded_training_is_moved_aside_not_deleted(tmp_path):
    run = tmp_path / "runs" / "causal_s0"
    (run / "last").mkdir(parents=True)
    (run / "last" / "config.json").write_text("{}")
    (run / "run.json").write_text(json.dumps({"policy_config": {"graph_granularity": "element"},
                                              "plan": {"schedule": {"steps": 3000}}}))
    assert S._trained_other_config(run, "causal-act", {"graph_granularity": "token"})
    assert not S._trained_other_config(run, "causal-act", {"graph_granularity": "element"})
    # A field added after the run trained counts at its default (what the run trained), at any other value not.
    assert not S._trained_other_config(run, "causal-act", {"graph_granularity": "element", "graph_anchor": None})
    assert S._trained_other_config(run, "causal-act", {"graph_granularity": "element", "graph_anchor": "AA=="})
    supersede(run)
    assert not run.exists()
    (old,) = (tmp_path / "runs").glob("causal_s0.superseded-*")
    assert (old / "last" / "config.json").is_file()


def test_a_stage_not_done_is_not_needed_when_its_dependents_are(tmp_path, fake_stages):
    cfg = _cfg(tmp_path, methods=("ACT",), train_seeds=(0,))
    run_study(cfg, pool="inline", **QUIET)
    (cfg.out / "stages" / "train-act_s0.json").unlink()  # e.g. lost; both evaluations are done
    assert plan_status(plan_stages(cfg))["train-act_s0"] == NOT_NEEDED


def test_failed_stage_skips_its_dependents_and_the_tables_show_the_row_missing(tmp_path, fake_stages, monkeypatch):
    def broken(p, threads):
        if p["model"] == "act_s1":
            raise RuntimeError("out of memory (simulated)")
        return _fake_train(p, threads)

    monkeypatch.setitem(S.EXECUTORS, "train", broken)
    cfg = _cfg(tmp_path, methods=("ACT",))
    report = run_study(cfg, pool="inline", **QUIET)
    assert list(report.failed) == ["train-act_s1"] and "simulated" in report.failed["train-act_s1"]
    assert sorted(report.skipped) == ["eval-act_s1-id", "eval-act_s1-ood"]
    table = json.loads((cfg.out / "table1.json").read_text())["rows"][0]
    assert table["method"] == "ACT" and table["seeds"] == [0]
    assert {(m["train_seed"], m["split"]) for m in table["missing"]} == {(1, "id"), (1, "ood")}
    assert "seed 1 OOD" in (cfg.out / "table1.md").read_text()
    # Fixed and rerun: only the failed part runs.
    monkeypatch.setitem(S.EXECUTORS, "train", _fake_train)
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["train-act_s1", "eval-act_s1-id",
                                                                 "eval-act_s1-ood", "tables"]


def test_independent_stages_run_in_parallel_and_after_their_dependencies(tmp_path, fake_stages, monkeypatch):
    lock, state = threading.Lock(), {"now": 0, "peak": 0}
    finished: list[str] = []

    def slow(fn):
        def run(p, threads):
            with lock:
                state["now"] += 1
                state["peak"] = max(state["peak"], state["now"])
            time.sleep(0.05)
            out = fn(p, threads)
            with lock:
                state["now"] -= 1
                finished.append(p.get("model") or p.get("file") or p.get("scene"))
            return out
        return run

    for kind, fn in (("record", _fake_record), ("train", _fake_train), ("eval", _fake_eval)):
        monkeypatch.setitem(S.EXECUTORS, kind, slow(fn))
    cfg = _cfg(tmp_path, methods=("ACT",), train_seeds=(0, 1, 2))
    stages = plan_stages(cfg)
    report = run_stages(needed_stages(stages), jobs=2, pool="thread", threads=1, **QUIET)
    assert report.ok and state["peak"] == 2  # the three trainings (and six evals) overlap two at a time
    assert finished[0] == "distractors"  # every training waited for the dataset
    for seed in (0, 1, 2):
        assert finished.index(f"act_s{seed}") < finished.index(str(cfg.out / "evals" / f"act_s{seed}_ood.json"))


def test_one_job_runs_the_plans_first_ready_stage_next_so_a_cut_study_leaves_whole_rows(tmp_path, fake_stages):
    """Inline (one job): after each stage the next is the plan's first ready one, so a row's evaluations run
    before the next row's training (before: every training ready at the start ran first)."""
    cfg = _cfg(tmp_path, methods=("ACT",), train_seeds=(0, 1))
    report = run_stages(needed_stages(plan_stages(cfg)), pool="inline", threads=1, **QUIET)
    assert report.ok
    order = [name for kind, name in fake_stages if kind in ("train", "eval")]
    first_eval = next(i for i, name in enumerate(order) if "act_s0_" in str(name))
    assert order[0] == "act_s0" and order.index("act_s1") > first_eval, order


def _fake_trainer(note):
    """trainer.train's stand-in: tells ``note`` its config and writes, like the trainer, the best model."""
    def train(cfg, progress=True):
        note(cfg)
        (cfg.out / "best").mkdir(parents=True, exist_ok=True)
        (cfg.out / "best" / "model.safetensors").write_bytes(b"weights")
        return {"steps": 1}
    return train


def test_training_stage_resumes_a_partial_run(tmp_path, monkeypatch):
    import causal_act.training.trainer as trainer

    seen = []
    monkeypatch.setattr(trainer, "train", _fake_trainer(lambda cfg: seen.append(cfg.resume)))
    params = {"run": str(tmp_path / "run"), "data": str(tmp_path / "data"), "policy": "act", "preset": "cpu",
              "seed": 0, "overrides": {}, "steps": 5}
    assert S.run_train(params, 1)["resumed"] is False
    (tmp_path / "run" / "last").mkdir(parents=True)
    (tmp_path / "run" / "last" / "config.json").write_text("{}")  # what a killed run leaves behind
    assert S.run_train(params, 1)["resumed"] is True and seen == [False, True]



def test_an_anchored_training_stage_trains_around_the_graph_its_search_wrote(tmp_path, monkeypatch):
    import causal_act.training.trainer as trainer
    from causal_act.policies.causal_act.graph import unpack_graph
    from causal_act.policies.causal_act.graph_io import save_graph

    seen = []
    monkeypatch.setattr(trainer, "train", _fake_trainer(lambda cfg: seen.append(cfg.overrides)))
    g = np.zeros((8, 10), np.uint8)
    g[4, 5] = g[5, 6] = 1
    save_graph(tmp_path / "g.npy", g)
    params = {"run": str(tmp_path / "run"), "data": str(tmp_path / "data"), "policy": "causal-act", "preset": "cpu",
              "seed": 0, "overrides": {"graph_p": 0.0, "graph_p_max": 1.0}, "steps": 5,
              "anchor_graph": str(tmp_path / "g.npy")}
    S.run_train(params, 1)
    np.testing.assert_array_equal(unpack_graph(seen[0]["graph_anchor"], (8, 10)), g)
    assert seen[0]["graph_p_max"] == 1.0 and "graph_anchor" not in params["overrides"]

# --------------------------------------------------------------------------------------------------------------
# Tables from fixed evaluation records.
# --------------------------------------------------------------------------------------------------------------
def _tables_from_fixtures(tmp_path):
    """The tables stage of a 2-seed study, run on the fixed evaluation records in tests/fixtures/study."""
    cfg = _cfg(tmp_path)
    (cfg.out / "evals").mkdir(parents=True)
    for f in FIXTURES.glob("*.json"):
        shutil.copy(f, cfg.out / "evals" / f.name)
    tables = next(s for s in plan_stages(cfg) if s.kind == "tables")
    write_tables(cfg.out, tables.params["rows"], preset="cpu")
    return cfg


def test_tables_from_fixtures(tmp_path):
    cfg = _tables_from_fixtures(tmp_path)

    t1 = json.loads((cfg.out / "table1.json").read_text())["rows"]
    assert [r["method"] for r in t1] == ["ACT", "Causal-ACT"]
    act, causal = t1
    assert act["seeds"] == [0, 1] and act["missing"] == []
    assert act["ood"] == {"touched": 0.85, "lifted": 0.55, "transfer": 0.25}
    assert act["id"] == {"touched": 1.0, "lifted": 0.975, "transfer": 0.85}
    cell = act["ood_intervals"]["transfer"]
    assert cell["successes"] == 10 and cell["episodes"] == 40 and cell["per_seed"] == {"0": 0.2, "1": 0.3}
    assert cell["seed_t95"] == [0.0, 0.8853]  # 0.25 +- 12.706 * 0.0707 / sqrt(2), clipped at 0
    assert cell["pooled_wilson95"] == [0.1419, 0.4019]
    assert act["paper"]["ood"]["transfer"] == 0.23 and act["paper"]["id"]["transfer"] == 0.89
    assert causal["seeds"] == [0] and causal["ood_intervals"]["transfer"]["seed_t95"] is None  # one seed: n/a
    assert {(m["train_seed"], m["split"]) for m in causal["missing"]} == {(1, "ood"), (1, "id")}

    t2 = json.loads((cfg.out / "table2.json").read_text())["rows"]
    assert [r["method"] for r in t2] == list(METHOD_NAMES) and all("id" not in r for r in t2)
    full = next(r for r in t2 if r["method"] == "Causal-ACT (full graph)")
    assert full["ood"] == {"touched": 0.1, "lifted": 0.05, "transfer": 0.0}
    assert next(r for r in t2 if r["method"] == "ACT + DR (k=0)")["ood"] is None  # no evaluation: shown missing

    md = (cfg.out / "table1.md").read_text()
    assert "| ACT | 2 x 20 | **0.85** t[" in md and "| *paper* | 3 x 50 | 0.87 | 0.54 | 0.23 | 0.99" in md
    assert "Causal-ACT: seed 1 OOD, seed 1 ID" in md
    assert "| ACT + DR (k=0) | 0 x 0 | missing | missing | missing |" in (cfg.out / "table2.md").read_text()
    csv_lines = (cfg.out / "table2.csv").read_text().splitlines()
    assert csv_lines[0].startswith("method,source,split,metric,mean")
    assert len(csv_lines) == 1 + 8 * 3 * 2  # ours + paper for every method and metric
    for name in ("table1.png", "table2.png"):
        assert (cfg.out / name).read_bytes()[:4] == b"\x89PNG"


def test_findings_from_fixtures(tmp_path):
    cfg = _tables_from_fixtures(tmp_path)
    found = {f["key"]: f for f in json.loads((cfg.out / "findings.json").read_text())["findings"]}

    drop = found["act_drop"]  # ID 0.9 / 0.8 against OOD 0.2 / 0.3 over seeds 0 and 1
    assert drop["ours"] == pytest.approx(0.6) and drop["paper"] == pytest.approx(0.66)
    assert drop["per_seed"] == [0.7, 0.5] and drop["paired_seeds"] == [0, 1]
    assert drop["seed_t95"] == pytest.approx([0.6 - 12.706 * 0.1, 1.0], abs=1e-3)  # clipped at +1
    assert drop["episode95"][0] > 0  # the episodes alone would say it holds; two seeds do not
    assert drop["verdict"] == "not shown"
    assert found["causal_closes_drop"]["verdict"] == "not testable"  # it presupposes the drop
    gain = found["causal_closes_drop"]  # Causal-ACT has seed 0 only: paired on it, episode interval
    assert gain["paired_seeds"] == [0] and gain["per_seed"] == [0.55] and gain["seed_t95"] is None
    assert found["searched_above_random"]["verdict"] == "not testable"  # no random-graph evaluation
    assert found["searched_above_random"]["ours"] is None  # but the paper's value is there: 0.82 - 0.48
    assert found["searched_above_random"]["paper"] == pytest.approx(0.34)
    assert found["dr_improves_as_k_falls"]["ours"] is None and found["dr_improves_as_k_falls"]["note"] == "no DR row"
    full = found["full_graph_near_zero"]  # 0 of 20: Wilson upper 0.161 > 0.10
    assert full["ours"] == 0.0 and full["verdict"] == "not shown"
    md = (cfg.out / "findings.md").read_text()
    assert "| ACT's OOD transfer is well below its ID transfer | ACT ID - ACT OOD > 0 | +0.66 | +0.600 | 0 1 |" in md
    # the paper's gap, no row
    assert "| Causal-ACT OOD - Causal-ACT (random graph) OOD > 0 | +0.34 | missing | - |" in md


def test_verdict_rules_and_newcombe_interval():
    from causal_act.evaluation.stats import newcombe_difference
    from causal_act.study.findings import verdict

    # Newcombe (1998), Statistics in Medicine 17:873, example (a): 56/70 - 48/80, method 10 gives [0.0524, 0.3339].
    assert newcombe_difference(56, 70, 48, 80) == pytest.approx((0.0524, 0.3339), abs=1e-4)
    episodes_only = {"seed_t95": None, "episode95": [0.05, 0.3]}
    assert verdict(episodes_only, 0.0) == "holds" and verdict(episodes_only, 0.1) == "not shown"
    assert verdict(episodes_only, 0.4) == "contradicted"
    assert verdict({"ours": None, "paper": 0.3}, 0.0) == "not testable"  # a row missing: no interval
    seeds_first = {"seed_t95": [-0.1, 0.2], "episode95": [0.05, 0.3]}  # the seed interval decides
    assert verdict(seeds_first, 0.0) == "not shown"
    assert verdict({"seed_t95": None, "episode95": [0.0, 0.08]}, 0.1, above=False) == "holds"  # below 0.1
    assert verdict({"seed_t95": None, "episode95": [0.12, 0.3]}, 0.1, above=False) == "contradicted"


def test_t_interval():
    assert t_interval([0.5]) is None
    lo, hi = t_interval([0.4, 0.5, 0.6])
    assert lo == pytest.approx(0.5 - 4.303 * 0.1 / 3**0.5, abs=1e-4) and hi == pytest.approx(1 - lo, abs=1e-4)


# --------------------------------------------------------------------------------------------------------------
# The command line.
# --------------------------------------------------------------------------------------------------------------
def test_reproduce_dry_run_and_errors(tmp_path, capsys):
    argv = ["reproduce", "--out", str(tmp_path / "out"), "--work", str(tmp_path / "work"), "--seeds", "0",
            "--only", "act", "Causal-ACT", "--episodes", "4", "--eval-episodes", "2", "--dry-run"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "train-causal_s0" in out and "search-causal_s0" in out and "dr0" not in out
    assert "9 of 9 stages to run" in out
    # The two trainings' steps were timed here (one process, this machine's threads), and cost the plan.
    assert "timing 2 training configuration(s) on this machine: 1 process(es)" in out
    timed = [float(line.split(": ")[1].split()[0]) for line in out.splitlines() if " s a step on " in line]
    assert len(timed) == 2 and all(t > 0 for t in timed) and "trainings timed on this machine now" in out
    assert not (tmp_path / "out").exists()  # a dry run writes nothing
    assert main(argv + ["--no-timing"]) == 0
    assert "timing" not in capsys.readouterr().out

    assert main(argv[:-1][:10] + ["nope", "--dry-run"]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reproduce", "--jobs", "0", "--dry-run"])
    assert "argument --jobs: must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reproduce", "--preset", "gpu"])
    assert "invalid choice: 'gpu'" in capsys.readouterr().err


def test_tables_only_writes_the_tables_of_a_study_in_progress_and_runs_nothing(tmp_path, capsys):
    out, work = tmp_path / "out", tmp_path / "work"
    (out / "evals").mkdir(parents=True)
    for f in FIXTURES.glob("*.json"):  # ACT seeds 0 and 1 evaluated, Causal-ACT only seed 0
        shutil.copy(f, out / "evals" / f.name)
    argv = ["reproduce", "--out", str(out), "--work", str(work), "--seeds", "0", "1", "--episodes", "4",
            "--eval-episodes", "3", "--tables-only"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| ACT | 2 x 20 | **0.85** t[" in (out / "table1.md").read_text() and "| ACT | 2 x 20 |" in printed
    assert "Causal-ACT: seed 1 OOD, seed 1 ID" in (out / "table1.md").read_text()
    assert "rows still missing evaluations: Causal-ACT," in printed
    assert (out / "findings.md").is_file() and (out / "table2.png").read_bytes()[:4] == b"\x89PNG"
    assert not work.exists() and not (out / "stages").exists()  # nothing recorded, trained or evaluated


# --------------------------------------------------------------------------------------------------------------
# A tiny study end to end through the real stages.
# --------------------------------------------------------------------------------------------------------------
def test_tiny_study_end_to_end(tmp_path):
    cfg = StudyConfig(preset="cpu", train_seeds=(0,), out=tmp_path / "out", work=tmp_path / "work", episodes=2,
                      eval_episodes=1, search_iterations=2, random_graphs=2, steps=2, overrides=dict(TINY),
                      pipeline={"image_size": SMALL, "render_size": SMALL, "quality": "fast"},
                      methods=("ACT", "Causal-ACT", "ACT + DR (k=0)", "Causal-ACT (random graph)",
                               "Causal-ACT (full graph)"))
    report = run_study(cfg, pool="inline", threads=1, **QUIET)
    assert report.ok, report.failed
    out = cfg.out
    t1 = json.loads((out / "table1.json").read_text())["rows"]
    assert [r["method"] for r in t1] == ["ACT", "Causal-ACT"] and all(r["seeds"] == [0] for r in t1)
    assert all(set(r["ood"]) == {"touched", "lifted", "transfer"} and r["id"] is not None for r in t1)
    t2 = {r["method"]: r for r in json.loads((out / "table2.json").read_text())["rows"]}
    assert t2["Causal-ACT (random graph)"]["ood_intervals"]["transfer"]["episodes"] == 2  # 2 graphs x 1 episode
    assert t2["ACT + DR (k=6)"]["ood"] is None
    assert "| train | 3 |" in (out / "stage_times.md").read_text()  # ACT, Causal-ACT, DR (k=0)
    findings = json.loads((out / "findings.json").read_text())["findings"]
    assert len(findings) == 6 and all(f["verdict"] in ("holds", "contradicted", "not shown", "not testable")
                                      for f in findings)
    # Every clean-scene evaluation is in the OOD log with its reason: ACT, Causal-ACT, DR, 2 random graphs, full.
    log = read_jsonl(out / "ood_log.jsonl")
    assert len(log) == 6 and all(r["scene"] == "clean" and r["why"].startswith("study cpu: final OOD row")
                                 for r in log)
    assert (out / "graphs" / "causal_s0.npy").is_file() and (out / "graphs" / "causal_s0.json").is_file()
    assert (out / "graphs" / "causal_s0_heatmap.png").read_bytes()[:4] == b"\x89PNG"  # g*, for the docs
    dr_id = json.loads((out / "evals" / "dr0_s0_id.json").read_text())
    assert dr_id["scene"] == "randomized:0" and dr_id["seeds"] == {"first": EVAL0, "last": EVAL0, "count": 1}
    study = json.loads((out / "study.json").read_text())
    assert study["seeds"]["eval"]["first"] == EVAL0 and study["seeds"]["search"]["first"] == 200_000
    assert study["backbone_init"] == "scratch" and study["sessions"][0]["wall_seconds"] > 0
    assert all(json.loads(p.read_text())["wall_seconds"] >= 0 for p in (out / "stages").glob("*.json"))

    # Rerun: nothing but the tables.
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["tables"]
    # A lost training result and evaluation: the training continues from RUN/last (finished: nothing to redo),
    # the evaluation resumes from its episodes.jsonl, and the row is back.
    for name in ("train-act_s0", "eval-act_s0-ood"):
        (out / "stages" / f"{name}.json").unlink()
    (out / "evals" / "act_s0_ood.json").unlink()
    report = run_study(cfg, pool="inline", threads=1, **QUIET)
    assert report.ran == ["train-act_s0", "eval-act_s0-ood", "tables"]
    assert json.loads((out / "stages" / "train-act_s0.json").read_text())["result"]["resumed"] is True
    assert len(read_jsonl(out / "ood_log.jsonl")) == 7


def test_tiny_study_through_ray_tasks(tmp_path):
    """The same stages as Ray tasks (a local Ray cluster here; a real one with --ray-address): same rows."""
    pytest.importorskip("ray", reason="the ray extra is not installed")  # setup.sh installs it with the tests
    cfg = StudyConfig(preset="cpu", train_seeds=(0,), out=tmp_path / "out", work=tmp_path / "work", episodes=2,
                      eval_episodes=1, search_iterations=2, steps=2, overrides=dict(TINY),
                      pipeline={"image_size": SMALL, "render_size": SMALL, "quality": "fast"}, methods=("ACT",))
    report = run_study(cfg, jobs=2, pool="ray", threads=1, **QUIET)
    assert report.ok, report.failed
    assert report.ran[-1] == "tables" and {"train-act_s0", "eval-act_s0-id", "eval-act_s0-ood"} <= set(report.ran)
    row = json.loads((cfg.out / "table1.json").read_text())["rows"][0]
    assert row["method"] == "ACT" and row["seeds"] == [0] and row["id"] is not None and row["ood"] is not None
    study = json.loads((cfg.out / "study.json").read_text())
    assert study["sessions"][-1]["pool"] == "ray"
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["tables"]  # resumable as with local processes
    with pytest.raises(ValueError, match="Ray assigns the GPUs"):
        run_stages([], pool="ray", gpus=("0",), **QUIET)


def test_the_headline_rows_run_first_and_the_tables_keep_the_papers_order(tmp_path):
    stages = build_plan("cpu", [0, 1, 2], tmp_path / "out", tmp_path / "work", episodes=50, eval_episodes=200)
    trains = [s.params["model"] for s in stages if s.kind == "train"]
    assert trains == [f"{m}_s{s}" for m in ("act", "causal", "dr0", "drinf", "dr6", "dr3") for s in (0, 1, 2)]
    names = [s.name for s in stages]
    assert names.index("eval-full_s2-ood") < names.index("train-dr0_s0")  # Causal-ACT's rows before the DR sweep
    rows = next(s for s in stages if s.kind == "tables").params["rows"]
    assert [r["method"] for r in rows if r["train_seed"] == 0 and r["split"] == "ood"] == [
        *METHOD_NAMES, "Causal-ACT (masking only)", "Causal-ACT, image site (searched graph)",
        "Causal-ACT, image site (random graph)", "Causal-ACT, image site (full graph)",
        "Causal-ACT, image site from ACT (searched graph)", "Causal-ACT, image site from ACT (random graph)",
        "Causal-ACT, image site from ACT (full graph)", "Causal-ACT, adapted to g* (searched graph)",
        "Causal-ACT, adapted to g* (random graph)", "Causal-ACT, adapted to g* (full graph)",
        "Causal-ACT, static objects erased (searched graph)",
        "Causal-ACT, static objects erased (full graph)", "ACT + static erasing (no graph)",
        "Causal-ACT, adapted to g*, no erasing",
        *(f"Causal-ACT, adapted to random graph {i} ({d}) + erasing" for d in ("at g*'s density", "at 0.5")
          for i in range(3)),
        "Causal-ACT, demonstration graph + erasing",
        "Causal-ACT, a 48-episode search + erasing",
        "Causal-ACT from ACT, demonstration graph + erasing + pasting",
        "Causal-ACT from ACT, demonstration graph + erasing + pasting + brightness",
        "Causal-ACT from ACT, demonstration graph + erasing + every object pasted away from the cube's colours + "
        "brightness",
        "Causal-ACT from ACT, demonstration graph + erasing + every object pasted away from the cube's colours + "
        "brightness, 4,500 steps",
    ]  # the paper's, extras (issues 44-45's suite rows last)


def test_the_masking_only_row_is_an_extra_on_seed_0_outside_the_papers_tables(tmp_path, fake_stages):
    assert "Causal-ACT (masking only)" not in METHOD_NAMES  # a default study runs the paper's rows only
    cfg = _cfg(tmp_path, methods=("ACT", "mask"))  # training seeds 0 and 1
    stages = {s.name: s for s in plan_stages(cfg)}
    assert [n for n in stages if n.startswith("train-")] == ["train-act_s0", "train-act_s1", "train-mask_s0"]
    train = stages["train-mask_s0"].params
    assert train["policy"] == "causal-act" and train["overrides"] == {"graph_encoding": "none"}
    assert train["policy_config"]["graph_encoding"] == "none"  # what the stage trains, resolved
    assert set(stages["eval-mask_s0-ood"].deps) == {"train-mask_s0", "search-mask_s0"}
    assert run_study(cfg, pool="inline", **QUIET).ok
    extras = json.loads((cfg.out / "extras.json").read_text())["rows"]
    assert [(r["method"], r["seeds"]) for r in extras] == [("Causal-ACT (masking only)", [0])]
    assert "Causal-ACT (masking only)" in (cfg.out / "extras.md").read_text()
    table2 = json.loads((cfg.out / "table2.json").read_text())["rows"]
    assert "Causal-ACT (masking only)" not in {r["method"] for r in table2}


def test_the_image_site_rows_train_their_options_and_search_with_theirs(tmp_path, fake_stages):
    cfg = _cfg(tmp_path, methods=("Causal-ACT", "img", "random_img", "full_img"), train_seeds=(0,))
    stages = {s.name: s for s in plan_stages(cfg)}
    train = stages["train-causal_img_s0"].params
    assert train["policy_config"]["graph_site"] == "image" and train["policy_config"]["graph_encoding"] == "add"
    search = stages["search-causal_img_s0"]
    assert search.params["search_options"] == {"graphs_per_iteration": 4, "keep_probability": 0.5, "rule": "lcb:2"}
    assert search.params["iterations"] == 5 * cfg.search_iterations
    assert search.cost_s == pytest.approx(20 * stages["search-causal_s0"].cost_s)  # 4 graphs, 5x the iterations
    assert "search_options" not in stages["search-causal_s0"].params  # the paper's search keeps its parameters
    assert {n for n in stages if n.startswith("eval-")} == {
        "eval-causal_s0-id", "eval-causal_s0-ood", "eval-img_s0-id", "eval-img_s0-ood", "eval-random_img_s0-ood",
        "eval-full_img_s0-ood"}
    assert run_study(cfg, pool="inline", **QUIET).ok
    extras = {r["method"] for r in json.loads((cfg.out / "extras.json").read_text())["rows"]}
    assert extras == {"Causal-ACT, image site (searched graph)", "Causal-ACT, image site (random graph)",
                      "Causal-ACT, image site (full graph)"}


def test_a_training_from_before_a_config_field_existed_is_unchanged_at_the_fields_default(tmp_path, fake_stages):
    cfg = _cfg(tmp_path, methods=("Causal-ACT",), train_seeds=(0,))
    run_study(cfg, pool="inline", **QUIET)
    stage_file = cfg.out / "stages" / "train-causal_s0.json"
    record = json.loads(stage_file.read_text())
    for name in ("graph_site", "graph_p_max"):  # fields added after the committed study trained
        del record["params"]["policy_config"][name]
    stage_file.write_text(json.dumps(record))
    assert [s.name for s in needed_stages(plan_stages(cfg))] == ["tables"]
    record["params"]["policy_config"]["graph_p"] = 0.4  # a field that did change still counts
    stage_file.write_text(json.dumps(record))
    assert plan_status(plan_stages(cfg))["train-causal_s0"] == CHANGED


def test_the_extra_row_is_read_against_causal_act_and_act_on_the_seeds_they_share(tmp_path):
    """extras.md/json: the masking-only row minus Causal-ACT and minus ACT, paired by training seed (the mask row
    has seed 0 only), split by split; a split the other row lacks is 'not run yet', not a number."""
    n = 200
    transfers = {("ACT", 0, "ood"): 40, ("ACT", 1, "ood"): 30, ("ACT", 0, "id"): 180, ("Causal-ACT", 0, "ood"): 70,
                 ("Causal-ACT (masking only)", 0, "ood"): 50, ("Causal-ACT (masking only)", 0, "id"): 150}
    rows = []
    for (method, seed, split), k in transfers.items():
        file = tmp_path / "evals" / f"{method}_{seed}_{split}.json"
        file.parent.mkdir(parents=True, exist_ok=True)
        rate = {"rate": k / n, "successes": k, "n": n}
        file.write_text(json.dumps({"method": method, "train_seed": seed, "split": split, "episodes": n,
                                    **{key: dict(rate) for key in S.RATES}}))
        rows.append({"method": method, "train_seed": seed, "split": split, "file": str(file)})
    write_tables(tmp_path / "out", rows, "cpu")
    extras = json.loads((tmp_path / "out" / "extras.json").read_text())
    got = {(c["against"], c["split"]): c for c in extras["comparisons"]}
    assert set(got) == {(o, s) for o in ("Causal-ACT", "ACT") for s in ("ood", "id")}
    assert got["Causal-ACT", "ood"]["ours"] == pytest.approx(-0.10) and got["Causal-ACT", "ood"]["paired_seeds"] == [0]
    assert got["ACT", "ood"]["ours"] == pytest.approx(0.05)  # seed 0 only: ACT's seed 1 has no partner
    assert got["ACT", "id"]["ours"] == pytest.approx(-0.15)
    lo, hi = got["ACT", "id"]["episode95"]
    assert lo < -0.15 < hi < 0 and got["ACT", "id"]["seed_t95"] is None  # one seed: no seed interval
    assert got["Causal-ACT", "id"]["ours"] is None  # Causal-ACT's ID evaluation is missing
    text = (tmp_path / "out" / "extras.md").read_text()
    assert "| Causal-ACT (masking only) | Causal-ACT | OOD | 0 | -0.100 |" in text and "not run yet" in text


def test_search_vs_random_places_the_searched_graph_among_the_random_ones(tmp_path):
    from causal_act.study.search_vs_random import figure, percentile, search_vs_random

    def rate(r):
        return {"rate": r, "successes": int(r * 200), "n": 200}

    files = {"causal": tmp_path / "causal_s0_ood.json", "random": tmp_path / "random_s0_ood.json"}
    files["causal"].write_text(json.dumps({"episodes": 200, "transferred": rate(0.3)}))
    files["random"].write_text(json.dumps({"episodes": 200, "transferred": rate(0.225), "per_graph": [
        {"name": f"random_{i}", "transferred": t} for i, t in enumerate((0.1, 0.2, 0.3, 0.3))]}))
    (tmp_path / "stages").mkdir()
    (tmp_path / "stages" / "search-causal_s0.json").write_text(json.dumps(
        {"result": {"diagnostics": {"r2_loo": -0.03, "best_graph_kept_fraction": 0.503}}}))
    rows = [{"method": "Causal-ACT", "train_seed": 0, "split": "ood", "file": str(files["causal"])},
            {"method": "Causal-ACT (random graph)", "train_seed": 0, "split": "ood", "file": str(files["random"])},
            {"method": "Causal-ACT", "train_seed": 1, "split": "ood", "file": str(tmp_path / "not_yet.json")}]
    [rec] = search_vs_random(rows, tmp_path / "stages")  # seed 1 has no evaluation yet: left out
    assert rec["train_seed"] == 0 and rec["random_graphs"] == 4 and rec["random_mean"] == 0.225
    assert rec["percentile"] == 0.75  # two graphs below 0.3, two tied (half each): (2 + 1) / 4
    assert rec["search_r2_loo"] == -0.03 and rec["kept_fraction"] == 0.503
    assert percentile(0.5, [0.1, 0.2]) == 1.0 and percentile(0.0, [0.1, 0.2]) == 0.0
    figure([rec], tmp_path / "search_vs_random.png", "cpu")
    assert (tmp_path / "search_vs_random.png").read_bytes()[:4] == b"\x89PNG"
    # The image-site configuration is placed among its own random graphs, with its own search's diagnostics.
    from causal_act.study.methods import CONFIGURATIONS

    paper, image_site, fine_tuned, adapted, erased = CONFIGURATIONS
    assert (paper.searched.alias, paper.random.alias, paper.full.alias) == ("causal", "random", "full")
    img, random_img, stem = image_site.searched, image_site.random, image_site.stem
    assert (img.alias, random_img.alias, stem) == ("img", "random_img", "search_vs_random_img")
    ft = fine_tuned
    assert (ft.searched.alias, ft.full.alias, ft.stem) == ("ft", "full_ft", "search_vs_random_ft")
    (tmp_path / "stages" / "search-causal_img_s0.json").write_text(json.dumps(
        {"result": {"diagnostics": {"r2_loo": 0.4, "best_graph_kept_fraction": 0.3}}}))
    img_rows = [{**r, "method": {"Causal-ACT": img.name, "Causal-ACT (random graph)": random_img.name}[r["method"]]}
                for r in rows]
    assert search_vs_random(img_rows, tmp_path / "stages") == []  # not the paper's rows
    [rec_img] = search_vs_random(img_rows, tmp_path / "stages", img, random_img)
    assert rec_img["percentile"] == 0.75 and rec_img["search_r2_loo"] == 0.4 and rec_img["kept_fraction"] == 0.3
    # The configuration adapted to its g*: its random graphs run on the model it was searched on, and its search's
    # diagnostics are that model's search.
    anc, random_anc = adapted.searched, adapted.random
    assert (anc.model, random_anc.model, adapted.stem) == ("causal_anc", "causal_ft3k", "search_vs_random_anc")
    (tmp_path / "stages" / "search-causal_ft3k_s0.json").write_text(json.dumps(
        {"result": {"diagnostics": {"r2_loo": 0.25, "best_graph_kept_fraction": 0.0875}}}))
    anc_rows = [{**r, "method": {"Causal-ACT": anc.name, "Causal-ACT (random graph)": random_anc.name}[r["method"]]}
                for r in rows]
    [rec_anc] = search_vs_random(anc_rows, tmp_path / "stages", anc, random_anc)
    assert rec_anc["search_r2_loo"] == 0.25 and rec_anc["kept_fraction"] == 0.0875
    # Round 10's: round 3's random-graph row, its own search's (the stage-1 run searched longer) diagnostics.
    se = erased.searched
    assert (se.model, erased.random.alias, erased.full.alias) == ("causal_se", "random_anc", "full_se")
    (tmp_path / "stages" / "search-causal_wide_s0.json").write_text(json.dumps(
        {"result": {"diagnostics": {"r2_loo": 0.18, "best_graph_kept_fraction": 0.1625}}}))
    se_rows = [{**r, "method": {"Causal-ACT": se.name, "Causal-ACT (random graph)": random_anc.name}[r["method"]]}
               for r in rows]
    [rec_se] = search_vs_random(se_rows, tmp_path / "stages", se, random_anc)
    assert rec_se["search_r2_loo"] == 0.18 and rec_se["kept_fraction"] == 0.1625


def _transfer_cell(per_seed: dict[int, float]) -> dict:
    """A table cell's intervals of transfer rates over training seeds, 200 episodes each (no seed interval)."""
    counts = {str(s): [round(r * 200), 200] for s, r in per_seed.items()}
    return {"transfer": {"mean": sum(per_seed.values()) / len(per_seed), "seed_t95": None,
                         "successes": sum(c[0] for c in counts.values()), "episodes": 200 * len(per_seed),
                         "per_seed": {str(s): r for s, r in per_seed.items()}, "per_seed_counts": counts}}


def test_findings_read_on_another_configurations_rows():
    from causal_act.study.findings import judge_findings

    cell = _transfer_cell
    rows = [{"method": "ACT", "ood_intervals": cell({0: 0.2}), "id_intervals": cell({0: 0.9})},
            {"method": "Causal-ACT", "ood_intervals": cell({0: 0.3})},  # the paper's: must not be read
            {"method": "g*", "ood_intervals": cell({0: 0.7}), "id_intervals": cell({0: 0.8})},
            {"method": "random", "ood_intervals": cell({0: 0.4})}, {"method": "full", "ood_intervals": cell({0: 0.05})}]
    got = {f["key"]: f for f in judge_findings(rows, "g*", "random", "full")}
    assert got["causal_closes_drop"]["ours"] == pytest.approx(0.5) and got["causal_closes_drop"]["verdict"] == "holds"
    assert got["searched_above_random"]["ours"] == pytest.approx(0.3) and "g* OOD - random OOD" in got[
        "searched_above_random"]["test"]
    assert got["full_graph_near_zero"]["ours"] == pytest.approx(0.05)
    assert got["causal_near_best_dr"]["verdict"] == "not testable"  # no DR row
    paper = {f["key"]: f for f in judge_findings(rows)}
    assert paper["causal_closes_drop"]["ours"] == pytest.approx(0.1)


def test_targets_of_a_configuration_follow_their_fixed_rules():
    from causal_act.study.targets import judge_targets, targets_markdown

    cell = _transfer_cell
    rows = {"g*": {"method": "g*", "seeds": [0, 1], "ood_intervals": cell({0: 0.85, 1: 0.79}),
                   "id_intervals": cell({0: 0.90, 1: 0.92})}}
    per_seed = [{"train_seed": 0, "percentile": 1.0}, {"train_seed": 1, "percentile": 0.975}]
    got = {t["key"]: t for t in judge_targets(rows, "g*", per_seed, {0: 0.35, 1: 0.25})}
    assert got["ood"]["ours"] == pytest.approx(0.82) and got["ood"]["met"] is True  # the mean over seeds
    assert got["ood"]["interval_verdict"] == "not shown"  # 0.80 lies inside its interval
    assert got["id"]["met"] is True and got["gap"]["ours"] == pytest.approx(-0.09) and got["gap"]["met"] is False
    assert got["r2"]["met"] is False and got["r2"]["ours"] == 0.25  # seed 1 misses: every seed must reach it
    assert got["percentile"]["met"] is True and got["percentile"]["ours"] == 0.975
    assert judge_targets(rows, "not evaluated", per_seed, {}) == []
    # Before the random graphs are evaluated, the searches' R^2 is judged and the percentile is not yet.
    early = {t["key"]: t for t in judge_targets(rows, "g*", [], {0: 0.35, 1: None})}
    assert early["r2"]["met"] is True and early["r2"]["per_seed"] == {0: 0.35} and early["percentile"]["met"] is None
    text = targets_markdown([("g*", list(got.values()))], "cpu")
    assert "| OOD transfer >= 0.8 | 0.820 | 0.850 / 0.790 |" in text and "**no**" in text


def test_stage_times_count_a_resumed_training_by_its_own_time(tmp_path):
    # A training resumed in a later session (or copied in and found finished) runs for seconds as a stage; its
    # time is the trainer's train_seconds, accumulated over every piece of it.
    from causal_act.study.tables import stage_times, stage_times_markdown

    stages = tmp_path / "stages"
    stages.mkdir()
    (stages / "train-act_s0.json").write_text(json.dumps(
        {"stage": "train-act_s0", "kind": "train", "wall_seconds": 13.0, "result": {"train_seconds": 7446.3}}))
    (stages / "eval-act_s0-id.json").write_text(json.dumps(
        {"stage": "eval-act_s0-id", "kind": "eval", "wall_seconds": 240.0, "result": {}}))
    times = {t["stage"]: t for t in stage_times(tmp_path)}
    assert times["train-act_s0"]["train_seconds"] == 7446.3 and times["train-act_s0"]["wall_seconds"] == 13.0
    assert times["eval-act_s0-id"]["train_seconds"] is None
    md = stage_times_markdown(list(times.values()))
    assert "| train | 1 | 2.1 h | 2.1 h |" in md and "| eval | 1 | 4 min | 4 min |" in md
    assert "| not recorded | 2 | 2.1 h |" in md  # per machine; these records name none


def test_stage_times_name_the_machine_and_layout_and_the_elapsed_time(tmp_path):
    from causal_act.study.tables import stage_times, stage_times_markdown

    (tmp_path / "stages").mkdir()
    for name, kind, start, end, cpu, jobs in (
        ("train-act_s0", "train", "10:00", "11:00", "Xeon", 2), ("train-act_s1", "train", "10:30", "11:30", "Xeon", 2),
        ("eval-act_s0-id", "eval", "12:00", "12:10", "EPYC", 1),
    ):
        (tmp_path / "stages" / f"{name}.json").write_text(json.dumps(
            {"stage": name, "kind": kind, "wall_seconds": 3600.0 if kind == "train" else 600.0,
             "started": f"2026-12-17T{start}:00+00:00", "finished": f"2026-12-17T{end}:00+00:00",
             "threads": 2 // jobs, "jobs": jobs, "machine": {"cpu": cpu}}))
    md = stage_times_markdown(stage_times(tmp_path))
    # Two trainings at once (10:00-11:30) and an evaluation (10 min): 2.2 h of stages in 100 min.
    assert "| all | 3 | 2.2 h | |" in md and "Elapsed while the stages' last runs ran: 100 min" in md
    assert "| Xeon | 2 | 2.0 h |" in md and "| EPYC | 1 | 10 min |" in md
    assert "| train-act_s1 | 60 min | 2 x 1 | Xeon | 2026-12-17 11:30 |" in md


# --------------------------------------------------------------------------------------------------------------
# Issue 44: the shift suite's rows (`reproduce --suite`).
# --------------------------------------------------------------------------------------------------------------
def test_suite_rows_plan_their_fixed_graphs_and_every_final_shift(tmp_path):
    from causal_act.sim.suite import SHIFT_NAMES, scene_name

    cfg = _cfg(tmp_path, methods=SUITE_ROWS, train_seeds=(1,), suite=True, suite_episodes=2)
    by = {s.name: s for s in plan_stages(cfg)}
    # ACT + erasing: ACT's fine-tune with the erasing and no graph
    act_se = by["train-act_se_s1"].params
    assert act_se["policy"] == "act" and act_se["policy_config"]["static_erasing"] == 0.8
    assert act_se["init_from"].endswith("act_s1/best") and "anchor_graph" not in act_se
    # g* without the erasing, and the shipped recipe (g* + erasing): the same g*, the same stage 1
    gstar, se = by["train-causal_gstar_s1"].params, by["train-causal_se_s1"].params
    assert gstar["anchor_graph"] == se["anchor_graph"] == str(tmp_path / "out" / "graphs" / "causal_wide_s1.npy")
    assert gstar["policy_config"]["static_erasing"] == 0 and se["policy_config"]["static_erasing"] == 0.8
    # random graphs at g*'s density need the search; at 0.5 and the demonstrations' graph do not
    assert "search-causal_wide_s1" in by["graph-causal_rndgs_0_s1"].deps
    assert by["graph-causal_rnd50_2_s1"].deps == ("record-distractors",) == by["graph-causal_demo_s1"].deps
    rnd = by["train-causal_rnd50_2_s1"].params
    assert rnd["anchor_graph"] == by["graph-causal_rnd50_2_s1"].params["graph"]
    assert rnd["policy_config"]["static_erasing"] == 0.8 and rnd["policy_config"]["graph_p"] == 0
    assert by["eval-rnd50_2_s1-shift-near-square"].params["graph_file"] == rnd["anchor_graph"]  # runs under it
    # every row on ID, clean and each final shift; the shifts on the first suite_episodes of the same final seeds
    for alias in SUITE_ROWS:
        for shift in SHIFT_NAMES:
            ev = by[f"eval-{alias}_s1-shift-{shift}"].params
            assert ev["scene"] == scene_name("final", shift)
            assert ev["seeds"] == [EVAL0, EVAL0 + 1] and by[f"eval-{alias}_s1-id"].params["seeds"][0] == EVAL0
    suite = by["suite"]
    assert len(suite.params["cells"]) == len(SUITE_ROWS) * (2 + len(SHIFT_NAMES)) == len(suite.deps)
    # issue 45's budget row: g*'s search on the same stage-1 model at 12 x 4 = 48 episodes, then the same stage 3
    s48 = by["search-causal_s48_s1"].params
    assert s48["run"] == by["search-causal_wide_s1"].params["run"] and s48["iterations"] == 12
    assert s48["search_options"] == {**by["search-causal_wide_s1"].params["search_options"]}
    assert by["train-causal_s48se_s1"].params["anchor_graph"].endswith("causal_s48_s1.npy")


def test_suite_json_rows_hold_id_every_shift_and_the_worst_clutter_shift(tmp_path, fake_stages, monkeypatch):
    from causal_act.sim.suite import SHIFT_NAMES
    from causal_act.study.suite_report import build_suite

    cfg = _cfg(tmp_path, methods=("act", "rnd50_0", "rnd50_1", "rnd50_2"), train_seeds=(0, 1), suite=True,
               suite_episodes=2)
    rates = {"shift-near-square": 0.0, "shift-light-dim": 0.1}  # a clutter and a lighting shift

    def eval_with_rates(p, threads):
        out = _fake_eval(p, threads)
        rec = json.loads(Path(p["file"]).read_text())
        n = rec["episodes"]
        k = round(n * rates.get(p["split"], 1.0))
        rec["transferred"] = {"rate": k / n, "successes": k, "n": n}
        Path(p["file"]).write_text(json.dumps(rec))
        return out

    def fake_graph(p, threads):
        Path(p["graph"]).parent.mkdir(parents=True, exist_ok=True)
        np.save(p["graph"], np.ones(4, np.uint8))
        return {}

    monkeypatch.setitem(S.EXECUTORS, "eval", eval_with_rates)
    monkeypatch.setitem(S.EXECUTORS, "graph", fake_graph)
    report = run_study(cfg, pool="inline", **QUIET)
    assert report.ok
    suite = json.loads((cfg.out / "suite.json").read_text())
    rows = {r["method"]: r for r in suite["rows"]}
    act = rows["ACT"]
    assert act["seeds"] == [0, 1] and act["id"] == 1.0
    assert set(act["shifts"]) == {"clean", *SHIFT_NAMES}
    assert act["worst_clutter_shift"] == 0.0 and act["worst_clutter_shift_name"] == "near-square"  # not light-dim
    assert act["shifts"]["light-dim"]["family"] == "lighting" and act["shifts"]["clean"]["family"] == "removal"
    pooled = rows["Causal-ACT, random graphs at 0.5 + erasing (3 a seed)"]
    assert pooled["complete"] and pooled["shifts"]["near-square"]["episodes"] == 3 * 2 * 2  # 3 graphs, 2 seeds
    assert suite["missing"] == [] and "near-square" in (cfg.out / "suite.md").read_text()
    from PIL import Image

    with Image.open(cfg.out / "suite.png") as picture:  # every row a line of cells, for people
        assert picture.format == "PNG" and picture.height > 100 and picture.width > picture.height
    # a missing evaluation is listed, not filled
    cells = next(s for s in plan_stages(cfg) if s.kind == "suite").params["cells"]
    Path(next(c["file"] for c in cells if c["split"] == "shift-recolour")).unlink()
    assert [m["split"] for m in build_suite(cells)["missing"]] == ["shift-recolour"]  # the one file removed
    # a row with a clutter shift missing for every seed has no worst clutter shift yet (one over the others would
    # flatter it)
    for c in cells:
        if c["split"] == "shift-recolour" and c["method"] == "ACT" and Path(c["file"]).is_file():
            Path(c["file"]).unlink()
    act = next(r for r in build_suite(cells)["rows"] if r["method"] == "ACT")
    assert act["worst_clutter_shift"] is None and act["worst_clutter_shift_name"].startswith("incomplete")


def test_fixed_graph_stage_draws_random_graphs_by_count_and_reads_the_demonstrations(tmp_path):
    from causal_act.data.record import RecordConfig, record_dataset
    from causal_act.policies.causal_act.graph_io import load_graph, save_graph
    from causal_act.study.methods import STATIC_ERASING_OVERRIDES

    data = tmp_path / "ds"
    record_dataset(RecordConfig(scene="distractors", episodes=2, out=data, image_size=(120, 160)), progress=False)
    base = {"policy": "causal-act", "preset": "cpu", "overrides": dict(STATIC_ERASING_OVERRIDES), "data": str(data),
            "train_seed": 1}
    gstar = np.zeros((8, 10), np.uint8)  # the cpu preset's image-site graph: a bit per cell of 8 x 10
    gstar[:2] = 1  # keeps 20 of 80 cells
    save_graph(tmp_path / "gstar.npy", gstar)

    def make(anchor: str, name: str, **extra) -> np.ndarray:
        result = S.run_graph_stage({**base, "anchor": anchor, "graph": str(tmp_path / f"{name}.npy"), **extra}, 1)
        graph, side = load_graph(tmp_path / f"{name}.npy")
        assert side["granularity"] == "token" and result["kept"] == int(graph.sum())
        return graph

    half = make("random:0.5:0", "half")
    assert half.shape == gstar.shape and half.sum() == half.size // 2
    assert not np.array_equal(half, make("random:0.5:1", "half1"))  # another graph of the same seed
    np.testing.assert_array_equal(half, make("random:0.5:0", "again"))  # drawn once: the same again
    dense = make("random:gstar:0", "dense", graph_file=str(tmp_path / "gstar.npy"))
    assert dense.sum() == gstar.sum() and not np.array_equal(dense, gstar)
    demo = make("demo", "demo")
    # the demonstrations move in the arms' band (rows 4-5 of the 8) and over the cube, never at the image's top and
    # bottom (the far strip of the table, the floor)
    assert demo[4:6].all() and demo[0].sum() == demo[-1].sum() == 0 and demo.sum() < demo.size // 2, demo


def test_the_budget_rule_pairs_seeds_on_the_worst_clutter_shift_and_says_whether_the_search_matters():
    from causal_act.study.methods import SUITE_GROUPS
    from causal_act.study.suite_report import CLUTTER, SHIFT_LABEL, budget_comparison

    def row(alias, worst, id_rate=0.9, seeds=("0", "1", "2")):  # every clutter shift at 0.95 but one
        shifts = {SHIFT_LABEL[s]: {"clutter": c, "per_seed": {seed: 0.95 for seed in seeds}}
                  for s, c in CLUTTER.items()}
        shifts["near-square"]["per_seed"] = {seed: w for seed, w in zip(seeds, worst)}
        return {"alias": alias, "shifts": shifts, "id_intervals": {"per_seed": {seed: id_rate for seed in seeds}}}

    groups = ["+".join(a) for a in SUITE_GROUPS.values()]
    assert "not measured" in budget_comparison([row("act", [0.1] * 3)])["verdict"]
    # g* clearly above both random groups, seed by seed; s48 within 0.03 of it, demo not
    rows = [row("se", [0.90, 0.85, 0.88]), row(groups[0], [0.70, 0.72, 0.69]), row(groups[1], [0.60, 0.66, 0.61]),
            row("s48", [0.89, 0.84, 0.86]), row("demo", [0.60, 0.55, 0.58])]
    b = budget_comparison(rows)
    assert all(v["beats"] for v in b["versus_random"].values())
    assert b["cheap"]["s48"]["within"] and not b["cheap"]["demo"]["within"]
    assert b["cheap"]["demo"]["worst_clutter"]["mean"] == -0.3 and b["verdict"].startswith("the search is worth it")
    # random graphs as good as g* (differences straddle 0): no search needed
    rows[1], rows[2] = row(groups[0], [0.92, 0.80, 0.90]), row(groups[1], [0.88, 0.86, 0.86])
    assert "does not matter" in budget_comparison(rows)["verdict"]
    # a seed missing a clutter shift is left out of the pairing; one seed is not enough for the rule
    one = [row(a, [0.9], seeds=("0",)) for a in ("se", *groups)]
    assert "not enough seeds" in budget_comparison(one)["verdict"]
    partial = row("se", [0.9, 0.9, 0.9])
    del partial["shifts"]["recolour"]["per_seed"]["2"]
    assert budget_comparison([partial, rows[1], rows[2]])["versus_random"][list(SUITE_GROUPS)[0]][
        "worst_clutter"]["seeds"] == [0, 1]
