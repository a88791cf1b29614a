"""Build the MuJoCo model of a scene from gym-aloha's ALOHA XML, programmatically (MjSpec).

The robot, table and red cube come unchanged from gym-aloha. We add, in code:
- one box body per distractor slot (positions and colors are written per episode by the environment),
- a "tool" site between each gripper's fingers (the expert's end-effector point; sites have no physics),
- render quality: shadows and multisampling off by default, which is ~10x faster on a CPU renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from causal_act.sim.assets import transfer_cube_xml
from causal_act.sim.constants import CAMERA_SIZE, CUBE_HALF_SIZE
from causal_act.sim.scene import Distractor, Scene

RENDER_QUALITIES = ("fast", "full")
HIDDEN_Z = -0.5  # unused distractor slots wait under the table
# The point midway between the finger pads, in the gripper_link frame (x points along the fingers).
TOOL_OFFSET = (0.12, 0.0, 0.0)
TOOL_SITES = {"left": "left_tool", "right": "right_tool"}


@dataclass(frozen=True)
class CompiledScene:
    model: mujoco.MjModel
    distractor_geoms: tuple[int, ...]  # geom id per slot
    distractor_bodies: tuple[int, ...]


def build_model(scene: Scene | None = None, quality: str = "fast", offscreen_size=CAMERA_SIZE) -> CompiledScene:
    if quality not in RENDER_QUALITIES:
        raise ValueError(f"render quality must be one of {RENDER_QUALITIES}, got '{quality}'")
    spec = mujoco.MjSpec.from_file(str(transfer_cube_xml()))
    if quality == "fast":
        spec.visual.quality.shadowsize = 0
        spec.visual.quality.offsamples = 0
    spec.visual.global_.offheight = max(int(offscreen_size[0]), CAMERA_SIZE[0])
    spec.visual.global_.offwidth = max(int(offscreen_size[1]), CAMERA_SIZE[1])

    for arm, site in TOOL_SITES.items():
        gripper = spec.body(f"vx300s_{arm}/gripper_link")
        gripper.add_site(name=site, pos=list(TOOL_OFFSET), size=[0.005, 0, 0], rgba=[0, 0, 0, 0])

    slots = scene.num_slots if scene is not None else 0
    collide = 1 if (scene is not None and scene.physical) else 0
    fixed = scene.distractors if (scene is not None and not scene.is_randomized) else ()
    for i in range(slots):
        d = fixed[i] if i < len(fixed) else Distractor(pos=(0.0, 0.0))
        body = spec.worldbody.add_body(name=f"distractor_{i}", pos=[d.pos[0], d.pos[1], HIDDEN_Z])
        body.add_geom(
            name=f"distractor_{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[d.half_size] * 3 if i < len(fixed) else [CUBE_HALF_SIZE] * 3,
            rgba=list(d.rgba),
            contype=collide,
            conaffinity=collide,
            condim=3,
        )
    model = spec.compile()
    geoms = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"distractor_{i}") for i in range(slots))
    bodies = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"distractor_{i}") for i in range(slots))
    return CompiledScene(model, geoms, bodies)


def place_distractors(compiled: CompiledScene, distractors: tuple[Distractor, ...], physical: bool) -> None:
    """Write one episode's distractors into the model's slots; unused slots are hidden and inert.

    Slot geometry is changed in the model (not in data), so call mj_forward afterwards.
    """
    model = compiled.model
    if len(distractors) > len(compiled.distractor_geoms):
        raise ValueError(f"{len(distractors)} distractors but the model has {len(compiled.distractor_geoms)} slots")
    for i, (geom, body) in enumerate(zip(compiled.distractor_geoms, compiled.distractor_bodies)):
        if i < len(distractors):
            d = distractors[i]
            model.body_pos[body] = (d.pos[0], d.pos[1], d.half_size)
            model.geom_size[geom] = d.half_size
            model.geom_rbound[geom] = d.half_size * np.sqrt(3.0)
            model.geom_rgba[geom] = d.rgba
            model.geom_contype[geom] = model.geom_conaffinity[geom] = int(physical)
        else:
            model.body_pos[body] = (0.0, 0.0, HIDDEN_Z)
            model.geom_rgba[geom] = (0.0, 0.0, 0.0, 0.0)
            model.geom_contype[geom] = model.geom_conaffinity[geom] = 0
