"""Pictures of scenes: a top-camera PNG with the target's sampling square marked, and expert videos."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from causal_act.expert.scripted import ScriptedExpert  # noqa: E402
from causal_act.sim import TransferCubeEnv  # noqa: E402
from causal_act.sim import constants as C  # noqa: E402
from causal_act.visualize.figure import save_figure  # noqa: E402

OVERVIEW_SCENES = ("distractors", "clean", "randomized:0", "randomized:3", "randomized:6", "randomized:inf")
OVERVIEW_TITLES = {
    "distractors": "distractors (training scene)",
    "clean": "clean (OOD test scene)",
}


def _sampling_square(env: TransferCubeEnv) -> np.ndarray:
    (x0, x1), (y0, y1) = C.CUBE_X_RANGE, C.CUBE_Y_RANGE
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]], float)
    return env.project_to_pixels(corners)


def _draw(ax, env: TransferCubeEnv, image: np.ndarray, title: str) -> None:
    ax.imshow(image)
    square = _sampling_square(env)
    ax.plot(square[:, 0], square[:, 1], color="red", lw=0.8, ls="--")
    ax.set_title(title, fontsize=9)
    ax.axis("off")


def single_scene_picture(scene: str, out: Path, seed: int = 0, **env_kwargs) -> Path:
    env = TransferCubeEnv(scene, **_env_kwargs(env_kwargs))
    obs, _ = env.reset(seed=seed)
    fig, ax = plt.subplots(figsize=(6.4, 4.8 + 0.3), dpi=100)
    _draw(ax, env, obs["images"][C.TOP_CAMERA], f"{env.scene.name}  (seed {seed}; dashed: cube sampling square)")
    save_figure(fig, out)
    env.close()
    return out


def scene_overview(out: Path, seed: int = 0, scenes=OVERVIEW_SCENES, **env_kwargs) -> Path:
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.8), dpi=100)
    for i, (ax, scene) in enumerate(zip(axes.ravel(), scenes)):
        env = TransferCubeEnv(scene, **_env_kwargs(env_kwargs))
        episode_seed = seed + i if env.scene.is_randomized else seed  # show a variety of random draws
        obs, _ = env.reset(seed=episode_seed)
        title = OVERVIEW_TITLES.get(scene, f"{scene} (seed {episode_seed})")
        _draw(ax, env, obs["images"][C.TOP_CAMERA], title)
        env.close()
    fig.suptitle("Top camera at reset; dashed red: where the target cube is sampled", fontsize=10)
    save_figure(fig, out)
    return out


def suite_overview(out: Path, split: str = "final", seed: int = 0, **env_kwargs) -> Path:
    """Every shift of one split of the shift suite beside the training scene, one seed (docs/suite.md)."""
    from causal_act.sim.suite import SHIFTS, scene_name

    scenes = [("distractors", "distractors (training scene)"), ("clean", "clean [removal]")]
    scenes += [(scene_name(split, s.name), f"{s.name} [{s.family}]") for s in SHIFTS]
    cols = 5
    rows = -(-len(scenes) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.55 * rows), dpi=100)
    for ax in axes.ravel()[len(scenes):]:
        ax.axis("off")
    for ax, (scene, title) in zip(axes.ravel(), scenes):
        env = TransferCubeEnv(scene, **_env_kwargs(env_kwargs))
        obs, _ = env.reset(seed=seed)
        _draw(ax, env, obs["images"][C.TOP_CAMERA], title)
        env.close()
    fig.suptitle(f"The shift suite, {split} split (suite-{split}-<shift>), seed {seed}: clutter shifts first, then "
                 "lighting, table and camera; dashed red: where the target cube is sampled", fontsize=10)
    save_figure(fig, out)
    return out


def scene_video(scene: str, out: Path, seed: int = 0, **env_kwargs) -> dict:
    """MP4 of the scripted expert in a scene (50 fps, the control rate)."""
    env = TransferCubeEnv(scene, **_env_kwargs(env_kwargs))
    expert = ScriptedExpert()
    obs, info = env.reset(seed=seed)
    expert.reset(info["cube_pose"])
    out.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(out, fps=round(1 / C.CONTROL_DT), macro_block_size=8) as writer:
        writer.append_data(obs["images"][C.TOP_CAMERA])
        for t in range(C.EPISODE_STEPS):
            obs, _, _, _, info = env.step(expert.select_action(t, env.cube_pose))
            writer.append_data(obs["images"][C.TOP_CAMERA])
    env.close()
    return {"max_reward": info["max_reward"], "frames": C.EPISODE_STEPS + 1}


def _env_kwargs(kwargs: dict) -> dict:
    out = dict(kwargs)
    if "quality" in out:
        out["render_quality"] = out.pop("quality")
    return out


