"""Generic Gymnasium adapter `gym:<id>`: vector and image observations, action spaces, errors."""

import gymnasium as gym
import numpy as np
import pytest
from test_envs_wrappers import check_rollout, same_rollouts

from director.envs import EnvError, make_env


class TinyImageEnv(gym.Env):
    """uint8 [24, 32, 3] images whose pixels hold the step count; Box actions in [0, 10]^2."""

    def __init__(self, action_space=None, observation_space=None):
        self.observation_space = observation_space or gym.spaces.Box(0, 255, (24, 32, 3), np.uint8)
        self.action_space = action_space or gym.spaces.Box(0.0, 10.0, (2,), np.float32)
        self.received = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros((24, 32, 3), np.uint8), {}

    def step(self, action):
        self.t += 1
        self.received.append(np.array(action))
        image = np.full((24, 32, 3), self.t, np.uint8)
        image[:12] = 200  # top half bright: survives an area resize at a known place
        return image, 1.0, False, self.t >= 50, {}


for env_id, kwargs in {
    "TinyImage-v0": {},
    "TinyMultiDiscrete-v0": {"action_space": gym.spaces.MultiDiscrete([2, 3])},
    "TinyTuple-v0": {"observation_space": gym.spaces.Tuple([gym.spaces.Discrete(2)])},
    "TinyShifted-v0": {"action_space": gym.spaces.Discrete(3, start=-1)},
}.items():
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point=TinyImageEnv, kwargs=kwargs)


def test_cartpole_vector_observations():
    env = make_env("gym:CartPole-v1", seed=0)
    assert env.observation_space == gym.spaces.Dict({"vector": gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)})
    assert env.action_space == gym.spaces.Discrete(2)
    steps = check_rollout(env, steps=100, seed=0)
    assert any(terminated for _, _, terminated, _ in steps)  # random CartPole falls within 100 steps
    assert all(reward == 1.0 for _, reward, *_ in steps)


def test_cartpole_is_reproducible_under_a_seed():
    runs = [check_rollout(make_env("gym:CartPole-v1", seed=seed), steps=40, seed=seed) for seed in (2, 2, 3)]
    assert same_rollouts(runs[0], runs[1]) and not same_rollouts(runs[0], runs[2])


def test_image_env_is_resized_and_box_actions_normalised():
    env = make_env("gym:TinyImage-v0", size=[64, 64])
    assert env.observation_space == gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)})
    assert env.action_space == gym.spaces.Box(-1, 1, (2,), np.float32)
    steps = check_rollout(env, steps=60, seed=0, image_shape=(64, 64, 3))
    assert steps[49][3]  # the env's own truncation at step 50 comes through
    image = steps[4][0]["image"]
    assert np.all(image[:32] == 200) and np.all(image[32:] == 5)
    inner = env.unwrapped
    inner.reset()
    env.step(np.array([-1.0, 1.0], np.float32))
    env.step(np.array([0.0, 0.5], np.float32))
    np.testing.assert_allclose(inner.received[-2:], [[0.0, 10.0], [5.0, 7.5]])


def test_repeat_sums_rewards():
    env = make_env("gym:TinyImage-v0", repeat=3)
    env.reset()
    obs, reward, *_ = env.step(np.zeros(2, np.float32))
    assert reward == 3.0 and np.all(obs["image"][-1] == 3)


def test_discrete_actions_with_an_offset_start_at_zero():
    env = make_env("gym:TinyShifted-v0")
    assert env.action_space == gym.spaces.Discrete(3)
    env.reset()
    for action in range(3):
        env.step(action)
    assert [int(a) for a in env.unwrapped.received] == [-1, 0, 1]


@pytest.mark.parametrize("task, message", [
    ("gym:TinyMultiDiscrete-v0", "unsupported action space"),
    ("gym:TinyTuple-v0", "unsupported observation space"),
    ("gym:NoSuchEnv-v0", "cannot make Gymnasium env"),
])
def test_unsupported_spaces_and_unknown_ids_fail_clearly(task, message):
    with pytest.raises(EnvError, match=message):
        make_env(task)


class OldGymEnv:
    """The shape of an env of the older `gym` package: the same methods, but spaces of its own classes."""

    class Discrete:
        n, start = 2, 0

        def __repr__(self):
            return "Discrete(2)"

    action_space = Discrete()
    observation_space = None


def test_an_env_that_is_not_a_gymnasium_env_is_named():
    with pytest.raises(EnvError, match=r"expected a gymnasium.Env, got .*OldGymEnv"):
        make_env("custom:old", env_fn=OldGymEnv)


CORRIDOR = '''
import gymnasium as gym, numpy as np

class Walk(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, render_mode=None):
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
        self.action_space = gym.spaces.Discrete(3, start=-1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.5, 0.5))
        return self._obs(), {}

    def _obs(self):
        return np.asarray([self.x, 0.5, -0.5], np.float32)

    def step(self, action):
        self.x = float(np.clip(self.x + 0.1 * int(action), -1, 1))
        return self._obs(), self.x, self.x >= 1, False, {}

    def render(self):
        return np.zeros((8, 8, 3), np.uint8)

gym.register("Walk-v0", entry_point=Walk, max_episode_steps=40)
'''


def test_an_env_in_a_module_of_the_working_directory_builds_and_passes_check_env(tmp_path, monkeypatch):
    # `director` is a console script: the working directory is not on sys.path unless the adapter puts it there.
    import sys

    from gymnasium.utils.env_checker import check_env
    (tmp_path / "walkmod.py").write_text(CORRIDOR)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    env = make_env("gym:walkmod:Walk-v0")
    assert set(env.observation_space) == {"vector"} and env.action_space == gym.spaces.Discrete(3)
    obs, _ = env.reset(seed=1)
    obs, reward, *_ = env.step(2)  # agent action 2 is the env's +1 (Discrete start -1)
    assert reward == pytest.approx(obs["vector"][0]) and obs["vector"][0] > -0.4
    # The full check, the re-creation from the spec included (every wrapper records its arguments).
    with pytest.warns(UserWarning):  # about the unbounded vector space of the adapter, not an error
        check_env(env)
    with pytest.raises(EnvError, match="no module 'nomodule' in the working directory"):
        make_env("gym:nomodule:Walk-v0")
    # A module that is there but imports one that is not: the missing one is named.
    (tmp_path / "needsmore.py").write_text("import some_missing_dependency_xyz\n")
    with pytest.raises(EnvError, match="imports the module 'some_missing_dependency_xyz', which is not installed"):
        make_env("gym:needsmore:Walk-v0")


def test_the_adapter_converts_single_observations_and_actions_for_a_raw_env():
    from director.envs.gym_env import Adapter
    raw = TinyImageEnv()
    adapter = Adapter(raw.observation_space, raw.action_space, size=(12, 16))
    obs = adapter.observation(np.full((24, 32, 3), 7, np.uint8))
    assert obs["image"].shape == (12, 16, 3) and (obs["image"] == 7).all()
    np.testing.assert_allclose(adapter.action(np.asarray([-1.0, 1.0], np.float32)), [0.0, 10.0])
