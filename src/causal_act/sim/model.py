"""Build the MuJoCo model of a scene from gym-aloha's ALOHA XML, programmatically (MjSpec).

The robot, table and red cube come unchanged from gym-aloha. We add, in code:
- one body per distractor slot (shape, size, position and colour are written per episode by the environment),
- for a textured table, a thin visual-only cloth per texture over the table top (shown per episode),
- a "tool" site between each gripper's fingers (the expert's end-effector point; sites have no physics),
- render quality: shadows and multisampling off by default, which is ~10x faster on a CPU renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from causal_act.sim.assets import transfer_cube_xml
from causal_act.sim.constants import CAMERA_SIZE, CUBE_HALF_SIZE, TABLE_GEOM, TABLE_X_RANGE, TABLE_Y_RANGE, TOP_CAMERA
from causal_act.sim.scene import TABLE_TEXTURES, Distractor, Look, Scene

RENDER_QUALITIES = ("fast", "full")
HIDDEN_Z = -0.5  # unused distractor slots wait under the table
# The point midway between the finger pads, in the gripper_link frame (x points along the fingers).
TOOL_OFFSET = (0.12, 0.0, 0.0)
TOOL_SITES = {"left": "left_tool", "right": "right_tool"}
GEOM_TYPES = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
              "sphere": mujoco.mjtGeom.mjGEOM_SPHERE}
BOUNDING_RADIUS = {"box": np.sqrt(3.0), "cylinder": np.sqrt(2.0), "sphere": 1.0}  # in half sizes
CLOTH_HALF_HEIGHT = 0.0005  # the cloth's top is 0.5 mm above the table (visual only: no contacts)
# The textures are white and grey; the table's colour tints them (MuJoCo multiplies texture and geom colours).
TEXTURE_BUILTINS = {"checker": ("checker", "none"), "noise": ("flat", "random")}  # MuJoCo builtin, mark


@dataclass(frozen=True)
class LookDefaults:
    """The compiled model's own table colour, lights and camera: what a scene's factors scale or offset."""

    table_rgba: np.ndarray
    light_dir: np.ndarray  # (L, 3)
    light_diffuse: np.ndarray
    light_specular: np.ndarray
    head_ambient: np.ndarray
    head_diffuse: np.ndarray
    head_specular: np.ndarray
    camera_pos: np.ndarray
    camera_mode: int  # gym-aloha's top camera aims at the table (targetbody) ...
    camera_quat: np.ndarray  # ... from straight above, so its roll is ill-defined: an offset camera keeps this one


@dataclass(frozen=True)
class CompiledScene:
    model: mujoco.MjModel
    distractor_geoms: tuple[int, ...]  # geom id per slot
    distractor_bodies: tuple[int, ...]
    cloth_geoms: dict[str, int] | None = None  # texture -> geom id of its cloth (textured scenes only)
    defaults: LookDefaults | None = None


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
            type=GEOM_TYPES[d.shape],
            size=geom_size(d) if i < len(fixed) else [CUBE_HALF_SIZE] * 3,
            rgba=list(d.rgba),
            contype=collide,
            conaffinity=collide,
            condim=3,
        )
    textured = scene is not None and scene.needs_table_texture
    if textured:
        _add_cloths(spec)
    model = spec.compile()
    geoms = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"distractor_{i}") for i in range(slots))
    bodies = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"distractor_{i}") for i in range(slots))
    cloths = {t: model.geom(f"cloth_{t}").id for t in TABLE_TEXTURES[1:]} if textured else None
    return CompiledScene(model, geoms, bodies, cloths, _look_defaults(model))


def geom_size(d: Distractor) -> list[float]:
    """MuJoCo's size of a distractor's geom: half edges (box), radius (sphere), radius and half height."""
    if d.shape == "sphere":
        return [d.half_size, 0.0, 0.0]
    if d.shape == "cylinder":
        return [d.half_size, d.half_size, 0.0]
    return [d.half_size] * 3


def _add_cloths(spec) -> None:
    """A thin visual-only box over the table top per texture, hidden until an episode shows one."""
    centre = [(TABLE_X_RANGE[0] + TABLE_X_RANGE[1]) / 2, (TABLE_Y_RANGE[0] + TABLE_Y_RANGE[1]) / 2, 0.0]
    half = [(TABLE_X_RANGE[1] - TABLE_X_RANGE[0]) / 2, (TABLE_Y_RANGE[1] - TABLE_Y_RANGE[0]) / 2, CLOTH_HALF_HEIGHT]
    for texture, (builtin, mark) in TEXTURE_BUILTINS.items():
        spec.add_texture(name=f"cloth_{texture}", type=mujoco.mjtTexture.mjTEXTURE_2D,
                         builtin=getattr(mujoco.mjtBuiltin, f"mjBUILTIN_{builtin.upper()}"),
                         mark=getattr(mujoco.mjtMark, f"mjMARK_{mark.upper()}"), random=0.5,
                         rgb1=[1, 1, 1], rgb2=[0.45, 0.45, 0.45], markrgb=[0.45, 0.45, 0.45], width=256,
                         height=256)
        material = spec.add_material(name=f"cloth_{texture}", texrepeat=[12, 8], texuniform=False)
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"cloth_{texture}"
        spec.worldbody.add_geom(name=f"cloth_{texture}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=centre, size=half,
                                material=f"cloth_{texture}", rgba=[0, 0, 0, 0], contype=0, conaffinity=0,
                                group=1)


def _look_defaults(model: mujoco.MjModel) -> LookDefaults:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    camera = model.camera(TOP_CAMERA).id
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, data.cam_xmat[camera])
    return LookDefaults(
        camera_mode=int(model.cam_mode[camera]), camera_quat=quat,
        table_rgba=model.geom(TABLE_GEOM).rgba.copy(), light_dir=model.light_dir.copy(),
        light_diffuse=model.light_diffuse.copy(), light_specular=model.light_specular.copy(),
        head_ambient=model.vis.headlight.ambient.copy(), head_diffuse=model.vis.headlight.diffuse.copy(),
        head_specular=model.vis.headlight.specular.copy(), camera_pos=model.camera(TOP_CAMERA).pos.copy())


def apply_look(compiled: CompiledScene, look: Look) -> None:
    """Write one episode's table, lights and camera into the model, each from the compiled model's own values
    (so a factor left out is exactly gym-aloha's). Call mj_forward afterwards."""
    model, base = compiled.model, compiled.defaults
    table = model.geom(TABLE_GEOM).id
    model.geom_rgba[table] = base.table_rgba
    for geom in (compiled.cloth_geoms or {}).values():
        model.geom_rgba[geom] = (0.0, 0.0, 0.0, 0.0)
    if look.table is not None:
        if look.table.texture == "none":
            model.geom_rgba[table] = look.table.rgba
        elif compiled.cloth_geoms is None:
            raise ValueError("this scene's model was compiled without the textured table cloths")
        else:
            model.geom_rgba[compiled.cloth_geoms[look.table.texture]] = look.table.rgba  # tints the texture
    scale = 1.0 if look.lighting is None else look.lighting.intensity
    model.light_diffuse[:] = base.light_diffuse * scale
    model.light_specular[:] = base.light_specular * scale
    model.vis.headlight.ambient[:] = base.head_ambient * scale
    model.vis.headlight.diffuse[:] = base.head_diffuse * scale
    model.vis.headlight.specular[:] = base.head_specular * scale
    model.light_dir[:] = base.light_dir
    if look.lighting is not None and look.lighting.azimuth_deg:
        a = np.deg2rad(look.lighting.azimuth_deg)
        turn = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        model.light_dir[:] = base.light_dir @ turn.T
    camera = model.camera(TOP_CAMERA).id
    model.cam_pos[camera] = base.camera_pos + (0.0 if look.camera is None else np.asarray(look.camera.pos))
    if look.camera is None:
        model.cam_mode[camera] = base.camera_mode
    else:  # moved, not turned: gym-aloha's view direction and roll, from the new position
        model.cam_mode[camera] = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
        model.cam_quat[camera] = base.camera_quat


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
            model.geom_type[geom] = GEOM_TYPES[d.shape]
            model.geom_size[geom] = geom_size(d)
            model.geom_rbound[geom] = d.half_size * BOUNDING_RADIUS[d.shape]
            model.geom_rgba[geom] = d.rgba
            model.geom_contype[geom] = model.geom_conaffinity[geom] = int(physical)
        else:
            model.body_pos[body] = (0.0, 0.0, HIDDEN_Z)
            model.geom_rgba[geom] = (0.0, 0.0, 0.0, 0.0)
            model.geom_contype[geom] = model.geom_conaffinity[geom] = 0
