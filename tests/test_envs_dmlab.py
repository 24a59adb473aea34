"""DMLab adapter (docs/envs.md) against the fake `deepmind_lab` module in tests/fake_deepmind_lab.py."""

import sys

import fake_deepmind_lab as fake
import numpy as np
import pytest
from test_envs_wrappers import check_rollout

from director.envs import EnvError, dmlab, make_env


@pytest.fixture
def lab(monkeypatch):
    monkeypatch.setitem(sys.modules, "deepmind_lab", fake)
    fake.INSTANCES.clear()
    return fake


def test_missing_module_fails_with_build_instructions(monkeypatch):
    monkeypatch.setitem(sys.modules, "deepmind_lab", None)  # import deepmind_lab -> ImportError
    with pytest.raises(EnvError, match="deepmind_lab.*bazel"):
        make_env("dmlab_rooms_watermaze")


def test_spaces_rollout_and_engine_config(lab):
    env = make_env("dmlab_rooms_collect_good_objects_train", size=[64, 64], repeat=4, seed=0, episodic=True)
    assert env.action_space.n == 9
    check_rollout(env, steps=30, seed=0, image_shape=(64, 64, 3))
    engine = lab.INSTANCES[-1]
    assert engine.level == "contributed/dmlab30/rooms_collect_good_objects_train"
    assert engine.config["width"] == "64" and engine.config["height"] == "64"
    assert "mixerSeed" not in engine.config
    assert all(num_steps == 4 for _, num_steps in engine.steps)  # action repeat done by the engine


def test_impala_actions_reach_the_engine_in_its_own_order(lab, monkeypatch):
    shuffled = tuple(reversed(fake.ACTION_NAMES))
    monkeypatch.setattr(fake.Lab, "action_names", shuffled)
    env = dmlab.make("dmlab_rooms_watermaze", repeat=1, seed=0)
    env.reset()
    for action in range(9):
        env.step(action)
    sent = [dict(zip(shuffled, action.tolist())) for action, _ in lab.INSTANCES[-1].steps]
    expected = [dict(zip(fake.ACTION_NAMES, action)) for action in dmlab.IMPALA_ACTIONS]
    assert sent == expected
    assert expected[6]["LOOK_LEFT_RIGHT_PIXELS_PER_FRAME"] == -20 and expected[6]["MOVE_BACK_FORWARD"] == 1
    assert expected[8]["FIRE"] == 1


@pytest.mark.parametrize("episodic", [True, False])
def test_episode_end_and_summed_reward(lab, episodic):
    env = dmlab.make("dmlab_rooms_watermaze", repeat=4, seed=0, episodic=episodic)
    obs, _ = env.reset()
    assert obs["image"][0, 0, 0] == 0
    results = [env.step(0) for _ in range(10)]  # forward: reward 1 per frame; 40 frames per episode
    assert [r[1] for r in results] == [4.0] * 10
    assert results[3][0]["image"][0, 0, 0] == 16
    assert not any(r[2] or r[3] for r in results[:-1])
    assert (results[-1][2], results[-1][3]) == (episodic, not episodic)
    np.testing.assert_array_equal(results[-1][0]["image"], results[-2][0]["image"])  # last image is kept


def test_resets_are_seeded_from_the_env_rng(lab):
    first, second = (dmlab.make("dmlab_rooms_watermaze", seed=7) for _ in range(2))
    for env in (first, second, first, second):
        env.reset()
    seeds = [seed for _, seed in lab.INSTANCES[0].resets]
    rng = np.random.RandomState(7)
    assert seeds == [rng.randint(0, 2**31 - 1) for _ in range(2)] == [s for _, s in lab.INSTANCES[1].resets]
    first.reset(seed=7)
    assert lab.INSTANCES[0].resets[-1][1] == seeds[0]


def test_a_seed_outside_32_bits_is_taken_modulo_2_to_the_32_as_resets_take_it(lab):
    # np.random.RandomState accepts [0, 2**32) only; a run's seeds may be larger.
    env = dmlab.make("dmlab_rooms_watermaze", seed=2**40 + 7)
    env.reset()
    env.reset(seed=2**40 + 7)
    first, again = (seed for _, seed in lab.INSTANCES[0].resets)
    assert first == again == np.random.RandomState(7).randint(0, 2**31 - 1)


def test_modes_choose_train_and_held_out_levels(lab):
    assert dmlab.level_path("rooms_collect_good_objects_test", "train") == (
        "contributed/dmlab30/rooms_collect_good_objects_train")
    assert dmlab.level_path("rooms_collect_good_objects_train", "eval") == (
        "contributed/dmlab30/rooms_collect_good_objects_test")
    assert dmlab.level_path("seekavoid_arena_01", "train") == "seekavoid_arena_01"
    dmlab.make("dmlab_explore_goal_locations_small", mode="eval")
    config = lab.INSTANCES[-1].config
    assert config["allowHoldOutLevels"] == "true" and int(config["mixerSeed"]) == dmlab.EVAL_MIXER_SEED
    with pytest.raises(EnvError, match="mode"):
        dmlab.make("dmlab_rooms_watermaze", mode="test")
