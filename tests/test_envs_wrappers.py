"""Shared env wrappers, the registry entries of the suites, and `check_rollout` used by the suite tests."""

import collections
import importlib.util
import math
import sys

import gymnasium as gym
import numpy as np
import pytest

from director.envs import SUITES, EnvError, find_suite, make_env
from director.envs.wrappers import (
    ActionRepeat,
    DictObservation,
    DmEnvAdapter,
    NormalizeAction,
    SeedFirstReset,
    as_vector,
    resize_image,
)


def check_rollout(env: gym.Env, steps: int = 100, seed: int = 0, image_shape=None) -> list:
    """Random rollout checking the registry conventions; returns [(obs, reward, terminated, truncated)].

    Checks: Dict observation space whose `image` is uint8 [H, W, C] (of `image_shape` if given) and
    whose other keys are float32 [n]; every observation lies in that space; the action space is
    Discrete or a [-1, 1] float32 Box; rewards are finite floats; terminated/truncated are bools
    (the driver derives is_last = terminated or truncated, is_terminal = terminated, and gives the
    reset transition reward 0); `log_*` infos are finite scalars. Resets after an episode end.
    """
    space = env.observation_space
    assert isinstance(space, gym.spaces.Dict)
    for key, sub in space.items():
        if key == "image":
            assert sub.dtype == np.uint8 and len(sub.shape) == 3 and sub.shape[-1] in (1, 3)
            if image_shape is not None:
                assert sub.shape == tuple(image_shape)
        else:
            assert sub.dtype == np.float32 and len(sub.shape) == 1, (key, sub)
    actions = env.action_space
    if isinstance(actions, gym.spaces.Box):
        assert actions.dtype == np.float32 and np.all(actions.low == -1) and np.all(actions.high == 1)
    else:
        assert isinstance(actions, gym.spaces.Discrete) and actions.start == 0
    actions.seed(seed)

    def check_obs(obs, info):
        assert set(obs) == set(space.spaces)
        for key, value in obs.items():
            value = np.asarray(value)
            assert value.dtype == space[key].dtype and value.shape == space[key].shape, key
        assert space.contains({k: np.asarray(v) for k, v in obs.items()})
        for key, value in info.items():
            if key.startswith("log_"):
                assert np.ndim(value) == 0 and math.isfinite(float(value)), key

    obs, info = env.reset(seed=seed)
    check_obs(obs, info)
    out = []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(actions.sample())
        check_obs(obs, info)
        assert isinstance(terminated, (bool, np.bool_)) and isinstance(truncated, (bool, np.bool_))
        assert np.ndim(reward) == 0 and math.isfinite(float(reward))
        out.append((obs, float(reward), bool(terminated), bool(truncated)))
        if terminated or truncated:
            obs, info = env.reset()
            check_obs(obs, info)
    return out


def same_rollouts(first: list, second: list) -> bool:
    return len(first) == len(second) and all(
        a[1:] == b[1:] and all(np.array_equal(a[0][k], b[0][k]) for k in a[0]) for a, b in zip(first, second))


# ---- helpers -----------------------------------------------------------------------------------


def test_resize_image_averages_areas_with_and_without_opencv(monkeypatch):
    image = np.arange(16, dtype=np.uint8).reshape(4, 4) * 10  # 2x2 blocks average exactly
    expected = np.array([[25, 45], [105, 125]], np.uint8)[:, :, None]
    np.testing.assert_array_equal(resize_image(image, (2, 2)), expected)
    rgb = np.stack([image, image // 2, image // 5], -1)
    out = resize_image(rgb, (2, 2))
    assert out.shape == (2, 2, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[:, :, 0:1], expected)
    monkeypatch.setitem(sys.modules, "cv2", None)  # force the Pillow path
    np.testing.assert_array_equal(resize_image(image, (2, 2)), expected)
    np.testing.assert_array_equal(resize_image(rgb, (2, 2)), out)
    assert resize_image(rgb, (4, 4)) is rgb  # right size already


def test_as_vector_flattens_and_expands_scalars():
    assert as_vector(3).shape == (1,) and as_vector(3).dtype == np.float32
    assert as_vector(np.ones((2, 3))).shape == (6,)


class CountingEnv(gym.Env):
    """reward = step index (1, 2, ...); terminates at step `end`; obs = step index."""

    def __init__(self, end=5, action_space=None):
        self.end, self.t, self.received = end, 0, []
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.action_space = action_space or gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.seed_seen = 0, seed
        return np.zeros(1), {}

    def step(self, action):
        self.t += 1
        self.received.append(action)
        return np.full(1, self.t), float(self.t), self.t >= self.end, False, {"log_t": self.t}


def test_action_repeat_sums_rewards_and_stops_at_episode_end():
    env = ActionRepeat(CountingEnv(end=5), 2)
    env.reset()
    obs, reward, terminated, _, info = env.step(0)
    assert reward == 1 + 2 and obs[0] == 2 and not terminated and info["log_t"] == 2
    _, reward, _, _, _ = env.step(0)
    assert reward == 3 + 4
    obs, reward, terminated, _, _ = env.step(0)  # only step 5 left
    assert reward == 5 and obs[0] == 5 and terminated
    with pytest.raises(EnvError, match="repeat"):
        ActionRepeat(CountingEnv(), 0)


def test_normalize_action_maps_unit_box_affinely_without_clipping():
    inner = CountingEnv(action_space=gym.spaces.Box(
        np.array([0.0, -2.0, -np.inf]), np.array([10.0, 2.0, np.inf]), (3,), np.float64))
    env = NormalizeAction(inner)
    assert env.action_space == gym.spaces.Box(-1, 1, (3,), np.float32)
    env.reset()
    for action in ([-1, -1, 5.0], [1, 1, -7.0], [0, 0.5, 0.0], [2, -3, 1.0]):
        env.step(np.array(action, np.float32))
    np.testing.assert_allclose(np.array(inner.received), [
        [0, -2, 5], [10, 2, -7], [5, 1, 0], [15, -6, 1]], rtol=1e-6)


def test_seed_first_reset_seeds_only_the_first_reset():
    inner = CountingEnv()
    env = SeedFirstReset(inner, 7)
    env.reset()
    assert inner.seed_seen == 7
    env.reset()
    assert inner.seed_seen is None
    env.reset(seed=3)
    assert inner.seed_seen == 3


class ObsEnv(gym.Env):
    def __init__(self, observation_space):
        self.observation_space = observation_space
        self.action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_dict_observation_resizes_images_and_flattens_vectors():
    env = DictObservation(ObsEnv(gym.spaces.Box(0, 255, (8, 12, 3), np.uint8)), (4, 6))
    assert env.observation_space == gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (4, 6, 3), np.uint8)})
    assert env.reset()[0]["image"].shape == (4, 6, 3)
    env = DictObservation(ObsEnv(gym.spaces.Dict({
        "camera": gym.spaces.Box(0, 255, (8, 8), np.uint8),
        "joints": gym.spaces.Box(-1, 1, (2, 3), np.float64)})), (4, 4))
    obs, _ = env.reset()
    assert obs["camera"].shape == (4, 4, 1) and obs["joints"].shape == (6,) and obs["joints"].dtype == np.float32
    assert env.observation_space.contains(obs)
    env = DictObservation(ObsEnv(gym.spaces.Box(-1, 1, (3,), np.float64)), (4, 4))
    assert list(env.observation_space) == ["vector"]
    for bad in (gym.spaces.Discrete(3), gym.spaces.Tuple([gym.spaces.Discrete(2)]),
                gym.spaces.Dict({"a": gym.spaces.MultiDiscrete([2, 2])})):
        with pytest.raises(EnvError, match="unsupported observation space"):
            DictObservation(ObsEnv(bad), (4, 4))


@pytest.mark.parametrize("key", ["reward", "is_first", "is_last", "is_terminal", "action", "cont", "log_x"])
def test_dict_observation_rejects_keys_that_every_step_carries(key):
    # The driver and the agent would overwrite (or, for `log_*`, drop) such an observation.
    space = gym.spaces.Dict({"pos": gym.spaces.Box(-1, 1, (2,), np.float32), key: gym.spaces.Box(-1, 1, (1,))})
    with pytest.raises(EnvError, match=f"'{key}' are reserved.*rename"):
        DictObservation(ObsEnv(space), (4, 4))


# ---- the dm_env adapter, on a scripted fake dm_env ----------------------------------------------------

class TimeStep(collections.namedtuple("TimeStep", "step_type reward discount observation")):
    def last(self):  # dm_env.TimeStep.last()
        return self.step_type == 2


Spec = collections.namedtuple("Spec", "shape minimum maximum")


class FakeDmEnv:
    """Episode of `length` steps; reward 1 per step; the final discount is `final_discount`."""

    def __init__(self, length, final_discount):
        self.length, self.final_discount, self.t, self.actions = length, final_discount, 0, []

    def observation_spec(self):
        return {"walker/pos": Spec((2,), None, None), "height": Spec((), None, None), "empty": Spec((0,), None, None)}

    def action_spec(self):
        return Spec((2,), np.array([-2.0, 0.0]), np.array([2.0, 1.0]))

    def _obs(self):
        return {"walker/pos": np.array([self.t, -self.t]), "height": float(self.t), "empty": np.zeros(0)}

    def reset(self):
        self.t = 0
        return TimeStep(0, None, None, self._obs())

    def step(self, action):
        self.t += 1
        self.actions.append(action)
        last = self.t >= self.length
        return TimeStep(2 if last else 1, 1.0, self.final_discount if last else 1.0, self._obs())

    def close(self):
        pass


@pytest.mark.parametrize("final_discount, terminal", [(0.0, True), (1.0, False)])
def test_dm_env_adapter_repeat_and_episode_ends(final_discount, terminal):
    renders = []
    fake = FakeDmEnv(length=5, final_discount=final_discount)
    random_state = np.random.RandomState(0)
    env = DmEnvAdapter(fake, lambda: renders.append(1) or np.zeros((4, 4, 3), np.uint8), (4, 4),
                       random_state, repeat=2)
    assert sorted(env.observation_space) == ["height", "image", "walker_pos"]  # '/' -> '_', empty dropped
    np.testing.assert_array_equal(env.action_space.low, [-2, 0])
    obs, _ = env.reset(seed=3)
    assert random_state.randint(1000) == np.random.RandomState(3).randint(1000)
    assert obs["height"].shape == (1,) and len(renders) == 1
    obs, reward, terminated, truncated, _ = env.step(np.array([0.5, 0.5]))
    assert reward == 2.0 and obs["walker_pos"].tolist() == [2, -2] and len(renders) == 2  # one render per step
    assert not terminated and not truncated
    env.step(np.zeros(2))
    obs, reward, terminated, truncated, _ = env.step(np.zeros(2))  # step 5 ends the episode early
    assert reward == 1.0 and obs["height"][0] == 5
    assert (terminated, truncated) == (terminal, not terminal)


# ---- registry --------------------------------------------------------------------------------------


def test_every_listed_task_matches_its_own_suite():
    for suite in SUITES.values():
        for task in suite.tasks:
            assert find_suite(task) is suite, task
    assert find_suite("dmc_walker_walk_100hz").name == "dmc"
    assert find_suite("loconav_ant_maze_m_20hz").name == "loconav"
    assert len(SUITES["atari"].tasks) == 55
    assert len(SUITES["loconav"].tasks) == 8
    with pytest.raises(EnvError, match="unknown task"):
        find_suite("atari_notagame")


@pytest.mark.parametrize("task, extra, system", [
    ("dmc_walker_walk", "dmc", "libosmesa6"), ("atari_pong", "atari", None),
    ("crafter_reward", "crafter", None), ("loconav_ant_maze_m", "loconav", "libegl1")])
def test_missing_dependency_names_the_extra(monkeypatch, task, extra, system):
    module = SUITES[extra].modules[0]
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == module else real(name, *a))
    with pytest.raises(EnvError) as error:
        make_env(task)
    message = str(error.value)
    assert f"director-rl[{extra}]" in message and module in message
    if system:
        assert system in message
