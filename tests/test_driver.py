import functools

import gymnasium as gym
import numpy as np
import pytest

from director.envs import EnvError, make_env
from director.run.driver import ActionSpace, Driver, EnvCrashed, EnvFailed


class EchoEnv(gym.Env):
    """Observation `last` holds the action index that produced it; episodes last `length` steps."""

    def __init__(self, length=5, terminal=False):
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (4, 4, 3), np.uint8),
            "last": gym.spaces.Box(-1, 10, (1,), np.float32)})
        self.action_space = gym.spaces.Discrete(3)
        self.length, self.terminal = length, terminal

    def _obs(self, last):
        return {"image": np.full((4, 4, 3), self.t, np.uint8), "last": np.array([last], np.float32)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(-1), {}

    def step(self, action):
        self.t += 1
        done = self.t >= self.length
        return self._obs(action), float(action), done and self.terminal, done and not self.terminal, \
            {"log_t": self.t}


def fixed_policy(obs, state):
    n = len(obs["is_first"])
    step = 0 if state is None else state
    actions = np.eye(3, dtype=np.float32)[[(step + i) % 3 for i in range(n)]]
    return actions, step + 1


@pytest.mark.parametrize("parallel", [False, True])
def test_transitions_hold_the_action_that_produced_them(parallel):
    makers = [functools.partial(EchoEnv, length=4, terminal=(i == 1)) for i in range(3)]
    seen = {i: [] for i in range(3)}
    with Driver(makers, parallel=parallel, timeout=30) as driver:
        driver.on_step(lambda t, i: seen[i].append(t))
        driver(fixed_policy, steps=12)
    for i, transitions in seen.items():
        assert len(transitions) == 12
        for t in transitions:
            assert set(t) >= {"image", "last", "reward", "is_first", "is_last", "is_terminal", "action"}
            assert t["image"].dtype == np.uint8 and t["action"].dtype == np.float32
            if t["is_first"]:
                # Reset: zero action, reward 0, not last.
                assert not t["action"].any() and t["reward"] == 0 and not t["is_last"]
                assert t["last"][0] == -1
            else:
                index = int(np.argmax(t["action"]))
                assert t["action"].sum() == 1
                assert t["last"][0] == index and t["reward"] == index  # the env saw exactly this action
                assert t["log_t"] == t["image"][0, 0, 0]
        # Every episode: reset, 4 steps, the last one is_last; the env after it resets.
        firsts = [k for k, t in enumerate(transitions) if t["is_first"]]
        assert firsts == [0, 5, 10]
        lasts = [k for k, t in enumerate(transitions) if t["is_last"]]
        assert lasts == [4, 9]
        assert all(bool(transitions[k]["is_terminal"]) == (i == 1) for k in lasts)


def test_policy_sees_stacked_observations():
    shapes = []

    def policy(obs, state):
        shapes.append({k: (v.shape, v.dtype) for k, v in obs.items()})
        return np.eye(5, dtype=np.float32)[np.zeros(len(obs["is_first"]), int)], state

    makers = [functools.partial(make_env, "pinpad_three")] * 4
    with Driver(makers, parallel=True, timeout=60) as driver:
        driver(policy, steps=5)
    assert len(shapes) == 4  # the first vector step resets every env without asking the policy
    for obs in shapes:
        assert obs["image"] == ((4, 64, 64, 3), np.uint8)
        assert obs["is_first"][0] == (4,) and obs["reward"] == ((4,), np.float32)
        assert not any(k.startswith("log_") for k in obs)


def test_action_space_conversions():
    discrete = ActionSpace(gym.spaces.Discrete(4))
    assert discrete.discrete and discrete.shape == (4,)
    assert discrete.to_env(np.array([0, 0, 1, 0], np.float32)) == 2
    sample = discrete.sample(100, np.random.default_rng(0))
    assert sample.shape == (100, 4) and (sample.sum(-1) == 1).all() and len(set(sample.argmax(-1))) == 4
    box = ActionSpace(gym.spaces.Box(-1, 1, (3,), np.float32))
    assert not box.discrete and box.shape == (3,)
    values = box.sample(1000, np.random.default_rng(0))
    assert values.min() >= -1 and values.max() <= 1 and abs(values.mean()) < 0.1
    with pytest.raises(ValueError, match="unsupported action space"):
        ActionSpace(gym.spaces.MultiDiscrete([2, 2]))


def make_unbuildable_env():
    raise EnvError("cannot make Gymnasium env 'Nope-v0': install the nope extra")


def make_env_that_raises():
    raise ValueError("the asset maze.xml is missing")


def test_an_env_that_raises_in_its_worker_at_the_start_is_not_blamed_on_a_main_guard():
    # The worker started (it imported the main script) and sent the env's traceback: the hint does not apply.
    with pytest.raises(EnvCrashed, match="the asset maze.xml is missing") as raised:
        Driver([make_env_that_raises], parallel=True)
    assert "__main__" not in str(raised.value)


@pytest.mark.parametrize("parallel", [False, True])
def test_env_that_cannot_be_built_raises_its_env_error_in_the_parent(parallel):
    # The CLI turns EnvError into a clear message and exit code 2; a worker's traceback would hide it.
    with pytest.raises(EnvError, match="install the nope extra") as raised:
        Driver([make_unbuildable_env] * 2, parallel=parallel)
    assert "Traceback" not in str(raised.value)


class LogValueEnv(EchoEnv):
    """EchoEnv whose steps log `value` as `log_score`."""

    def __init__(self, value):
        super().__init__(length=5)
        self.value = value

    def step(self, action):
        obs, reward, terminated, truncated, _ = super().step(action)
        return obs, reward, terminated, truncated, {"log_score": self.value}


@pytest.mark.parametrize("value", ["high", [1.0, 2.0], None])
def test_a_log_value_that_is_not_one_number_fails_naming_its_key(value):
    with Driver([functools.partial(LogValueEnv, value)], parallel=False) as driver:
        with pytest.raises(EnvFailed, match=r"info\['log_score'\] is .*must be one number"):
            driver(fixed_policy, steps=3)


@pytest.mark.parametrize("value", [7, np.array([2.5]), True])
def test_a_log_value_of_one_number_is_a_float32_scalar(value):
    seen = []
    with Driver([functools.partial(LogValueEnv, value)], parallel=False) as driver:
        driver.on_step(lambda t, i: seen.append(t))
        driver(fixed_policy, steps=3)
    logged = [t["log_score"] for t in seen if "log_score" in t]
    assert logged and all(v.dtype == np.float32 and v.shape == () and v == float(np.asarray(value).item())
                          for v in logged)
