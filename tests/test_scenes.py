"""Scenes: the fixed layout's rules, the randomizer's statistics, and scene files."""

import json
import math

import numpy as np
import pytest

from causal_act.sim.scene import (
    ALLOWED_REGIONS,
    MAX_RANDOM_DISTRACTORS,
    boxes_overlap,
    count_probabilities,
    hue_distance_from_red,
    in_allowed_region,
    load_scene,
    overlaps_target_area,
    sample_random_distractors,
)


def test_distractors_layout_follows_the_spec():
    scene = load_scene("distractors")
    assert len(scene.distractors) == 6 and not scene.physical
    for d in scene.distractors:
        assert d.size == pytest.approx(0.04)
        assert hue_distance_from_red(d.rgba) >= 60.0
        assert not overlaps_target_area(d)
        assert in_allowed_region(d)
        # contrast with the dark gray (0.2) table: bright, saturated colors
        assert max(d.rgba[:3]) > 0.6
    for i, a in enumerate(scene.distractors):
        for b in scene.distractors[i + 1 :]:
            assert not boxes_overlap(a, b)


def test_dev_shift_is_the_training_layout_without_its_back_strip():
    from causal_act.seeds import DEV_SHIFT_SCENE, ID_SCENE, LOGGED_SCENES, OOD_SCENE

    train, shift = load_scene(ID_SCENE), load_scene(DEV_SHIFT_SCENE)
    assert shift.name == DEV_SHIFT_SCENE != OOD_SCENE
    assert shift.distractors == tuple(d for d in train.distractors if d.pos[1] < 0.5)
    assert len(shift.distractors) == 3 and shift.physical == train.physical
    assert set(LOGGED_SCENES) == {OOD_SCENE, DEV_SHIFT_SCENE}


def test_every_use_of_the_dev_shift_is_logged(tmp_path):
    from causal_act.evaluation.ledger import log_ood

    log = tmp_path / "ood.jsonl"
    for name in ("distractors", "distractors-front", "clean"):
        log_ood(log, name, {"scene": name})
    assert [json.loads(line)["scene"] for line in log.read_text().splitlines()] == ["distractors-front", "clean"]


def test_clean_has_no_distractors():
    assert load_scene("clean").distractors == ()


@pytest.mark.parametrize("k", [0, 3, 6, math.inf])
def test_count_probabilities(k):
    p = count_probabilities(k)
    assert p.shape == (MAX_RANDOM_DISTRACTORS,) and p.sum() == pytest.approx(1.0)
    i = np.arange(1, 7)
    expected = np.eye(6)[5] if math.isinf(k) else i**k / np.sum(i**k)
    np.testing.assert_allclose(p, expected)


@pytest.mark.parametrize("k", [0, 3, 6])
def test_randomized_count_frequencies_match_p(k):
    """Chi-square goodness of fit over 3000 draws; reject at p < 0.001 (critical value 20.5 for 5 dof)."""
    rng = np.random.default_rng(1234)
    n = 3000
    counts = np.bincount([len(sample_random_distractors(rng, k)) for _ in range(n)], minlength=7)[1:]
    expected = n * count_probabilities(k)
    mask = expected > 0
    chi2 = np.sum((counts[mask] - expected[mask]) ** 2 / expected[mask])
    dof = mask.sum() - 1
    critical = {5: 20.52, 4: 18.47, 3: 16.27, 2: 13.82, 1: 10.83}[dof]
    assert chi2 < critical, f"k={k}: counts {counts} vs expected {np.round(expected, 1)} (chi2 {chi2:.1f})"


def test_randomized_inf_always_six():
    rng = np.random.default_rng(0)
    assert all(len(sample_random_distractors(rng, math.inf)) == 6 for _ in range(200))


def test_random_distractors_never_overlap_target_or_each_other():
    rng = np.random.default_rng(7)
    for _ in range(500):
        ds = sample_random_distractors(rng, 0)
        for i, a in enumerate(ds):
            assert not overlaps_target_area(a)
            assert in_allowed_region(a)
            assert hue_distance_from_red(a.rgba) >= 60.0 - 1e-6
            for b in ds[i + 1 :]:
                assert not boxes_overlap(a, b)


def test_allowed_regions_clear_of_target_square():
    for (x0, x1), (y0, y1) in ALLOWED_REGIONS:
        assert y1 < 0.4 - 0.06 or y0 > 0.6 + 0.06  # at least the open fingers' reach from the square


def test_scene_file_round_trip(tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"name": "mine", "distractors": [
        {"pos": [-0.2, 0.8], "size": 0.06, "color": [0, 0, 1]}]}))
    scene = load_scene(str(path))
    assert scene.name == "mine" and scene.distractors[0].size == 0.06
    assert scene.distractors[0].rgba == (0.0, 0.0, 1.0, 1.0)


@pytest.mark.parametrize(
    "content, message",
    [
        ({"name": "x", "distractors": [{"pos": [0.1, 0.5]}]}, "overlaps the target"),
        ({"name": "x", "distractors": [{"pos": [0.1]}]}, "'pos'"),
        ({"name": "x", "distractors": [{"pos": [-0.3, 0.8], "colour": [1, 1, 1]}]}, "colour"),
        ({"name": "x", "wat": 1}, "wat"),
        ({"distractors": []}, "'name'"),
    ],
)
def test_bad_scene_file_names_the_key(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=message) as err:
        load_scene(str(path))
    assert str(path) in str(err.value)


def test_unknown_scene_name():
    with pytest.raises(ValueError, match="Unknown scene"):
        load_scene("nope")
    with pytest.raises(ValueError, match="K must"):
        load_scene("randomized:abc")
