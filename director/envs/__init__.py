"""Environment registry: `make_env(name, **options)` for every suite.

Each suite lives in its own module and is imported only when one of its tasks
is made, so a missing optional dependency fails with the extra to install
instead of an ImportError at import time.

Every env speaks the Gymnasium API with a Dict observation space (`image`:
uint8 HxWxC, plus float32 vector keys) and a Discrete or Box action space.
`terminated` is the agent's `is_terminal`; `terminated or truncated` is
`is_last`. Values an env wants logged per episode go into `info` under keys
starting with `log_` (scalars).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import inspect
import re
from collections.abc import Callable
from typing import Any

import gymnasium as gym

from director.envs.errors import EnvError

REGISTRY_OPTIONS = ("length",)  # options `make_env` applies itself, for every suite


@dataclasses.dataclass(frozen=True)
class Suite:
    name: str
    pattern: str                     # regex a task name must fully match
    factory: str                     # "module:function" (task, **options) -> gym.Env
    tasks: tuple[str, ...]           # the named tasks, for listing
    extra: str | None = None         # pip extra that installs the dependencies
    modules: tuple[str, ...] = ()    # modules that must be importable
    system: str = ""                 # system packages it needs, for the hint
    episode_metrics: str = ""        # "module:Class" of metrics over its finished episodes (Crafter's score)
    in_process: bool = False         # steps faster in the training process than through a worker's pipe

    def missing(self) -> list[str]:
        return [m for m in self.modules if importlib.util.find_spec(m) is None]

    def install_hint(self) -> str:
        """How to install what `missing()` names: the pip extra and any system packages."""
        if self.extra is None:
            return self.system
        hint = f"`pip install 'director-rl[{self.extra}]'`"
        return hint + (f" and the system packages: {self.system}" if self.system else "")


SUITES: dict[str, Suite] = {}


def register(suite: Suite) -> None:
    SUITES[suite.name] = suite


def known_tasks() -> list[str]:
    return [task for suite in SUITES.values() for task in suite.tasks]


def find_suite(name: str) -> Suite:
    for suite in SUITES.values():
        if re.fullmatch(suite.pattern, name):
            return suite
    raise EnvError(f"unknown task '{name}'; known: {', '.join(known_tasks())}")


def _factory(suite: Suite) -> Callable[..., gym.Env]:
    module_name, function = suite.factory.split(":")
    return getattr(importlib.import_module(module_name), function)


def maker_options(name: str) -> list[str]:
    """The env options the task `name` takes: its maker's keyword parameters, and `length`."""
    parameters = inspect.signature(_factory(find_suite(name))).parameters.values()
    keywords = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return [p.name for p in parameters if p.kind in keywords and p.name != "task"] + list(REGISTRY_OPTIONS)


def make_env(name: str, **options: Any) -> gym.Env:
    """Builds the task `name` with the given env options; an option its maker does not take fails."""
    suite = find_suite(name)
    takes = maker_options(name)
    unknown = sorted(set(options) - set(takes))
    if unknown:
        raise EnvError(f"task '{name}' takes no env option {', '.join(unknown)}; it takes: {', '.join(takes)}")
    missing = suite.missing()
    if missing:
        raise EnvError(f"task '{name}' needs {', '.join(missing)}: {suite.install_hint()}")
    env = _factory(suite)(name, **{k: v for k, v in options.items() if k not in REGISTRY_OPTIONS})
    length = options.get("length", 0)
    if length:
        env = gym.wrappers.TimeLimit(env, max_episode_steps=int(length))
    return env


def episode_metrics(name: str) -> list:
    """Fresh episode metrics of the task `name`'s suite: callables on a finished episode's logs."""
    suite = find_suite(name)
    if not suite.episode_metrics:
        return []
    module_name, cls = suite.episode_metrics.split(":")
    return [getattr(importlib.import_module(module_name), cls)()]


register(Suite(
    name="pinpad",
    pattern=r"pinpad_(three|four|five|six|seven|eight)",
    factory="director.envs.pinpad:make",
    tasks=tuple(f"pinpad_{n}" for n in ("three", "four", "five", "six", "seven", "eight")),
    in_process=True,  # docs/benchmarks.md: 205,000 steps/s in process, 9,100 through 4 worker processes
))

# Suites with optional dependencies. Their modules import the heavy packages only
# inside `make`, so reading PATTERN / TASKS here is cheap.
register(Suite(
    name="dmc",
    pattern=importlib.import_module("director.envs.dmc").PATTERN,
    factory="director.envs.dmc:make",
    tasks=importlib.import_module("director.envs.dmc").TASKS,
    extra="dmc",
    modules=("dm_control", "mujoco"),
    system="`apt-get install -y libosmesa6 libosmesa6-dev libegl1 libgl1 libglfw3 libegl-dev` (headless GL)",
))

register(Suite(
    name="atari",
    pattern=importlib.import_module("director.envs.atari").PATTERN,
    factory="director.envs.atari:make",
    tasks=importlib.import_module("director.envs.atari").TASKS,
    extra="atari",
    modules=("ale_py", "cv2"),
))

register(Suite(
    name="crafter",
    pattern=r"crafter_(reward|noreward)",
    factory="director.envs.crafter:make",
    tasks=("crafter_reward", "crafter_noreward"),
    extra="crafter",
    modules=("crafter", "numba"),
    episode_metrics="director.envs.crafter:CrafterScore",
))

register(Suite(
    name="loconav",
    pattern=importlib.import_module("director.envs.loconav").PATTERN,
    factory="director.envs.loconav:make",
    tasks=importlib.import_module("director.envs.loconav").TASKS,
    extra="loconav",
    modules=("dm_control", "mujoco", "labmaze"),
    system="`apt-get install -y libosmesa6 libosmesa6-dev libegl1 libgl1 libglfw3 libegl-dev` (headless GL)",
))

# deepmind_lab has no pip package: the hint is how to build it.
register(Suite(
    name="dmlab",
    pattern=r"dmlab_\w+",
    factory="director.envs.dmlab:make",
    tasks=importlib.import_module("director.envs.dmlab").TASKS,
    modules=("deepmind_lab",),
    system=importlib.import_module("director.envs.dmlab").INSTALL_HINT,
))

register(Suite(
    name="gym",
    pattern=r"gym:.+",
    factory="director.envs.gym_env:make",
    tasks=("gym:CartPole-v1",),
))

# Envs of the Python API's `env_fn` (director.train(env_fn=...)); the name alone cannot build them.
register(Suite(
    name="custom",
    pattern=r"custom:.+",
    factory="director.envs.gym_env:make_custom",
    tasks=(),
))
