"""Any registered Gymnasium env as `gym:<id>` (e.g. `gym:CartPole-v1`).

Observations: a uint8 image Box ([h, w] or [h, w, C]) becomes `image` resized
to `size`; any other Box becomes the float32 vector `vector`; a Dict keeps its
keys with the same rules per entry. Actions: Discrete(n) (any start) or a Box
normalised to [-1, 1]. Other spaces raise EnvError. `repeat` > 1 repeats
actions with summed rewards. The env's own time limit, if registered, stays.

`gym:mymodule:MyEnv-v0` imports `mymodule` (from the working directory too), which
registers `MyEnv-v0`; `adapt(env)` wraps an env built by the user's own code
(the Python API's `env_fn`). docs/custom_envs.md shows all three.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from director.envs.errors import EnvError
from director.envs.wrappers import ActionRepeat, DictObservation, NormalizeAction, SeedFirstReset

TASKS = ("gym:CartPole-v1",)  # an example: any registered id works
PATTERN = r"gym:.+"


class ShiftDiscrete(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Discrete(n, start=s) seen as Discrete(n) starting at 0."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env)
        self._start = int(env.action_space.start)
        self.action_space = gym.spaces.Discrete(int(env.action_space.n))

    def action(self, action):
        return int(action) + self._start


def adapt(env: gym.Env, size=(64, 64), repeat: int = 1) -> gym.Env:
    """Wraps a Gymnasium env into the registry's conventions (see the module docstring)."""
    if not isinstance(env, gym.Env):  # e.g. an env of the older `gym` package, whose spaces are other classes
        kind = type(env)
        raise EnvError(f"expected a gymnasium.Env, got {kind.__module__}.{kind.__qualname__}; director speaks the "
                       "Gymnasium API (`import gymnasium as gym`, spaces from `gymnasium.spaces`)")
    space = env.action_space
    if isinstance(space, gym.spaces.Discrete):
        if int(space.start) != 0:
            env = ShiftDiscrete(env)
    elif isinstance(space, gym.spaces.Box) and len(space.shape) == 1 and np.issubdtype(space.dtype, np.floating):
        env = NormalizeAction(env)
    else:
        raise EnvError(f"unsupported action space {space}; accepted: Discrete or a 1-D float Box")
    env = DictObservation(env, size)
    if int(repeat) != 1:
        env = ActionRepeat(env, repeat)
    return env


def make(task: str, size=(64, 64), repeat: int = 1, seed: int | None = None) -> gym.Env:
    """`gym:<id>` for an id in Gymnasium's registry (ALE ids work when ale-py is installed)."""
    return SeedFirstReset(adapt(make_raw(task), size, repeat), seed)


def make_custom(task: str, env_fn: Callable[[], gym.Env] | None = None, size=(64, 64), repeat: int = 1,
                seed: int | None = None) -> gym.Env:
    """`custom:<name>`: the env that the Python API's `env_fn` returns, adapted like a `gym:` env."""
    if env_fn is None:
        raise EnvError(f"task '{task}' is built by the env_fn it was trained with; pass it again "
                       f"(director.load(logdir, env_fn=...) or director.train(env_fn=...))")
    return SeedFirstReset(adapt(env_fn(), size, repeat), seed)


def make_raw(task: str) -> gym.Env:
    """The Gymnasium env of `gym:<id>` as `gym.make` returns it, before `adapt`."""
    env_id = task[len("gym:"):]
    if env_id.startswith("ALE/"):
        try:
            import ale_py
            gym.register_envs(ale_py)
        except ImportError:
            raise EnvError(f"'{task}' needs ale-py: install the 'atari' extra") from None
    if ":" in env_id:  # `module:Id` imports the module that registers Id; look in the working directory too
        importable_working_directory()
    try:
        env = gym.make(env_id)
    except gym.error.Error as error:
        raise EnvError(f"cannot make Gymnasium env '{env_id}': {error}") from None
    except ModuleNotFoundError as error:
        module, missing = env_id.split(":")[0] if ":" in env_id else None, _missing_module(error)
        if missing is not None and missing != module:  # the module is there; something it imports is not
            raise EnvError(f"cannot make Gymnasium env '{env_id}': it imports the module '{missing}', which is "
                           f"not installed") from error
        raise EnvError(f"cannot make Gymnasium env '{env_id}': no module '{module or missing}' in the working "
                       f"directory {os.getcwd()} or on the Python path") from None
    return env


def _missing_module(error: BaseException | None) -> str | None:
    """The name of the module that could not be found: gymnasium raises its own ModuleNotFoundError (without
    a name) from the import's."""
    while error is not None:
        if isinstance(error, ModuleNotFoundError) and error.name is not None:
            return error.name
        error = error.__cause__ or error.__context__
    return None


class SpacesOnly(gym.Env):
    """An env that only has spaces: `adapt` wraps it to convert single observations and actions."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space):
        self.observation_space, self.action_space = observation_space, action_space


class Adapter:
    """What `adapt` does to one observation and one action, for acting on a user's own env.

    `observation(raw)` is the raw env's observation in the registry's layout; `action(a)` turns an
    action of the adapted space (an index, or a vector in [-1, 1]) into one the raw env takes.
    """

    def __init__(self, observation_space: gym.Space, action_space: gym.Space, size=(64, 64)):
        env = adapt(SpacesOnly(observation_space, action_space), size)
        self.observation_space, self.action_space = env.observation_space, env.action_space
        self.wrappers = []  # outermost first
        while isinstance(env, gym.Wrapper):
            self.wrappers.append(env)
            env = env.env

    def observation(self, raw: Any) -> dict[str, np.ndarray]:
        for wrapper in reversed(self.wrappers):
            if isinstance(wrapper, gym.ObservationWrapper):
                raw = wrapper.observation(raw)
        return raw

    def action(self, action: Any) -> Any:
        for wrapper in self.wrappers:
            if isinstance(wrapper, gym.ActionWrapper):
                action = wrapper.action(action)
        return action


def importable_working_directory() -> None:
    """Puts the working directory on `sys.path`, as `python -m` does, so `gym:mymodule:MyEnv-v0` finds mymodule.py.

    A console script such as `director` does not have it there; env worker processes call this too.
    """
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)
