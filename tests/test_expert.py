"""The scripted expert: success per scene, paired datasets, and distractors out of the arms' way."""

import numpy as np
import pytest

from causal_act.sim import TransferCubeEnv

from conftest import run_expert


@pytest.mark.parametrize("scene", ["clean", "distractors", "randomized:0"])
def test_expert_transfers_the_cube(expert, scene):
    env = TransferCubeEnv(scene, cameras=())
    for seed in (0, 1, 2):
        _, _, rewards, info = run_expert(env, expert, seed)
        assert info["max_reward"] == 4, f"{scene} seed {seed}"
        assert info["transferred"] and info["lifted"] and info["touched"]


def test_clean_and_distractors_are_paired(expert):
    """Visual-only distractors: the same seed gives the same actions and states in both scenes."""
    clean, dis = TransferCubeEnv("clean", cameras=()), TransferCubeEnv("distractors", cameras=())
    for seed in (5, 6):
        a1, q1, r1, _ = run_expert(clean, expert, seed)
        a2, q2, r2, _ = run_expert(dis, expert, seed)
        np.testing.assert_allclose(a1, a2, atol=1e-9)
        np.testing.assert_allclose(q1, q2, atol=1e-9)
        np.testing.assert_array_equal(r1, r2)


@pytest.mark.parametrize("scene", ["distractors", "randomized:inf"])
def test_no_robot_distractor_contact_in_physical_mode(expert, scene):
    """Seeds 0-99 with collidable distractors: no contact, and the robot moves exactly as without them."""
    physical = TransferCubeEnv(scene, cameras=(), physical=True)
    clean = TransferCubeEnv("clean", cameras=())
    seeds = range(100) if scene == "distractors" else range(20)
    for seed in seeds:
        contacts = []
        _, q_phys, _, _ = run_expert(physical, expert, seed,
                                     on_step=lambda e, t: contacts.append(e.robot_distractor_contacts()))
        assert sum(contacts) == 0, f"seed {seed}: robot touched a distractor"
        if seed < 5:
            _, q_clean, _, _ = run_expert(clean, expert, seed)
            np.testing.assert_allclose(q_phys, q_clean, atol=1e-9)


def test_plan_is_a_continuous_function_of_the_cube(expert):
    """Neighbouring cubes get neighbouring joint targets, on one wrist twin (|forearm_roll| <= pi/2).

    The expert once solved its whole path in Cartesian space from rest, and the right wrist ended on one of
    two kinematic twins depending on the cube's y (forearm_roll +2.9 at y = 0.48, 0.0 at 0.50, -2.9 at 0.52):
    demonstrations about pi apart for cubes 1 cm apart, which an imitation policy cannot average.
    """
    from causal_act.expert.ik import canonical_wrist

    ys = np.linspace(0.40, 0.60, 41)  # 5 mm apart, across the whole spawn range
    for x in (0.0, 0.2):
        plans = [expert.reset(np.array([x, y, 0.02, 1, 0, 0, 0])).copy() for y in ys]
        for plan in plans:
            roll = plan[:, [3, 10]]  # forearm_roll of the left and the right arm
            assert np.all(np.abs(roll) <= np.pi / 2 + 1e-9)
            assert np.abs(np.diff(plan[:, :6], axis=0)).max() < 0.1  # no jump between steps
            assert np.abs(np.diff(plan[:, 7:13], axis=0)).max() < 0.1
        between = np.abs(np.diff(np.stack(plans), axis=0)).max()  # (y, step, joint) -> largest change
        assert between < 0.3, f"x={x}: joint targets of cubes 5 mm apart differ by {between:.2f} rad"  # twins: ~pi
    q = np.array([0.1, -0.5, 0.6, 2.8, -0.3, -2.6])
    twin = canonical_wrist(q)
    np.testing.assert_allclose(twin, [0.1, -0.5, 0.6, 2.8 - np.pi, 0.3, -2.6 + np.pi])
    np.testing.assert_array_equal(canonical_wrist(twin), twin)
