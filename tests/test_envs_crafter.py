"""Crafter `crafter_reward` / `crafter_noreward` (docs/envs.md) and the Crafter score."""

import importlib.util
import math

import numpy as np
import pytest
from test_envs_wrappers import check_rollout

from director.envs import EnvError, make_env
from director.envs.crafter import ACHIEVEMENTS, crafter_score


def test_crafter_score_is_the_geometric_mean_over_percentages():
    assert crafter_score({name: 1.0 for name in ACHIEVEMENTS}) == pytest.approx(100.0)
    assert crafter_score({name: 0.0 for name in ACHIEVEMENTS}) == 0.0
    assert crafter_score({"a": 0.5, "b": 0.0}) == pytest.approx(math.sqrt(51) - 1)  # exp((ln 51 + ln 1) / 2) - 1
    assert crafter_score({"a": 0.1, "b": 0.2, "c": 0.3}) == pytest.approx((11 * 21 * 31) ** (1 / 3) - 1)
    with pytest.raises(ValueError):
        crafter_score({"a": 1.5})


needs_crafter = pytest.mark.skipif(importlib.util.find_spec("crafter") is None,
                                   reason="the 'crafter' extra is not installed")
LOG_KEYS = {"log_reward", *(f"log_achievement_{name}" for name in ACHIEVEMENTS)}


@needs_crafter
def test_spaces_rollout_and_logged_achievements():
    assert len(ACHIEVEMENTS) == 22
    env = make_env("crafter_reward", size=[64, 64], repeat=1, seed=0)
    assert env.action_space.n == 17
    _, info = env.reset()
    assert set(info) == LOG_KEYS and all(value == 0 for value in info.values())
    env.action_space.seed(0)
    previous = info
    for _ in range(100):
        _, reward, _, _, info = env.step(env.action_space.sample())
        assert set(info) == LOG_KEYS and info["log_reward"] == reward
        # counts of this episode never decrease
        assert all(info[key] >= previous[key] for key in LOG_KEYS - {"log_reward"})
        previous = info
    check_rollout(make_env("crafter_reward", seed=1), steps=100, seed=1, image_shape=(64, 64, 3))


@needs_crafter
def test_same_seed_same_worlds_other_seed_differs():
    # Only world generation is reproducible: crafter despawns creatures picked from a set, whose
    # order depends on object ids, so long rollouts of equal seeds can drift apart.
    envs = [make_env("crafter_reward", seed=seed) for seed in (5, 5, 6)]
    for _ in range(2):  # two episodes: each one's world comes from (seed, episode index)
        first, same, other = (env.reset()[0]["image"] for env in envs)
        assert np.array_equal(first, same) and not np.array_equal(first, other)
    fresh = make_env("crafter_reward", seed=5).reset()[0]["image"]
    np.testing.assert_array_equal(envs[2].reset(seed=5)[0]["image"], fresh)  # reset(seed=) restarts the worlds


@needs_crafter
def test_noreward_pays_zero_but_logs_the_task_reward():
    env = make_env("crafter_noreward", seed=2)
    env.reset()
    env.action_space.seed(0)
    logged = []
    for _ in range(200):
        _, reward, *_, info = env.step(env.action_space.sample())
        assert reward == 0.0
        logged.append(info["log_reward"])
    assert any(value != 0 for value in logged)  # health changes and unlocks give non-zero task rewards


@needs_crafter
def test_death_is_terminal():
    env = make_env("crafter_reward", seed=0)
    env.reset()
    env.unwrapped._env._player.health = 0  # the player dies in the next step
    _, _, terminated, truncated, _ = env.step(0)
    assert terminated and not truncated


@needs_crafter
def test_repeat_other_than_one_is_rejected():
    with pytest.raises(EnvError, match="repeat 1"):
        make_env("crafter_reward", repeat=2)
