"""How much does a policy's action chunk change when the distractors disappear?

For recorded states of a demonstration dataset (every `every`-th step of each episode), the exact same
simulator state is rendered twice through the checkpoint's image pipeline: in the dataset's scene (with its
distractors) and in the `clean` scene (without them). The policy predicts a chunk for both images (same qpos,
z = 0), and the mean |delta action| over the chunk measures how much the distractors steer it, with no
closed-loop rollout involved. A policy that ignores the distractors scores 0.

Reported in raw units (joints in radians, grippers in 0..1) and in the policy's normalized units (|delta| /
action std), as mean / median / p90 over states, plus a curve over the episode's timesteps.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from causal_act.data.hdf5 import DatasetError, episode_files, read_attrs, read_episode
from causal_act.evaluation.episode import make_env
from causal_act.evaluation.runner import note
from causal_act.policies.causal_act.graph_io import as_graph_array
from causal_act.policies.keys import ACTION, OBS_IMAGE, OBS_QPOS
from causal_act.policies.loaded import LoadedPolicy
from causal_act.utils.io import write_json_atomic
from causal_act.utils.provenance import git_commit, machine_info, package_versions

SUMMARY_FILE = "sensitivity.json"
PLOT_FILE = "sensitivity.png"
GRIPPER_DIMS = (6, 13)  # per arm: 6 joints, then the gripper
JOINT_DIMS = tuple(i for i in range(14) if i not in GRIPPER_DIMS)


def scene_from_record(d: dict):
    """The Scene a dataset was recorded in, from the scene dict stored in its attributes."""
    from causal_act.sim.scene import load_scene, scene_from_dict  # MuJoCo: imported only when needed

    if d.get("randomize_k") is not None:
        return load_scene(f"randomized:{d['randomize_k']}", physical=d.get("physical", False))
    fixed = {k: d[k] for k in ("name", "description", "physical", "distractors") if k in d}
    return scene_from_dict(fixed, source=f"dataset scene {d.get('name')!r}")


def stats(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "max": float(v.max())}


def sensitivity(policy: LoadedPolicy, data_dir, out_dir, episodes: int | None = None, every: int = 20, graph=None,
                graph_name: str | None = None, progress: bool = True) -> dict:
    """Measure the change of the predicted chunk between the dataset's scene and the clean scene.

    Args:
        policy: the `LoadedPolicy` (`causal_act.policies.loaded.load_policy`).
        data_dir: a recorded dataset (needs /sim/qpos and /sim/qvel, which causal-act recordings have).
        out_dir: where sensitivity.json and sensitivity.png go.
        episodes: use the first this-many episodes (None = all).
        every: use the states t = 0, every, 2 * every, ... of each episode.
        graph: optional feature mask for the policy (as in `evaluate`).
    Returns the summary dict (also in out_dir/sensitivity.json).
    """
    from causal_act.sim import constants as C  # MuJoCo: imported only when needed

    start = time.perf_counter()
    if every < 1:
        raise ValueError(f"every must be >= 1; got {every}")
    ckpt_dir, model, config = policy.ckpt_dir, policy.model, policy.config
    if config.input_mode != "image":
        raise ValueError(f"the policy's input_mode is {config.input_mode!r}: it reads no image, so the scene "
                         "cannot change its actions")
    files = episode_files(data_dir)
    if not files:
        raise DatasetError(f"no episode_*.hdf5 files in {data_dir}")
    files = files[:episodes] if episodes else files
    first = read_attrs(files[0])
    if "scene" not in first:
        raise DatasetError(f"{files[0]}: no 'scene' attribute; not a causal-act recording")
    scene = scene_from_record(first["scene"])
    if not scene.is_randomized and not scene.distractors:
        raise ValueError(f"the dataset's scene {scene.name!r} has no distractors: it is already the clean scene, "
                         "so there is nothing to compare; use a dataset recorded with distractors")

    # The images the policy was trained on; the dataset's own pipeline if the checkpoint does not say.
    pipeline = policy.image_pipeline(fallback=first.get("image_pipeline"))
    graph = as_graph_array(graph)
    mask = None if graph is None else model.graph_mask(graph)
    action_std = np.asarray(model.get_normalization()[ACTION]["std"])  # (14,) the policy's action units

    env_scene, env_clean = make_env(scene, pipeline), make_env("clean", pipeline)
    rows = []
    try:
        for index, path in enumerate(tqdm(files, desc="sensitivity", unit="ep", disable=not progress)):
            ep = read_episode(path, load_images=False)
            if ep.sim_qpos is None or ep.sim_qvel is None:
                raise DatasetError(f"{path}: no /sim/qpos and /sim/qvel, so its states cannot be re-rendered")
            if ep.sim_qpos.shape[1] != env_scene.model.nq:
                raise DatasetError(f"{path}: /sim/qpos has {ep.sim_qpos.shape[1]} entries, "
                                   f"the model {env_scene.model.nq}")
            seed = int(ep.attrs["seed"])
            env_scene.reset(seed=seed)  # places this episode's distractors (randomized scenes draw them per seed)
            env_clean.reset(seed=seed)
            for t in range(0, ep.num_steps, every):
                images = []
                for env in (env_scene, env_clean):
                    env.set_sim_state(ep.sim_qpos[t], ep.sim_qvel[t])
                    images.append(env.render_camera(C.TOP_CAMERA))
                batch = {
                    OBS_QPOS: torch.as_tensor(np.stack([ep.qpos[t]] * 2), dtype=torch.float32),  # (2, 14)
                    OBS_IMAGE: torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous(),  # (2, 3, H, W)
                }
                with torch.inference_mode():
                    chunks = model.predict_chunk(batch, feature_mask=mask).float().cpu().numpy()  # (2, S, 14)
                delta = np.abs(chunks[0] - chunks[1])  # (S, 14)
                rows.append({
                    "episode": index, "seed": seed, "t": t,
                    "raw": float(delta.mean()),
                    "joints_rad": float(delta[:, JOINT_DIMS].mean()),
                    "gripper": float(delta[:, GRIPPER_DIMS].mean()),
                    "normalized": float((delta / action_std).mean()),
                    "first_action_raw": float(delta[0].mean()),
                    "pixel_delta": float(np.abs(images[0].astype(np.int16) - images[1]).mean()),
                })
    finally:
        env_scene.close()
        env_clean.close()

    steps = sorted({r["t"] for r in rows})
    curve = {
        "t": steps,
        "raw_mean": [float(np.mean([r["raw"] for r in rows if r["t"] == t])) for t in steps],
        "normalized_mean": [float(np.mean([r["normalized"] for r in rows if r["t"] == t])) for t in steps],
    }
    summary = {
        "ckpt": str(ckpt_dir),
        "data": str(data_dir),
        "scene": scene.to_dict(),
        "compared_with": "clean",
        "image_pipeline": pipeline.to_dict(),
        "graph": None if graph is None else {"name": graph_name or "array", "shape": list(graph.shape),
                                             "kept_fraction": round(float(graph.mean()), 6)},
        "episodes": len(files),
        "every": every,
        "states": len(rows),
        "chunk_size": config.chunk_size,
        "units": {"raw": "mean |delta action| over the chunk and the 14 dims (joints rad, grippers 0..1)",
                  "normalized": "mean |delta action| / action std (the policy's training units)"},
        "raw": stats([r["raw"] for r in rows]),
        "joints_rad": stats([r["joints_rad"] for r in rows]),
        "gripper": stats([r["gripper"] for r in rows]),
        "normalized": stats([r["normalized"] for r in rows]),
        "first_action_raw": stats([r["first_action_raw"] for r in rows]),
        "pixel_delta": stats([r["pixel_delta"] for r in rows]),
        "curve": curve,
        "per_state": rows,
        "seconds": round(time.perf_counter() - start, 2),
        "commit": git_commit(),
        "machine": machine_info(),
        "versions": package_versions(),
    }
    if summary["pixel_delta"]["max"] == 0:
        note("warning: the two renders never differed; are the distractors in view?")
    out_dir = Path(out_dir)
    write_json_atomic(out_dir / SUMMARY_FILE, summary)
    plot_sensitivity(summary, out_dir / PLOT_FILE)
    return summary


def plot_sensitivity(summary: dict, out: Path) -> Path:
    """Histograms of the per-state change (raw and normalized) and its mean over the episode's timesteps."""
    import matplotlib  # only for the plot: slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["per_state"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), dpi=100)
    for ax, key, label in ((axes[0], "raw", "mean |delta action| (raw: rad / gripper)"),
                           (axes[1], "normalized", "mean |delta action| / action std")):
        values = [r[key] for r in rows]
        ax.hist(values, bins=min(30, max(5, len(values) // 3)), color="tab:blue", alpha=0.8)
        ax.axvline(summary[key]["median"], color="k", ls="--", lw=1, label=f"median {summary[key]['median']:.3g}")
        ax.set_xlabel(label)
        ax.set_ylabel("states")
        ax.legend(fontsize=8)
    curve = summary["curve"]
    axes[2].plot(curve["t"], curve["normalized_mean"], marker="o", ms=3)
    axes[2].set_xlabel("episode step t")
    axes[2].set_ylabel("mean |delta| / std")
    fig.suptitle(f"{summary['scene']['name']} vs clean: change of the predicted chunk "
                 f"({summary['states']} states, {summary['episodes']} episodes)", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
