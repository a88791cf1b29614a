"""The graph search in the simulator and evaluation under searched / full / random graphs. A tiny random
Causal-ACT at 48x64 with token graphs (a 2x2 feature grid, 4 bits), so every episode takes about a second."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from causal_act.cli.main import main
from causal_act.evaluation.episode import EpisodeWorker
from causal_act.evaluation.policy_runner import PolicyRunner
from causal_act.policies.act import ACTConfig, ACTPolicy
from causal_act.policies.causal_act import CausalACTConfig, CausalACTPolicy, expand_graph
from causal_act.policies.causal_act.graph import unpack_graph
from causal_act.policies.causal_act.graph_io import load_graph
from causal_act.policies.checkpoint import save_checkpoint
from causal_act.policies.keys import ACTION, OBS_QPOS
from causal_act.policies.loaded import load_policy
from causal_act.search.run import run_search
from causal_act.sim.pipeline import ImagePipeline
from causal_act.utils.io import read_jsonl

from conftest import SMALL

torch.set_num_threads(1)  # the machine is shared; one thread per test process

TRAIN_SEEDS = [0, 1, 2]
SEARCH = 200_000
TINY = dict(image_size=SMALL, backbone_weights=None, backbone_init="scratch", norm="group_norm", hidden_dim=32,
            n_heads=4, dim_feedforward=64, n_encoder_layers=1, n_vae_encoder_layers=1, n_decoder_layers=1,
            chunk_size=100)


def make_checkpoint(directory, policy_cls, config):
    torch.manual_seed(0)
    model = policy_cls(config)
    # Small action std around a zero mean: a random policy that stays near the start pose.
    model.set_normalization({OBS_QPOS: {"mean": torch.zeros(14), "std": torch.ones(14)},
                             ACTION: {"mean": torch.zeros(14), "std": torch.full((14,), 0.05)}})
    extra = {"dataset": {"path": "data/fake", "scene": {"name": "distractors"}, "seeds": TRAIN_SEEDS,
                         "episodes": len(TRAIN_SEEDS), "image_pipeline": ImagePipeline(SMALL).to_dict()},
             "step": 7, "train_seed": 3}
    save_checkpoint(directory, model, extra=extra)
    return directory


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("causal_run")
    make_checkpoint(run / "best", CausalACTPolicy, CausalACTConfig(**TINY, graph_granularity="token"))
    return run


@pytest.fixture(scope="module")
def searched(run_dir):
    """An uninterrupted 3-iteration search with the default outputs (RUN/search_<scene>, RUN/graph_best.npy)."""
    summary = run_search(load_policy(run_dir), iterations=3, ood_log=None, progress=False)
    out = Path(summary["files"]["trace"]).parent
    assert out == run_dir / "search_distractors" and Path(summary["best_graph"]) == run_dir / "graph_best.npy"
    return summary, out


class Killed(BaseException):
    """Stands for a kill: not an Exception, so nothing on the way catches it."""


def iteration_lines(trace):
    return [{k: line[k] for k in ("iteration", "returns", "graph", "r2_loo")}
            for line in read_jsonl(trace) if line["type"] == "iteration"]


# --------------------------------------------------------------------------------------------------------------
# Compact graphs in the runner.
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("granularity", ["token", "channel"])
def test_runner_expands_compact_graphs(granularity):
    model = CausalACTPolicy(CausalACTConfig(**TINY, graph_granularity=granularity)).eval()
    shape = model.graph_shape()
    g = (torch.arange(int(np.prod(shape))).reshape(shape) % 2).float()
    want = expand_graph(g, granularity, model.feature_shape())  # (1, D, H', W')
    # A channel graph (D,) would also broadcast along W' if taken as an expanded mask: compact comes first.
    assert torch.equal(PolicyRunner(model, graph=g.numpy()).graph, want)
    assert torch.equal(PolicyRunner(model, graph=want[0]).graph, want[0])  # an expanded mask still works
    with pytest.raises(ValueError, match=r"\(3, 3\).*compact graph shape.*feature map"):
        PolicyRunner(model, graph=np.ones((3, 3)))


# --------------------------------------------------------------------------------------------------------------
# The search.
# --------------------------------------------------------------------------------------------------------------
def test_search_end_to_end(run_dir, searched):
    summary, out = searched
    lines = read_jsonl(out / "trace.jsonl")
    assert lines[0]["type"] == "header" and lines[0]["graph_shape"] == [2, 2]
    its = lines[1:]
    assert [line["iteration"] for line in its] == [0, 1, 2]
    for line in its:
        assert {"return", "running_mean", "kept_fraction", "r2_loo"} <= set(line)
    episodes = read_jsonl(out / "episodes.jsonl")
    assert [r["seed"] for r in episodes] == [SEARCH, SEARCH + 1, SEARCH + 2]
    assert [r["return"] for r in episodes] == [line["return"] for line in its] == summary["returns"]

    g, meta = load_graph(run_dir / "graph_best.npy", expected_shape=(2, 2))
    assert meta["granularity"] == "token" and meta["feature_shape"] == [32, 2, 2]
    assert meta["search"]["iterations"] == 3 and meta["search"]["temperature"] == 10.0
    assert {"r2_loo", "kept_fraction", "best_sampled_return", "wall_seconds"} <= set(meta["diagnostics"])
    assert meta["diagnostics"]["kept_fraction"] == g.mean()
    on_disk = json.loads((out / "search_summary.json").read_text())
    assert on_disk["diagnostics"]["iterations"] == 3 and on_disk["search_episodes"]["n"] == 3
    assert on_disk["scene"]["name"] == "distractors"  # the checkpoint's training scene by default
    for png in ("graph_heatmap.png", "search_curve.png"):
        assert (out / png).stat().st_size > 5000


def test_killed_search_resumes_to_the_same_result(run_dir, searched, tmp_path, monkeypatch):
    summary, full_out = searched
    best = np.load(run_dir / "graph_best.npy")
    untouched = (run_dir / "graph_best.npy").stat().st_mtime_ns
    out = tmp_path / "killed"
    real = EpisodeWorker.episode
    calls = []

    def dies_on_third_episode(*args):
        calls.append(1)
        if len(calls) == 3:
            raise Killed  # a kill in the middle of iteration 2
        return real(*args)

    monkeypatch.setattr(EpisodeWorker, "episode", dies_on_third_episode)
    with pytest.raises(Killed):
        run_search(load_policy(run_dir), iterations=3, out_dir=out, ood_log=None, progress=False)
    monkeypatch.setattr(EpisodeWorker, "episode", real)
    assert len(iteration_lines(out / "trace.jsonl")) == 2
    with open(out / "trace.jsonl", "a") as f:
        f.write('{"type": "iteration", "iter')  # and a torn last line, as from a kill mid-write

    # Rerunning the same command continues the trace.
    assert main(["search", "--ckpt", str(run_dir), "--iterations", "3", "--out", str(out), "--workers", "1"]) == 0
    resumed = json.loads((out / "search_summary.json").read_text())
    assert resumed["diagnostics"]["iterations_resumed"] == 2 and resumed["diagnostics"]["iterations_run_now"] == 1
    assert iteration_lines(out / "trace.jsonl") == iteration_lines(full_out / "trace.jsonl")
    assert resumed["returns"] == summary["returns"]
    # --out is where everything goes, the best graph included; RUN is left alone.
    np.testing.assert_array_equal(np.load(out / "graph_best.npy"), best)
    assert resumed["best_graph"] == str(out / "graph_best.npy")
    assert (run_dir / "graph_best.npy").stat().st_mtime_ns == untouched

    # Other settings in the same folder are refused rather than mixed.
    with pytest.raises(ValueError, match="seed_start"):
        run_search(load_policy(run_dir), iterations=3, out_dir=out, seed_start=SEARCH + 50, ood_log=None,
                   progress=False)


def test_search_refusals(run_dir, tmp_path, capsys):
    assert main(["search", "--ckpt", str(run_dir), "--scene", "clean", "--out", str(tmp_path / "c")]) == 2
    assert "refusing to search in 'clean'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="training data"):
        run_search(load_policy(run_dir), iterations=2, seed_start=1, out_dir=tmp_path / "s", progress=False)
    with pytest.raises(ValueError, match="final-evaluation range"):
        run_search(load_policy(run_dir), iterations=2, seed_start=300_000, out_dir=tmp_path / "s", progress=False)
    act = make_checkpoint(tmp_path / "act", ACTPolicy, ACTConfig(**TINY))
    with pytest.raises(ValueError, match="needs a causal_act checkpoint"):
        run_search(load_policy(act), iterations=1, out_dir=tmp_path / "a", progress=False)

    # With the flag it runs, and the use of the test scene is logged (in its own run: it writes graph_best.npy).
    log = tmp_path / "ood.jsonl"
    other = make_checkpoint(tmp_path / "other", CausalACTPolicy, CausalACTConfig(**TINY, graph_granularity="token"))
    assert main(["search", "--ckpt", str(other), "--scene", "clean", "--allow-test-scene", "--iterations", "1",
                 "--out", str(tmp_path / "c"), "--ood-log", str(log), "--why", "unit test"]) == 0
    (line,) = read_jsonl(log)
    assert line["scene"] == "clean" and line["why"] == "unit test" and line["kind"] == "graph search"


def test_coarse_search_space_on_an_element_policy(tmp_path):
    run = make_checkpoint(tmp_path / "elem", CausalACTPolicy, CausalACTConfig(**TINY, graph_granularity="element"))
    summary = run_search(load_policy(run), iterations=2, granularity="token", ood_log=None, progress=False)
    assert summary["search_granularity"] == "token" and summary["graph_shape"] == [2, 2]
    assert Path(summary["files"]["trace"]).parent.name == "search_distractors_token"
    # Saved at the policy's element level, so `eval --graph FILE` takes it as is; the 2x2 search graph beside.
    g, meta = load_graph(run / "graph_best_token.npy", expected_shape=(32, 2, 2))
    compact = np.array(meta["search_graph"], dtype=np.uint8)
    np.testing.assert_array_equal(g, np.broadcast_to(compact[None], (32, 2, 2)))
    assert not (run / "graph_best.npy").exists()  # the default search's file is left alone
    token_run = make_checkpoint(tmp_path / "tok", CausalACTPolicy, CausalACTConfig(**TINY, graph_granularity="token"))
    with pytest.raises(ValueError, match="needs an 'element' policy"):
        run_search(load_policy(token_run), iterations=1, granularity="channel", ood_log=None, progress=False)
    with pytest.raises(ValueError, match="--granularity 'grid:5x5'"):
        run_search(load_policy(run), iterations=1, granularity="grid:5x5", ood_log=None, progress=False)


def test_paired_search_runs_every_graph_of_an_iteration_on_its_seeds(tmp_path):
    # An image-site token policy searched at grid:1x2 (each block a column of cells) with a paired design.
    run = make_checkpoint(tmp_path / "img", CausalACTPolicy,
                          CausalACTConfig(**TINY, graph_granularity="token", graph_site="image", graph_encoding="add"))
    summary = run_search(load_policy(run), iterations=2, graphs_per_iteration=3, keep_probability=0.5, rule="lcb:1",
                         granularity="grid:1x2", workers=2, out_dir=tmp_path / "s", ood_log=None, progress=False)
    episodes = read_jsonl(tmp_path / "s" / "episodes.jsonl")
    # In job order, although the two workers finish in either order: the graphs of an iteration share its seed.
    assert [(r["iteration"], r["graph_index"], r["seed"]) for r in episodes] == \
        [(k, j, SEARCH + k) for k in range(2) for j in range(3)]
    assert summary["search_episodes"]["n"] == 6 and summary["settings"]["rule"] == "lcb:1"
    assert summary["graph_shape"] == [1, 2] and len(summary["effects"]["se"][0]) == 2  # 6 rows - 2 seeds - 2 bits
    for name in ("graph_view.png", "search_fit.png", "graph_heatmap.png"):
        assert (tmp_path / "s" / name).stat().st_size > 0
    header = read_jsonl(tmp_path / "s" / "trace.jsonl")[0]
    assert header["graphs_per_iteration"] == 3 and header["keep_probability"] == 0.5
    g, meta = load_graph(tmp_path / "s" / "graph_best_grid1x2.npy", expected_shape=(2, 2))  # the policy's cells
    np.testing.assert_array_equal(g, np.repeat(np.array(meta["search_graph"], dtype=np.uint8), 2, axis=0))


def test_a_paired_search_with_several_seeds_a_graph_runs_each_graph_on_each_seed(tmp_path):
    # Round 16's design in small: 3 iterations x 2 graphs x 2 seeds; both graphs of an iteration run on its seeds.
    run = make_checkpoint(tmp_path / "img", CausalACTPolicy,
                          CausalACTConfig(**TINY, graph_granularity="token", graph_site="image", graph_encoding="add"))
    summary = run_search(load_policy(run), iterations=3, graphs_per_iteration=2, episodes_per_iteration=2,
                         keep_probability=0.5, rule="lcb:1", granularity="grid:1x2", workers=2,
                         out_dir=tmp_path / "s", ood_log=None, progress=False)
    episodes = read_jsonl(tmp_path / "s" / "episodes.jsonl")
    assert sorted((r["iteration"], r["graph_index"], r["seed"]) for r in episodes) == \
        sorted((k, j, SEARCH + 2 * k + e) for k in range(3) for j in range(2) for e in range(2))
    assert summary["search_episodes"]["n"] == 12 and "r2_loo_means" in summary["diagnostics"]
    assert (tmp_path / "s" / "search_fit.png").stat().st_size > 0


def test_keep_varying_adds_the_cells_where_the_cube_lies_at_some_reset(tmp_path, run_dir, capsys):
    # Round 17's rule in small: g* = the rule's graph OR the cells whose reset frames differ. In `distractors`
    # only the cube is placed anew, so those are the cells holding >= 4 of its red pixels at some search seed's
    # reset (worked out here from the red pixels, not from the frames' median).
    from causal_act.sim.env import TransferCubeEnv

    run = make_checkpoint(tmp_path / "img", CausalACTPolicy,
                          CausalACTConfig(**TINY, graph_granularity="token", graph_site="image", graph_encoding="add"))
    summary = run_search(load_policy(run), iterations=3, graphs_per_iteration=2, keep_probability=0.5, rule="lcb:1",
                         keep_varying=True, workers=2, out_dir=tmp_path / "s", ood_log=None, progress=False)
    env = TransferCubeEnv("distractors", image_size=SMALL)
    cube_cells = np.zeros((2, 2), bool)
    for k in range(3):
        env.reset(seed=SEARCH + k)
        img = env.render_camera("top").astype(int)
        red = (img[..., 0] > 120) & (img[..., 1] < 80) & (img[..., 2] < 80)  # (48, 64)
        cube_cells |= red.reshape(2, 24, 2, 32).sum(axis=(1, 3)) >= 4
    env.close()
    d = summary["diagnostics"]
    assert cube_cells.any() and sorted(map(tuple, d["varying_cells"])) == sorted(map(tuple, np.argwhere(cube_cells)))
    g, meta = load_graph(tmp_path / "s" / "graph_best.npy", expected_shape=(2, 2))
    np.testing.assert_array_equal(g, (np.array(d["rule_graph"], bool) | cube_cells).astype(np.uint8))
    assert summary["settings"]["keep_varying"] and meta["search"]["keep_varying"]
    # The CLI on the same folder resumes the finished search (no new episode) and says what the resets added.
    assert main(["search", "--ckpt", str(run), "--iterations", "3", "--graphs-per-iteration", "2",
                 "--keep-probability", "0.5", "--rule", "lcb:1", "--keep-varying", "--workers", "1",
                 "--out", str(tmp_path / "s"), "--ood-log", str(tmp_path / "ood.jsonl")]) == 0
    added = [tuple(int(v) for v in c) for c in np.argwhere(cube_cells & ~np.array(d["rule_graph"], bool))]
    assert f"lcb:1 keeps {int(np.sum(d['rule_graph']))} cells; what varies at reset adds {len(added)}: {added}" \
        in capsys.readouterr().out
    assert len(read_jsonl(tmp_path / "s" / "episodes.jsonl")) == 6
    with pytest.raises(ValueError, match="keep_varying.*image-site"):  # a feature-site policy: refused up front
        run_search(load_policy(run_dir), iterations=1, keep_varying=True, out_dir=tmp_path / "f", ood_log=None,
                   progress=False)
    assert not (tmp_path / "f" / "trace.jsonl").exists()


def test_a_patch_search_within_a_token_graph_runs_only_inside_its_cells(tmp_path, capsys):
    # The coarse-to-fine search's second step from the CLI: a patch:4x4 policy (2 x 2 patches in each of its
    # 2 x 2 cells) searched within a token graph that keeps two cells; the support is written at patch level.
    run = make_checkpoint(tmp_path / "patch", CausalACTPolicy,
                          CausalACTConfig(**TINY, graph_granularity="patch:4x4", graph_site="image",
                                          graph_encoding="add"))
    np.save(tmp_path / "cells.npy", np.array([[1, 0], [0, 1]], dtype=np.uint8))
    out = tmp_path / "s"
    assert main(["search", "--ckpt", str(run), "--iterations", "2", "--graphs-per-iteration", "2",
                 "--keep-probability", "0.5", "--rule", "lcb:1", "--workers", "1", "--out", str(out),
                 "--within", str(tmp_path / "cells.npy"), "--ood-log", str(tmp_path / "ood.jsonl")]) == 0
    support, _ = load_graph(out / "support.npy", expected_shape=(4, 4))
    np.testing.assert_array_equal(support, np.kron([[1, 0], [0, 1]], np.ones((2, 2), dtype=np.uint8)))
    trace = read_jsonl(out / "trace.jsonl")
    assert trace[0]["support"]  # a resumed search must search within the same support
    graphs = [unpack_graph(t, (4, 4)) for line in trace[1:] for t in line["graphs"]]
    assert len(graphs) == 4 and not any((g * (1 - support)).any() for g in graphs)
    best, _ = load_graph(out / "graph_best.npy", expected_shape=(4, 4))
    assert not (best * (1 - support)).any()
    for name in ("graph_view.png", "graph_heatmap.png"):
        assert (out / name).stat().st_size > 0
    np.save(tmp_path / "bad.npy", np.ones((3, 3), dtype=np.uint8))
    assert main(["search", "--ckpt", str(run), "--iterations", "1", "--out", str(tmp_path / "b"),
                 "--within", str(tmp_path / "bad.npy"), "--ood-log", str(tmp_path / "ood.jsonl")]) != 0
    assert "bad.npy: a graph of shape (3, 3) is neither this search's (4, 4) nor a token graph (2, 2)" \
        in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------------------
# eval --graph.
# --------------------------------------------------------------------------------------------------------------
def eval_argv(ckpt, out, graph):
    return ["eval", "--ckpt", str(ckpt), "--scene", "distractors", "--episodes", "1", "--videos", "0",
            "--workers", "1", "--out", str(out), "--graph", graph]


def test_eval_full_random_best(run_dir, searched, tmp_path):
    assert main(eval_argv(run_dir, tmp_path / "full", "full")) == 0
    s = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert s["graph"]["name"] == "full" and s["graph"]["kept_fraction"] == 1 and s["graph"]["granularity"] == "token"

    assert main(eval_argv(run_dir, tmp_path / "rand", "random:2")) == 0
    per = [json.loads((tmp_path / "rand" / f"random_{i}" / "summary.json").read_text()) for i in range(2)]
    assert per[0]["seeds"]["list"] == per[1]["seeds"]["list"] and per[0]["graph"]["sha256"] != per[1]["graph"]["sha256"]
    combined = json.loads((tmp_path / "rand" / "random_summary.json").read_text())
    assert combined["graphs"] == 2 and combined["episodes_per_graph"] == 1
    for key in ("touched", "lifted", "transferred"):
        rates = [p[key]["rate"] for p in per]
        assert combined[key] == {"mean": np.mean(rates), "min": min(rates), "max": max(rates), "values": rates}

    assert main(eval_argv(run_dir, tmp_path / "best", "best")) == 0
    s = json.loads((tmp_path / "best" / "summary.json").read_text())
    assert s["graph"]["name"] == "best" and s["graph"]["shape"] == [2, 2]


def test_eval_reads_the_checkpoint_once_for_every_graph(run_dir, tmp_path, monkeypatch):
    # `eval --graph random:3` with one worker: one read of the checkpoint in this process, not one to resolve the
    # graphs, one per evaluation and one per job.
    from causal_act.policies import loaded

    reads = []
    for name in ("read_checkpoint", "load_checkpoint"):  # the one read of load_policy, and a worker's
        real = getattr(loaded, name)
        monkeypatch.setattr(loaded, name, lambda path, *a, real=real, **k: reads.append(path) or real(path, *a, **k))
    assert main(eval_argv(run_dir, tmp_path / "rand", "random:3")) == 0
    assert len(reads) == 1
    assert len(list((tmp_path / "rand").glob("random_*/summary.json"))) == 3


def test_eval_graph_errors(run_dir, tmp_path, capsys):
    np.save(tmp_path / "wrong.npy", np.ones((3, 3), np.float32))
    assert main(eval_argv(run_dir, tmp_path / "w", str(tmp_path / "wrong.npy"))) == 2
    err = capsys.readouterr().err
    assert "(3, 3)" in err and "(2, 2)" in err  # the graph's shape and the policy's

    act = make_checkpoint(tmp_path / "act", ACTPolicy, ACTConfig(**TINY))
    assert main(eval_argv(act, tmp_path / "a", "full")) == 2
    assert "needs a causal_act checkpoint" in capsys.readouterr().err

    fresh = make_checkpoint(tmp_path / "fresh" / "best", CausalACTPolicy,
                            CausalACTConfig(**TINY, graph_granularity="token")).parent
    assert main(eval_argv(fresh, tmp_path / "b", "best")) == 2
    assert "causal-act search" in capsys.readouterr().err
    assert main(eval_argv(fresh, tmp_path / "b", "random:0")) == 2
    assert "N >= 1" in capsys.readouterr().err
    argv = eval_argv(fresh, tmp_path / "n", "full")[:-2]  # no --graph at all
    assert main(argv) == 2
    assert "needs --graph" in capsys.readouterr().err


def test_random_graphs_are_draws_of_the_policys_training_distribution(run_dir, tmp_path):
    from causal_act.evaluation.graphs import resolve_graphs
    from causal_act.policies.causal_act.graph import pack_graph, sample_graph

    # Bernoulli(0.5): the graphs every committed random row ran under
    plain = resolve_graphs("random:3", load_policy(run_dir))
    for i, (name, g) in enumerate(plain):
        assert name == f"random_{i}"
        np.testing.assert_array_equal(g, sample_graph((2, 2), 0.5, generator=torch.Generator().manual_seed(i)))
    anchor = np.array([[1, 0], [0, 0]], np.uint8)
    anchored = make_checkpoint(tmp_path / "anc", CausalACTPolicy, CausalACTConfig(
        **TINY, graph_granularity="token", graph_p=0.0, graph_p_max=1.0, graph_anchor=pack_graph(anchor)))
    graphs = [g for _, g in resolve_graphs("random:8", load_policy(anchored))]
    assert all(g[0, 0] == 1 for g in graphs)  # every one keeps the anchor's cell ...
    assert len({g.tobytes() for g in graphs}) > 1  # ... and draws the others
