"""The graph search of a Causal-ACT checkpoint in the simulator (Algorithm 1, second loop).

    summary = run_search(load_policy("runs/causal_cpu"), iterations=50)   # the training scene, seeds 200000...

`TargetedInterventionSearch` proposes the graphs and keeps the trace; this module supplies its rewards: the
return (sum of the staged per-step rewards over the 400 steps) of an episode of the policy under the proposed
graph, z = 0, on search seed `seed_start + episode index`. Episode e of every search is the same episode
(same cube pose), so two searches of the same settings see the same episodes.

The algorithm is sequential: each proposal depends on the fit of all earlier returns, so iterations are not
parallelised. With `episodes_per_iteration > 1` the episodes of one iteration run in parallel in spawned
worker processes (one checkpoint load each, for the whole search).

Output, in out_dir (default RUN/search_<scene>): trace.jsonl (one line per iteration; a rerun of the same
command resumes from it), episodes.jsonl (one line per episode run: seed, return, max reward, ...),
search_config.json (what a resumed search must match), search_summary.json, graph_heatmap.png and
search_curve.png. The answer g* = 1[w > 0] goes to RUN/graph_best.npy (+ .json sidecar), where
`causal-act eval --graph best` finds it; with an explicit out_dir (``--out``) everything, the graph included,
goes there and RUN is left alone (``eval --graph OUT/graph_best.npy`` then).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from contextlib import ExitStack, closing
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from causal_act.data.static_objects import varying_cells
from causal_act.evaluation.episode import make_env
from causal_act.evaluation.ledger import DEFAULT_OOD_LOG, held_out_scene, log_ood, resumed_records
from causal_act.evaluation.runner import RolloutRunner, note
from causal_act.evaluation.shipped import is_shipped_model, outputs_folder
from causal_act.policies.causal_act.graph import (
    expand_graph,
    graph_shape,
    graph_to_cells,
    parse_granularity,
    refine_graph,
)
from causal_act.policies.causal_act.graph_io import BEST_GRAPH_FILE, load_graph, save_graph
from causal_act.policies.loaded import LoadedPolicy
from causal_act.search.intervention import TargetedInterventionSearch
from causal_act.seeds import SEED_RANGES, purpose_of
from causal_act.utils.io import append_jsonl, read_jsonl, settings_key, write_json_atomic
from causal_act.utils.provenance import provenance

TRACE_FILE = "trace.jsonl"
EPISODES_FILE = "episodes.jsonl"
CONFIG_FILE = "search_config.json"
SUMMARY_FILE = "search_summary.json"
HEATMAP_FILE = "graph_heatmap.png"
CURVE_FILE = "search_curve.png"
FIT_FILE = "search_fit.png"
VIEW_FILE = "graph_view.png"  # image-site policies: the camera frame as the policy sees it under g*
SUPPORT_FILE = "support.npy"  # a search within a support: the support, at the policy's granularity


def training_scene(extra: dict):
    """The Scene the checkpoint's demonstrations were recorded in (from extra['dataset']['scene'])."""
    from causal_act.sim.scene import BUILTIN_SCENES, load_scene, scene_from_dict  # MuJoCo: only when needed

    recorded = (extra.get("dataset") or {}).get("scene")
    if isinstance(recorded, str):
        recorded = {"name": recorded}
    if not isinstance(recorded, dict) or "name" not in recorded:
        raise ValueError("the checkpoint does not record its training scene (extra['dataset']['scene']); "
                         "give the scene explicitly (--scene)")
    name = recorded["name"]
    physical = recorded.get("physical")
    if name in BUILTIN_SCENES or name.startswith("randomized:"):
        return load_scene(name, physical=physical)
    # A custom scene file: rebuild it from its stored description (randomize_k is derived, not a file key).
    return scene_from_dict({k: v for k, v in recorded.items() if k != "randomize_k"}, source="checkpoint metadata")


def check_search_seeds(seeds: list[int], extra: dict) -> None:
    """Search episodes must not reuse the checkpoint's demonstration seeds or the final-evaluation range."""
    train_seeds = (extra.get("dataset") or {}).get("seeds")
    if train_seeds is None:
        note("warning: the checkpoint does not list its training seeds; search/train seed overlap not checked")
    else:
        overlap = sorted(set(seeds) & {int(s) for s in train_seeds})
        if overlap:
            raise ValueError(
                f"{len(overlap)} search seed(s) were used by the checkpoint's training data (e.g. {overlap[:5]}); "
                f"use the search range {SEED_RANGES['search'][0]}..{SEED_RANGES['search'][1] - 1}"
            )
    in_eval = [s for s in seeds if purpose_of(s) == "eval"]
    if in_eval:
        lo, hi = SEED_RANGES["eval"]
        raise ValueError(f"{len(in_eval)} search seed(s) lie in the final-evaluation range {lo}..{hi - 1} "
                         f"(e.g. {in_eval[:5]}); a graph chosen on them would bias the final results")
    outside = sorted({purpose_of(s) for s in seeds} - {"search"})
    if outside:
        lo, hi = SEED_RANGES["search"]
        note(f"warning: some search seeds lie outside the search range {lo}..{hi - 1} (purposes: {outside})")


def run_search(
    policy: LoadedPolicy,
    scene=None,
    iterations: int = 50,
    episodes_per_iteration: int = 1,
    temperature: float = 10.0,
    alpha: float = 1.0,
    seed_start: int = SEED_RANGES["search"][0],
    search_seed: int = 0,
    workers: int = 1,
    out_dir: str | Path | None = None,
    query_every: int | None = None,
    temporal_ensemble: bool = False,
    allow_test_scene: bool = False,
    ood_log: str | Path | None = DEFAULT_OOD_LOG,
    why: str = "unspecified",
    granularity: str | None = None,
    graphs_per_iteration: int = 1,
    keep_probability: float | None = None,
    rule: str = "positive",
    within: "str | Path | None" = None,
    keep_varying: bool = False,
    progress: bool = True,
) -> dict:
    """Run (or resume) the search; returns the summary (also written to out_dir/search_summary.json).

    Args:
        policy: a Causal-ACT `LoadedPolicy` (`causal_act.policies.loaded.load_policy`).
        scene: where the episodes run; default the checkpoint's training scene (the authors searched there).
            The clean (OOD test) scene is refused unless allow_test_scene, and then logged to ood_log with why.
        iterations: sampled graphs (the search resumes from and extends an existing trace).
        episodes_per_iteration: episodes per graph, each one (g, return) pair of the fit.
        temperature, alpha, search_seed: see `TargetedInterventionSearch`.
        seed_start: the seed of episode 0; episode e runs on seed_start + e.
        workers: processes for the episodes of one iteration (used when it has more than one).
        graphs_per_iteration, keep_probability, rule: the paired design, the fixed proposal probability and the
            rule from fit to g* (see `TargetedInterventionSearch`); the defaults are the authors' search.
        query_every / temporal_ensemble: the inference mode (see PolicyRunner); use the final evaluation's.
        granularity: the search space, if not the policy's own granularity. Only for an `element` policy, whose
            input any coarser graph expands to (token, channel, grid:RxC): a few bits are identifiable from 50
            episodes where D*H'*W' bits are not. The best graph is then saved expanded to element level, as
            `graph_best_<granularity>.npy`, beside the default search's `graph_best.npy`.
        within: a graph file (.npy) whose kept bits every proposal is restricted to (the second step of a
            coarse-to-fine search, see `TargetedInterventionSearch`): a graph of the search's shape, or a token
            graph (H', W') (e.g. a token search's g*) for a "patch:RxC" policy, refined to its patches. Written
            to out_dir/support.npy at the policy's granularity (a training can anchor at it).
        keep_varying: g* also keeps every cell in which the camera's frames at the search seeds' resets differ
            from their per-pixel median (`data.static_objects.varying_cells`: where each episode's reset places
            something anew, the target among it), whatever the rule says of it: a cell that holds the target on a
            few seeds matters on those only, so its average effect is small (issue 27, round 17). Only for an
            image-site policy's token or grid graph, whose cells split the image evenly.
        out_dir: where everything goes, the best graph included; default RUN/search_<scene>, with the best graph
            in RUN (where `eval --graph best` looks); for a shipped model (models/NAME, read-only) everything in
            outputs/models/NAME/search_<scene>.
    """
    from causal_act.sim import constants as C  # MuJoCo: imported only when needed

    wall_start = time.perf_counter()
    ckpt_dir, model, config, extra = policy.ckpt_dir, policy.model, policy.config, policy.extra
    # 1. What is searched: a Causal-ACT policy, in a scene that is no test scene, over a search space, on seeds
    #    that are neither training nor final-evaluation seeds, through the checkpoint's image pipeline.
    if not model.takes_graph:
        raise ValueError(f"the graph search needs a causal_act checkpoint; {ckpt_dir} holds a "
                         f"{model.policy_type!r} policy, which takes no graph")
    if not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be an int >= 1; got {iterations!r}")
    scene = _search_scene(extra, scene, allow_test_scene)
    space = SearchSpace.of(policy, granularity, within, keep_varying)
    search = TargetedInterventionSearch(space.shape, temperature=temperature, alpha=alpha,
                                        episodes_per_iteration=episodes_per_iteration, seed=search_seed,
                                        graphs_per_iteration=graphs_per_iteration,
                                        keep_probability=keep_probability, rule=rule, support=space.support)
    seeds = [seed_start + e for e in range(iterations * episodes_per_iteration)]
    check_search_seeds(seeds, extra)
    pipeline = policy.image_pipeline()
    if keep_varying and any(n % k for n, k in zip(pipeline.image_size, space.shape)):
        raise ValueError(f"keep_varying (--keep-varying): a {space.shape[0]} x {space.shape[1]} graph does not split "
                         f"the {pipeline.image_size[0]} x {pipeline.image_size[1]} camera image into equal cells")
    # The iterations' episodes: no out_dir (the search keeps its own ledger), the workers kept for the whole search.
    rollouts = RolloutRunner(scene, pipeline, min(workers, graphs_per_iteration * episodes_per_iteration),
                             query_every=query_every, temporal_ensemble=temporal_ensemble, progress=False)
    query = rollouts.query(policy)  # validates the mode
    runner_kwargs = {"query_every": query["query_every"], "temporal_ensemble": query["mode"] == "temporal_ensemble"}

    # 2. Where it goes, and what a resumed search must share; the look at a test scene logged up front.
    out_dir, graph_dir = _search_folders(policy, scene, space, out_dir)
    settings = {"ckpt_sha256": policy.weights_sha, "scene": scene.to_dict(), "seed_start": seed_start,
                "graph_granularity": config.graph_granularity, "search_granularity": space.granularity,
                "feature_shape": list(model.feature_shape()), "query": runner_kwargs,
                "image_pipeline": pipeline.to_dict(), "search": search.settings()}
    if keep_varying:  # changes g* (not the trace): a finished search rerun without it would rewrite g* otherwise
        settings["keep_varying"] = True  # (absent when off, so that the searches written before it still resume)
    _check_or_write_settings(out_dir / CONFIG_FILE, settings)
    if space.support is not None:
        save_graph(out_dir / SUPPORT_FILE, space.to_policy_graph(space.support), meta={
            "granularity": config.graph_granularity, "source": str(within),
            "kept_fraction": float(space.support.mean())})
    if (held := held_out_scene(scene)) is not None and why == "unspecified":
        note(f"note: searching in {held!r}, a test scene, without a reason; say why (--why)")
    log_ood(ood_log, scene, {  # a killed search has looked at the test scene too
        "time": datetime.now(timezone.utc).isoformat(timespec="seconds"), "kind": "graph search",
        "ckpt": str(ckpt_dir), "ckpt_sha256": policy.weights_sha, "scene": scene.name,
        "seeds": {"first": seeds[0], "last": seeds[-1], "count": len(seeds)}, "why": why, "out_dir": str(out_dir),
    })
    key = settings_key(settings)

    # 3. The iterations, their episodes through the runner (resumed from the trace), and the frames at reset.
    diagnostics, resumed, reset_frames = _run_iterations(
        search, rollouts, policy, space, out_dir, key, iterations, seed_start, seeds if keep_varying else seeds[:1],
        progress)
    wall = time.perf_counter() - wall_start

    # 4. g* = the rule's graph (with keep_varying, and what varies at reset), saved where `eval --graph best` looks.
    best = _best_graph(search, reset_frames if keep_varying else None, diagnostics)
    n_done = search.iteration * episodes_per_iteration  # seeds used (a paired design reuses each per graph)
    search_settings = {"iterations": search.iteration, "episodes_per_iteration": episodes_per_iteration,
                       "graphs_per_iteration": graphs_per_iteration, "keep_probability": keep_probability,
                       "rule": rule, "within": None if within is None else str(within),
                       "keep_varying": keep_varying,
                       "temperature": temperature, "alpha": alpha, "search_seed": search_seed,
                       "seed_start": seed_start, "seed_last": seed_start + n_done - 1,
                       "scene": scene.name, "query": runner_kwargs}
    diag = {"r2_loo": diagnostics["r2_loo"], "r2_loo_means": diagnostics["r2_loo_means"],
            "kept_fraction": diagnostics["best_graph_kept_fraction"],
            "best_sampled_return": diagnostics["best_sampled_return"],
            "best_sampled_iteration": diagnostics["best_sampled_iteration"],
            "mean_return": diagnostics["mean_return"], "wall_seconds": round(wall, 2),
            "iterations_run_now": search.iteration - resumed}
    trace, episodes_path = out_dir / TRACE_FILE, out_dir / EPISODES_FILE
    best_file = BEST_GRAPH_FILE if not space.tag else f"graph_best{space.tag}.npy"
    effects = search.effects() if best.size <= 4096 else None
    best_path = save_graph(graph_dir / best_file, space.to_policy_graph(best), meta={
        "granularity": config.graph_granularity, "search_granularity": space.granularity,
        "search_graph": best.astype(np.uint8).tolist() if best.size <= 4096 else None,
        "feature_shape": list(model.feature_shape()),
        "checkpoint": str(ckpt_dir), "ckpt_sha256": policy.weights_sha, "source": str(trace),
        "search": search_settings, "diagnostics": diag, "effects": effects,
    })

    # 5. The pictures and the summary.
    image_site = getattr(config, "graph_site", "features") == "image"
    _draw_search(out_dir, reset_frames[0], search, best, space.granularity, model.feature_shape(),
                 None if image_site else config.backbone_stride, scene.name, episodes_per_iteration, image_site,
                 keep_varying)
    episodes = _search_episodes(episodes_path, key, n_done, graphs_per_iteration)
    summary = {
        "ckpt": str(ckpt_dir),
        "ckpt_sha256": policy.weights_sha,
        "policy_type": model.policy_type,
        "graph_granularity": config.graph_granularity,
        "search_granularity": space.granularity,
        "graph_shape": list(best.shape),
        "feature_shape": list(model.feature_shape()),
        "scene": scene.to_dict(),
        "settings": search_settings,
        "diagnostics": {**diagnostics, "wall_seconds": round(wall, 2), "iterations_resumed": resumed,
                        "iterations_run_now": search.iteration - resumed,
                        "seconds_per_new_iteration": round(wall / (search.iteration - resumed), 3)
                        if search.iteration > resumed else None},
        "returns": search.iteration_returns(),
        "effects": effects,
        "search_episodes": {k: int(sum(r[k] for r in episodes)) for k in ("touched", "lifted", "transferred")}
        | {"n": len(episodes)},
        "episode_steps": C.EPISODE_STEPS,
        "best_graph": str(best_path),
        "files": {"trace": str(trace), "episodes": str(episodes_path), "heatmap": str(out_dir / HEATMAP_FILE),
                  "curve": str(out_dir / CURVE_FILE), "fit": str(out_dir / FIT_FILE)}
        | ({"view": str(out_dir / VIEW_FILE)} if image_site else {}),
        "settings_key": key,
        **provenance(),
    }
    write_json_atomic(out_dir / SUMMARY_FILE, summary)
    return summary


def _best_graph(search: TargetedInterventionSearch, reset_frames: list[np.ndarray] | None, diagnostics: dict
                ) -> np.ndarray:
    """g*: the search's rule applied to its fit, and, given the frames at the search seeds' resets
    (keep_varying), every cell that differs between them; `diagnostics` then records what each added."""
    best = search.best_graph()
    varying = None
    if reset_frames is not None:  # (R, C) bool: the cells that differ between the resets
        varying = varying_cells(np.stack(reset_frames), tuple(best.shape))
        best = (best.astype(bool) | varying).astype(np.uint8)
    if not np.any(search.w):
        note("warning: every search return was the same, so w = 0 and the rule keeps nothing"
             + (" (g* is only what varies at reset)" if varying is not None else "")
             + "; the search had no signal (does the policy ever touch the cube?)")
    if varying is not None:  # what the rule alone kept, and what the resets added
        diagnostics["best_graph_kept_fraction"] = float(best.mean())
        diagnostics["varying_cells"] = np.argwhere(varying).tolist()
        diagnostics["rule_graph"] = search.best_graph().astype(np.uint8).tolist()
    return best


def _search_scene(extra: dict, scene, allow_test_scene: bool):
    """The Scene searched: `scene` (a name, file or Scene), by default the checkpoint's training scene; a test
    scene (by content: a copy of clean is clean) is refused unless allowed."""
    from causal_act.sim.scene import load_scene

    scene = training_scene(extra) if scene is None else load_scene(scene)
    if (held := held_out_scene(scene)) is not None and not allow_test_scene:
        raise ValueError(f"refusing to search in {held!r}, a test scene: a graph "
                         "chosen there is selected on the test set. Search in the training scene (the default), "
                         "or pass allow_test_scene / --allow-test-scene (logged to the OOD log)")
    return scene


@dataclass(frozen=True)
class SearchSpace:
    """The graphs a search proposes: their granularity and shape, how one becomes the policy's compact graph, the
    support every proposal is restricted to (--within), and the tag of a space other than the policy's own."""

    granularity: str
    shape: tuple[int, ...]
    to_policy_graph: Callable[[np.ndarray], np.ndarray]
    support: np.ndarray | None
    tag: str  # "" for the policy's own granularity, else "_<granularity>" (its folder's and best graph's names)

    @classmethod
    def of(cls, policy: LoadedPolicy, granularity: str | None, within, keep_varying: bool) -> "SearchSpace":
        config, feature_shape = policy.config, policy.model.feature_shape()
        search_granularity, to_policy_graph = _search_space(config, granularity)
        shape = graph_shape(search_granularity, feature_shape)
        if keep_varying and (getattr(config, "graph_site", "features") != "image" or len(shape) != 2
                             or parse_granularity(search_granularity)[0] not in ("token", "grid")):
            raise ValueError(f"keep_varying (--keep-varying) needs an image-site policy searched at token or grid "
                             f"granularity, whose cells split the camera image evenly; {policy.ckpt_dir} has "
                             f"graph_site={getattr(config, 'graph_site', 'features')!r}, search granularity "
                             f"{search_granularity!r}")
        support = None if within is None else _support(within, search_granularity, shape, feature_shape)
        tag = "" if search_granularity == config.graph_granularity else "_" + _granularity_tag(search_granularity)
        return cls(search_granularity, shape, to_policy_graph, support, tag)


def _search_folders(policy: LoadedPolicy, scene, space: SearchSpace, out_dir) -> tuple[Path, Path]:
    """(out_dir, the folder of g*): by default RUN/search_<scene>[_<space>] with g* in RUN; a shipped model's
    (read-only) everything in outputs/models/NAME/search_...; an explicit out_dir holds everything, g* too."""
    folder = f"search_{scene.tag()}{space.tag}"
    if out_dir is None and is_shipped_model(policy.ckpt_dir):  # read-only: everything, its graph too, outside models/
        out_dir = outputs_folder(policy.ckpt_dir) / folder
    graph_dir = policy.run_dir if out_dir is None else Path(out_dir)
    out_dir = Path(out_dir) if out_dir is not None else policy.run_dir / folder
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir, graph_dir


def _run_iterations(search: TargetedInterventionSearch, rollouts: RolloutRunner, policy: LoadedPolicy,
                    space: SearchSpace, out_dir: Path, key: str, iterations: int, seed_start: int,
                    frame_seeds: list[int], progress: bool) -> tuple[dict, int, list[np.ndarray]]:
    """Run (or resume from out_dir/trace.jsonl) the search's iterations, each episode a line of
    out_dir/episodes.jsonl; then the camera's frames at the reset of `frame_seeds` (those the search used).
    (the search's diagnostics, the iterations resumed, the frames)."""
    from causal_act.sim import constants as C  # MuJoCo: imported only when needed

    episodes_per_iteration, graphs_per_iteration = search.episodes_per_iteration, search.graphs_per_iteration
    episodes_path = out_dir / EPISODES_FILE
    bar = tqdm(total=iterations, desc=f"search {rollouts.scene.name}", unit="it", disable=not progress)
    first_iteration = None

    def reward_fn(pairs: list[tuple[np.ndarray, int]]) -> list[float]:
        # Every (graph, episode) pair of one iteration at once, in parallel with a pool. In a paired design
        # the iteration's graphs share its episodes, so row i of the ledger is graph i // E, episode i % E.
        nonlocal first_iteration
        k = pairs[0][1] // episodes_per_iteration
        if first_iteration is None:
            first_iteration = k
        bar.update(k - bar.n)  # iterations recorded so far, resumed ones included
        records = rollouts.run(policy, [seed_start + e for _, e in pairs],
                               [space.to_policy_graph(g) for g, _ in pairs])
        for i, ((g, e), rec) in enumerate(zip(pairs, records)):
            rec.update(iteration=k, episode=e, kept_fraction=round(float(g.mean()), 6), settings_key=key)
            if graphs_per_iteration > 1:
                rec["graph_index"] = i // episodes_per_iteration
            append_jsonl(episodes_path, rec)
        returns = [r["return"] for r in records]
        done = search.iteration_returns() + [float(np.mean(returns))]
        bar.set_postfix(ret=f"{done[-1]:.0f}", mean=f"{np.mean(done):.1f}")
        return returns

    with ExitStack() as stack:
        stack.callback(bar.close)
        stack.enter_context(rollouts)
        diagnostics = search.run(reward_fn, iterations=iterations, trace_path=out_dir / TRACE_FILE, batch=True)
        bar.update(search.iteration - bar.n)
        # The picture's frame: the first search episode's scene at reset, through the checkpoint's pipeline;
        # with keep_varying, every search seed's (what the camera sees before the robot moves).
        frame_env = stack.enter_context(closing(make_env(rollouts.scene, rollouts.pipeline)))
        frames = []
        for seed in frame_seeds[: search.iteration * episodes_per_iteration]:
            frame_env.reset(seed=seed)
            frames.append(frame_env.render_camera(C.TOP_CAMERA))
    resumed = search.iteration if first_iteration is None else first_iteration
    return diagnostics, resumed, frames


RULE_TEXT = {"positive": "1[w > 0]"}  # how the pictures name a rule (others by their own name, e.g. lcb:2)


def _draw_search(out_dir: Path, frame: np.ndarray, search: TargetedInterventionSearch, best: np.ndarray,
                 granularity: str, feature_shape, stride: int | None, scene_name: str, episodes_per_iteration: int,
                 image_site: bool = False, keep_varying: bool = False) -> None:
    """out_dir/graph_heatmap.png (g* and the next proposal's P(keep), per cell, over `frame`; stride None for an
    image-site policy, whose cells split the image evenly), out_dir/search_curve.png (the return of every
    iteration), out_dir/search_fit.png (observed against predicted returns) and, for an image-site policy,
    out_dir/graph_view.png (the frame as the policy sees it under g*)."""
    from causal_act.visualize.graphs import graph_heatmap, graph_view, search_curve, search_fit  # matplotlib

    def cells(g):  # (H', W') fraction of the feature entries kept (or kept with probability p) per cell;
        # a patch graph is drawn patch by patch (its (R, C) grid splits the image evenly, as its cells do)
        if parse_granularity(granularity)[0] == "patch":
            return np.asarray(g, dtype=np.float64)
        return graph_to_cells(expand_graph(g, granularity, feature_shape)[0])

    temperature = search.temperature
    rule = RULE_TEXT.get(search.rule, search.rule) + (" + what varies at reset" if keep_varying else "")
    graph_heatmap(out_dir / HEATMAP_FILE, frame, [cells(best), cells(search.probabilities())],
                  [f"g* = {rule}: {best.mean():.0%} kept",
                   "P(keep) of the next proposal" + (f" (T = {temperature:g})" if search.keep_probability is None
                                                     else " (fixed)")],
                  stride=stride, labels=["fraction kept per cell", "mean P(keep) per cell"],
                  suptitle=f"{scene_name}, {granularity} graph {tuple(best.shape)}, {search.iteration} iterations")
    r2 = search.r2_loo
    r2_text = "n/a" if r2 is None else f"{r2:.2f}"
    paired = search.graphs_per_iteration > 1
    predicted, observed = search.fitted()
    graph_means = search.fitted_means()
    means = None if graph_means is None else (*graph_means, episodes_per_iteration)
    search_fit(out_dir / FIT_FILE, predicted, observed,
               title=f"{scene_name}: {len(observed)} episodes; LOO R^2 {r2_text}"
                     + (" (within seeds)" if paired else "")
                     + ("" if search.r2_loo_means is None else
                        f"\nits {episodes_per_iteration}-seed graph means: LOO R^2 {search.r2_loo_means:.2f}"),
               xlabel="predicted return" + (" - the seed's mean" if paired else ""),
               ylabel="observed return" + (" - the seed's mean" if paired else ""), means=means)
    if image_site:
        graph_view(out_dir / VIEW_FILE, [frame], cells(best), [scene_name],
                   suptitle=f"g* ({rule}): {best.mean():.0%} of the {granularity} graph kept")
    search_curve(out_dir / CURVE_FILE, search.iteration_returns(),
                 title=f"search in {scene_name}: {search.iteration} iterations x {episodes_per_iteration} episode(s)"
                       f"; LOO R^2 {'n/a' if r2 is None else f'{r2:.2f}'}")


def _support(within: "str | Path", granularity: str, shape: tuple[int, ...], feature_shape) -> np.ndarray:
    """The support graph of a search (`shape`) from the file `within`: of that shape, or a token graph refined."""
    g, _ = load_graph(within)
    if tuple(g.shape) == tuple(shape):
        return g
    try:
        return refine_graph(g, granularity, feature_shape)
    except ValueError as exc:
        raise ValueError(f"--within {within}: a graph of shape {tuple(g.shape)} is neither this search's "
                         f"{tuple(shape)} nor a token graph {tuple(feature_shape[1:])} to refine ({exc})") from None


def _search_space(config, granularity: str | None):
    """(search granularity, function from a search graph to the policy's compact graph)."""
    own = config.graph_granularity
    if granularity is None or granularity == own:
        return own, lambda g: g
    coarse = granularity.startswith("grid:")
    if own != "element" and not (own == "token" and coarse):
        raise ValueError(f"--granularity {granularity!r}: a search space other than the policy's own needs an "
                         f"'element' policy (any graph expands to it) or a 'token' policy searched at grid:RxC; "
                         f"this policy uses {own!r} graphs")
    feature_shape = config.feature_shape()
    try:
        graph_shape(granularity, feature_shape)
    except ValueError as exc:
        raise ValueError(f"--granularity {granularity!r}: {exc}") from None
    if own == "token":  # a block of cells -> its cells
        return granularity, lambda g: expand_graph(g, granularity, feature_shape)[0, 0]  # (H', W')
    return granularity, lambda g: expand_graph(g, granularity, feature_shape)[0]  # (D, H', W')


def _granularity_tag(granularity: str) -> str:
    return granularity.replace(":", "")


def _check_or_write_settings(path: Path, settings: dict) -> None:
    """A new search writes its settings; a resumed one must have the same (JSON-compared)."""
    plain = json.loads(json.dumps(settings))
    if path.exists():
        old = json.loads(path.read_text())
        diffs = sorted(k for k in set(old) | set(plain) if old.get(k) != plain.get(k))
        if diffs:
            raise ValueError(f"{path.parent} holds a search with other settings ({', '.join(diffs)} differ"
                             f"{_diff_values(old, plain, diffs)}); rerun with the same settings to resume it, or "
                             "choose another --out")
    else:
        write_json_atomic(path, plain)


def _diff_values(old: dict, new: dict, keys: list[str]) -> str:
    """': K: X there, Y here; ...' for the differing settings whose values are short (a flag, a rule, a seed);
    a nested setting (search) is named by its differing fields."""
    def short(value) -> str:
        return "absent" if value is None else json.dumps(value)

    parts = []
    for k in keys:
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            parts += [f"{k}.{f}: {short(a.get(f))} there, {short(b.get(f))} here" for f in sorted(set(a) | set(b))
                      if a.get(f) != b.get(f) and len(short(a.get(f))) + len(short(b.get(f))) < 80]
        elif len(short(a)) + len(short(b)) < 80:
            parts.append(f"{k}: {short(a)} there, {short(b)} here")
    return ": " + "; ".join(parts) if parts else ""


def _search_episodes(path: Path, key: str, n: int, graphs_per_iteration: int = 1) -> list[dict]:
    """The records of episodes 0..n-1 of this search, every graph's in a paired design (the last one of each,
    if a kill made a rerun repeat it)."""
    if graphs_per_iteration == 1:
        by_episode, _ = resumed_records(path, key, by="episode")
        return [by_episode[e] for e in range(n) if e in by_episode]
    latest: dict[tuple[int, int], dict] = {}
    for rec in read_jsonl(path):
        if rec.get("settings_key") == key and rec.get("episode", n) < n:
            latest[(rec["episode"], rec.get("graph_index", 0))] = rec
    return [latest[k] for k in sorted(latest)]
