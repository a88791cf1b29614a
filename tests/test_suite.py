"""Scene factors (shape, table, lights, camera, the randomize block) and the frozen shift suite (issue 44)."""

from __future__ import annotations

import hashlib
import json
import warnings

import numpy as np
import pytest

from causal_act.evaluation.ledger import held_out_scene, log_ood
from causal_act.seeds import is_logged_scene, is_test_scene
from causal_act.sim import constants as C
from causal_act.sim.assets import transfer_cube_xml
from causal_act.sim.env import TransferCubeEnv
from causal_act.sim.model import GEOM_TYPES, build_model
from causal_act.sim.scene import (
    NEAR_REGION,
    Look,
    SceneWarning,
    load_scene,
    overlaps_target_area,
    scene_from_dict,
)
from causal_act.sim.suite import (
    CLUTTER_FAMILIES,
    OTHER_FAMILIES,
    SHIFTS,
    SPLITS,
    builtin_suite_file,
    generate,
    manifest,
    suite_files,
    suite_scenes,
    training_cubes,
)
from causal_act.utils.io import read_jsonl

SIX = training_cubes()


def _scene(**keys) -> dict:
    return {"name": "factor-test", "distractors": SIX, **keys}


def _render(scene, seed: int = 0) -> tuple[np.ndarray, TransferCubeEnv]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        if isinstance(scene, dict):
            scene = scene_from_dict(scene, source="test")
        env = TransferCubeEnv(scene, image_size=(60, 80), render_size=(240, 320))
    obs, _ = env.reset(seed=seed)
    return obs["images"][C.TOP_CAMERA].astype(np.float64), env


# ----------------------------------------------------------------------------------------------------------
# The frozen scenes stay as they were


@pytest.mark.parametrize("spec, seed, n, first_pos, first_rgba", [
    ("randomized:3", 5, 6, (0.17191, 0.822481), (0.132085, 0.600323, 0.684088, 1.0)),
    ("randomized:0", 123, 2, (0.120928, 0.294056), (0.4498, 0.740831, 0.106001, 1.0)),
    ("randomized:inf", 123, 6, (0.120928, 0.294056), (0.4498, 0.740831, 0.106001, 1.0)),
])
def test_randomized_k_draws_what_it_drew_before_the_factors(spec, seed, n, first_pos, first_rgba):
    # Pinned from the code before the factors existed (7b5902c): the randomize block's defaults take the same
    # random numbers, so every DR dataset and result stays valid.
    drawn = load_scene(spec).sample_distractors(np.random.default_rng([seed, 1]))
    assert len(drawn) == n
    assert tuple(round(v, 6) for v in drawn[0].pos) == first_pos
    assert tuple(round(v, 6) for v in drawn[0].rgba) == first_rgba
    assert all(d.shape == "box" and d.size == 0.04 for d in drawn)


@pytest.mark.parametrize("name", ["distractors", "clean", "distractors-front", "randomized:3"])
def test_frozen_scenes_keep_their_records_and_gym_alohas_look(name):
    scene = load_scene(name)
    assert set(scene.to_dict()) == {"name", "description", "physical", "randomize_k", "distractors"}
    assert all(set(d) == {"pos", "size", "rgba"} for d in scene.to_dict()["distractors"])
    env = TransferCubeEnv(name, image_size=(60, 80), cameras=())
    env.reset(seed=3)
    assert env.look == Look()
    import mujoco  # after causal_act, which chose the headless GL backend

    plain = mujoco.MjModel.from_xml_path(str(transfer_cube_xml()))
    m = env.model
    np.testing.assert_array_equal(m.geom(C.TABLE_GEOM).rgba, plain.geom(C.TABLE_GEOM).rgba)
    np.testing.assert_array_equal(m.light_diffuse, plain.light_diffuse)
    np.testing.assert_array_equal(m.light_dir, plain.light_dir)
    np.testing.assert_array_equal(m.vis.headlight.ambient, plain.vis.headlight.ambient)
    np.testing.assert_array_equal(m.camera(C.TOP_CAMERA).pos, plain.camera(C.TOP_CAMERA).pos)
    assert m.cam_mode[m.camera(C.TOP_CAMERA).id] == plain.cam_mode[plain.camera(C.TOP_CAMERA).id]
    assert m.ntex == plain.ntex and m.nmat == plain.nmat  # no cloth textures compiled in


# ----------------------------------------------------------------------------------------------------------
# Each factor does what it says


def test_shapes_become_mujoco_geoms_resting_on_the_table():
    data = _scene(distractors=[{**SIX[0], "shape": "sphere", "size": 0.06}, {**SIX[1], "shape": "cylinder"},
                               SIX[2]])
    scene = scene_from_dict(data, source="t")
    compiled = build_model(scene)
    types = [compiled.model.geom_type[g] for g in compiled.distractor_geoms]
    assert types == [GEOM_TYPES["sphere"], GEOM_TYPES["cylinder"], GEOM_TYPES["box"]]
    env = TransferCubeEnv(scene, image_size=(60, 80), cameras=())
    env.reset(seed=0)
    body = compiled.distractor_bodies[0]
    assert env.model.body_pos[body][2] == pytest.approx(0.03)  # a 6 cm ball's centre 3 cm above the table
    assert env.model.geom_size[compiled.distractor_geoms[0]][0] == pytest.approx(0.03)


def test_table_colour_and_texture_change_the_table_pixels():
    base, env = _render("distractors")
    corner = (slice(18, 24), slice(14, 22))  # table top, left of the cube's square, no object there
    grey = base[corner].mean()
    env.close()
    blue, env = _render(_scene(table={"color": [0.1, 0.2, 0.9]}))
    assert blue[corner][..., 2].mean() > blue[corner][..., 0].mean() + 40
    env.close()
    checker, env = _render(_scene(table={"color": [0.9, 0.9, 0.9], "texture": "checker"}))
    assert checker[corner].mean() > grey + 30  # a light cloth over the dark table
    assert checker[corner].std() > 10  # and a pattern on it
    env.close()


def test_lighting_scales_brightness_and_turns():
    base, env = _render("distractors")
    env.close()
    dim, env = _render(_scene(lighting={"intensity": 0.5}))
    assert dim.mean() < 0.75 * base.mean()
    env.close()
    turned, env = _render(_scene(lighting={"azimuth_deg": 90}))
    assert not np.array_equal(turned, base)
    assert np.allclose(np.linalg.norm(env.model.light_dir, axis=1), 1.0)
    env.close()


def test_camera_offset_moves_the_view_without_rolling_it():
    _, env = _render("distractors")
    cube = np.array([[0.1, 0.5, 0.02]])
    before = env.project_to_pixels(cube)[0]
    up_before = env.data.cam_xmat[env.model.camera(C.TOP_CAMERA).id].reshape(3, 3)[:, 1].copy()
    env.close()
    _, env = _render(_scene(camera={"offset": [0.03, 0.0, 0.0]}))
    after = env.project_to_pixels(cube)[0]
    up_after = env.data.cam_xmat[env.model.camera(C.TOP_CAMERA).id].reshape(3, 3)[:, 1]
    assert abs(after[0] - before[0]) > 1.0  # the cube moves across the image ...
    assert abs(after[1] - before[1]) < 0.5  # ... along one axis only
    np.testing.assert_allclose(up_after, up_before, atol=1e-9)  # same orientation
    env.close()


def test_randomize_block_draws_every_factor_per_seed_reproducibly():
    data = {"name": "r", "randomize": {"k": 0, "max_count": 8, "shapes": ["box", "cylinder", "sphere"],
                                       "size": [0.03, 0.06], "colors": "achromatic", "region": "table",
                                       "table": True, "lighting": True, "camera": 0.02}}
    scene = scene_from_dict(data, source="r")
    looks, layouts = [], []
    for seed in range(6):
        rng = np.random.default_rng([seed, 1])
        layouts.append(scene.sample_distractors(rng))
        looks.append(scene.sample_look(rng))
    assert len({len(x) for x in layouts}) > 1 and len({x[0].shape for x in layouts}) > 1
    assert all(not overlaps_target_area(d) for x in layouts for d in x)
    assert all(d.rgba[0] == d.rgba[1] == d.rgba[2] for x in layouts for d in x)
    assert len({lk.table.texture for lk in looks}) > 1
    assert all(0.5 <= lk.lighting.intensity <= 1.5 and max(map(abs, lk.camera.pos)) <= 0.02 for lk in looks)
    again = np.random.default_rng([4, 1])
    assert scene.sample_distractors(again) == layouts[4] and scene.sample_look(again) == looks[4]
    img, env = _render(data, seed=2)  # the textured cloths are compiled in when the table is drawn
    assert env.model.ntex >= 2
    env.close()


@pytest.mark.parametrize("keys, message", [
    ({"distractors": [{"pos": [0.1, 0.75], "shape": "cone"}]}, "distractors[0]: 'shape' must be one of"),
    ({"table": {"color": [0.5, 0.5, 0.5], "texture": "marble"}}, "'table'.texture must be one of"),
    ({"table": {"colour": [0.5, 0.5, 0.5]}}, "'table': unknown key(s) ['colour']"),
    ({"lighting": {"intensity": 9}}, "'lighting'.intensity must be a number in [0.1, 3]"),
    ({"lighting": "dim"}, "'lighting' must be an object"),
    ({"camera": {"offset": [0.5, 0, 0]}}, "'camera'.offset must be [dx, dy, dz] in metres, each within +-0.1"),
    ({"randomize": {"region": "everywhere"}, "distractors": []}, "'randomize'.region must be one of"),
    ({"randomize": {"size": [0.05, 0.01]}, "distractors": []}, "'randomize'.size must be [lo, hi]"),
    ({"randomize": {"k": 0}}, "give 'distractors' (a fixed layout) or 'randomize'"),
])
def test_bad_factor_names_the_field(tmp_path, keys, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_scene(**keys)))
    with pytest.raises(ValueError) as err:
        load_scene(path)
    assert str(path) in str(err.value) and message in str(err.value)


# ----------------------------------------------------------------------------------------------------------
# The shift suite


def test_suite_is_frozen_its_files_are_the_manifests_and_this_code_still_makes_them():
    files = suite_files()
    sha = manifest()["sha256"]
    assert set(sha) == set(files)
    for name, text in files.items():
        on_disk = builtin_suite_file(name[:-5]).read_text()
        assert hashlib.sha256(on_disk.encode()).hexdigest() == sha[name], f"{name} changed after the freeze"
        assert on_disk == text, f"the generator no longer makes {name}"


def test_suite_covers_every_family_with_a_dev_and_a_final_instance():
    families = {s.family for s in SHIFTS}
    assert families == set(CLUTTER_FAMILIES) | set(OTHER_FAMILIES)
    assert len(SHIFTS) >= 12 and sum(s.clutter for s in SHIFTS) >= 12
    for shift in SHIFTS:
        dev, final = (generate(split, shift) for split in SPLITS)
        assert {k: v for k, v in dev.items() if k not in ("name", "description")} != \
               {k: v for k, v in final.items() if k not in ("name", "description")}, shift.name
    assert len(suite_scenes("final")) == len(SHIFTS) == len(suite_scenes("dev"))


@pytest.mark.parametrize("name", suite_scenes("dev") + suite_scenes("final"))
def test_every_suite_scene_loads_and_is_what_its_family_says(name):
    scene = load_scene(name)
    assert scene.name == name
    family = next(s.family for s in SHIFTS if name.endswith("-" + s.name))
    objs = scene.distractors
    assert all(not overlaps_target_area(d) for d in objs)
    six = tuple(load_scene("distractors").distractors)
    if family in OTHER_FAMILIES:  # only the lights, the table or the camera change
        assert objs == six and getattr(scene, {"lighting": "lighting", "table": "table", "camera": "camera"}[family])
    elif family == "near":
        (x0, x1), (y0, y1) = NEAR_REGION
        assert any(x0 <= d.pos[0] <= x1 and y0 <= d.pos[1] <= y1 for d in objs)
    elif family == "removal":
        assert 0 < len(objs) < 6 and set(objs) < set(six)
    elif family == "added":
        assert len(objs) > 6 and objs[:6] == six
    elif family == "recolour":
        assert [d.pos for d in objs] == [d.pos for d in six] and [d.rgba for d in objs] != [d.rgba for d in six]
    elif family == "unseen":
        assert not set(d.rgba for d in objs) & set(d.rgba for d in six)
    elif family == "move":
        assert sorted(d.rgba for d in objs) == sorted(d.rgba for d in six) and objs != six


def test_final_split_is_a_test_scene_logged_like_clean(tmp_path):
    final, dev = suite_scenes("final")[0], suite_scenes("dev")[0]
    assert is_test_scene(final) and is_logged_scene(final) and is_test_scene("clean")
    assert not is_test_scene(dev) and not is_test_scene("distractors")
    log = tmp_path / "ood.jsonl"
    log_ood(log, final, {"scene": final})
    log_ood(log, dev, {"scene": dev})
    assert [r["scene"] for r in read_jsonl(log)] == [final]
    # by content, not by name: a copy of a final shift under another name is that shift
    copy = tmp_path / "my-table.json"
    copy.write_text(json.dumps({**json.loads(builtin_suite_file(final).read_text()), "name": "my-table"}))
    assert held_out_scene(str(copy)) == final and held_out_scene(dev) is None and held_out_scene("clean") == "clean"
    log_ood(log, str(copy), {"scene": "my-table"})
    assert read_jsonl(log)[-1]["scene"] == final and read_jsonl(log)[-1]["scene_name"] == "my-table"
