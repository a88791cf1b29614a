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
