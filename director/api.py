"""The Python API: train from a script or notebook, load a trained agent, act with it and evaluate it.

    import director
    logdir = director.train("pinpad_three", steps=20000)        # the same files as `director train`
    agent = director.load(logdir)
    action, state = agent.act(obs)                              # obs: what the env's reset/step returned
    action, state = agent.act(obs, state)
    summary = agent.evaluate(episodes=10)

docs/api.md describes every argument; docs/custom_envs.md shows `env_fn`.
"""

from __future__ import annotations

import pathlib
import pickle
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from director import config as cfg


def train(task: str | None = None, *, steps: int | None = None, agent: str | None = None,
          configs: Iterable[str] | None = None, config: str | pathlib.Path | Mapping | None = None,
          overrides: Mapping[str, Any] | None = None, logdir: str | pathlib.Path | None = None,
          env_fn: Callable[[], gym.Env] | None = None) -> pathlib.Path:
    """Trains an agent (or continues the run in an existing `logdir`) and returns its logdir.

    Args:
      task: a task name as for `director train --task` (`pinpad_three`, `gym:CartPole-v1`, ...).
      steps: the budget in env steps (`train.steps`).
      agent: `director`, `dreamer` or `random`.
      configs: presets applied in order; None: the presets that suit the device (`small` on a CPU).
      config: a YAML file, or a mapping, of config values applied after the presets.
      overrides: {dotted key or regex: value}, applied last (`{"rssm.deter": 512}`).
      logdir: the run's folder; None: `logdir/<agent>_<task>`.
      env_fn: a function without arguments that returns a Gymnasium env, used instead of `task`'s
        registry; its observations and actions are adapted like those of `gym:` tasks. It runs in
        env worker processes when it can be pickled (a module-level function), else in this process.

    Writes what `director train` writes: config.yaml, checkpoints, metrics.jsonl, TensorBoard events.
    """
    from director.run import build, resolve
    values: dict[str, Any] = dict(overrides or {})
    values.update({key: value for key, value in
                   (("task", task), ("train.steps", steps), ("agent", agent), ("logdir", logdir)) if value is not None})
    if "logdir" in values:
        values["logdir"] = str(values["logdir"])
    if env_fn is not None:
        values.setdefault("task", f"custom:{resolve.safe_name(getattr(env_fn, '__name__', 'env'))}")
        if not _picklable(env_fn):
            values["env.parallel"] = "none"
    files = [] if config is None else [config]
    run_config, run_logdir = resolve.resolve_run(configs or (), values, files)
    _check_env_fn(run_config, env_fn)
    print(f"[train] agent {run_config.agent}, task {run_config.task}, logdir {run_logdir}")
    build.train(run_config, env_fn=env_fn)  # writes config.yaml once the run is built
    return run_logdir


def load(logdir: str | pathlib.Path, checkpoint: str | pathlib.Path | None = None, device: str = "auto",
         env_fn: Callable[[], gym.Env] | None = None) -> TrainedAgent:
    """The agent of a run, with the weights of its newest checkpoint (or `checkpoint`), on `device`.

    `env_fn` is needed for a run trained with one: it tells the agent the env's raw spaces.
    """
    from director.run.build import resolve_device
    from director.run.evaluate import run_config
    torch_device = resolve_device(device)
    logdir, checkpoint = pathlib.Path(logdir), pathlib.Path(checkpoint) if checkpoint else None
    config = run_config(logdir, checkpoint).update({"device": str(torch_device)}, source="director.load")
    _check_env_fn(config, env_fn)
    return TrainedAgent(config, logdir, checkpoint, torch_device, env_fn)


def _check_env_fn(config: cfg.Config, env_fn) -> None:
    """An `env_fn` builds the env of a `custom:` task only (docs/custom_envs.md); with another task the registry
    builds it, and the env_fn would reach that suite's maker as an option it does not take."""
    if env_fn is not None and not config.task.startswith("custom:"):
        raise cfg.ConfigError(f"env_fn builds the env of a custom: task, and this run's task is '{config.task}', "
                              "which director builds itself; pass either a task or an env_fn")


def reads_reward(config: cfg.Config) -> bool:
    """Whether the agent of `config` encodes the reward with the observation (an `encoder.mlp_keys` that matches
    `reward`, such as the `dmc_proprio` preset's `.*`; algorithm.md §1.2)."""
    from director.world_model import select_keys
    encoded = select_keys({"reward": ()}, config.encoder.cnn_keys, config.encoder.mlp_keys, (0,))[1]
    return config.agent != "random" and "reward" in encoded


class TrainedAgent:
    """A trained agent that acts on the observations of its env, one env at a time.

    Attributes: `config` (the run's config), `step` (the env step of the checkpoint), `checkpoint`
    (its path), `observation_space` and `action_space` of the env as the agent sees it (the latter a
    `director.spaces.ActionSpace`, whose `space` is the Gymnasium space), `repeat` (for how
    many steps of the env that `act` works on each action is held: the run's `env.repeat` for `gym:` and
    `custom:` tasks, 1 for the built-in suites, whose `make_env` repeats inside), and `agent`, the
    Director, Dreamer or random agent itself.
    """

    def __init__(self, config: cfg.Config, logdir: pathlib.Path, checkpoint: pathlib.Path | None, device,
                 env_fn: Callable[[], gym.Env] | None = None):
        from director.run.build import make_agent
        from director.run.evaluate import load_weights
        from director.spaces import ActionSpace
        self.config, self.env_fn = config, env_fn
        self.observation_space, action_space, self._observation, self._action = _conversions(config, env_fn)
        self.action_space = ActionSpace(action_space)
        self.agent = make_agent(config, self.observation_space, self.action_space, device)
        # The newest usable checkpoint (or `checkpoint`); nothing in the logdir is changed.
        self.checkpoint, state = load_weights(self.agent, logdir, checkpoint, device, set_aside=False)
        self.step = int(state.get("step", 0))
        self.repeat = int(config.env.repeat) if config.task.startswith(("gym:", "custom:")) else 1
        self.reads_reward = reads_reward(config)

    def act(self, obs: Any, state: Any = None, reward: float | None = None,
            deterministic: bool = True) -> tuple[Any, Any]:
        """(action for the env, the agent's next state) for one observation of the env.

        Pass `state=None` at the first step of every episode and the returned state afterwards;
        `reward` is the reward that came with `obs` (0 at an episode's first step). Only an agent whose
        encoder reads the reward (`reads_reward`: its `encoder.mlp_keys` match `reward`, as `.*` of the
        `dmc_proprio` preset does) needs it, and then after the first step it must be given.
        `deterministic` takes the policy's mode (as `director eval`); False samples (as in training).
        """
        if reward is None:
            if self.reads_reward and state is not None:
                raise ValueError("this agent's encoder reads the reward (its encoder.mlp_keys match 'reward'): "
                                 "pass the reward that came with obs, agent.act(obs, state, reward=reward)")
            reward = 0.0
        observation = self._observation(obs)
        batch = {key: np.asarray(value)[None] for key, value in observation.items()}
        batch.update(reward=np.asarray([reward], np.float32), is_first=np.asarray([state is None]),
                     is_last=np.zeros(1, bool), is_terminal=np.zeros(1, bool))
        outputs, state = self.agent.policy(batch, state, "eval" if deterministic else "train")
        return self._action(self.action_space.to_env(outputs["action"][0])), state

    def evaluate(self, episodes: int = 10, seed: int | None = None) -> dict[str, Any]:
        """Runs `episodes` episodes in fresh envs with mode actions; {returns, lengths, mean, std}.

        `seed` (default: the run's seed + 1) seeds the envs and the policy's sampling: the same episodes as
        `director eval --seed` plays.
        """
        from director.run.build import make_driver
        from director.run.evaluate import run_episodes, split_quota
        seed = self.config.seed + 1 if seed is None else seed
        config = self.config.update({"env.parallel": "none", "seed": seed}, source="evaluate")
        quotas = split_quota(episodes, config.env.amount)  # ValueError for a count it cannot play, before any env
        driver = make_driver(config, amount=len([q for q in quotas if q]), env_fn=self.env_fn)
        try:
            played = run_episodes(self.agent, driver, episodes, None, seed)
        finally:
            driver.close()
        returns = [episode["return"] for episode in played]
        return {"returns": returns, "lengths": [episode["length"] for episode in played],
                "mean": float(np.mean(returns)), "std": float(np.std(returns))}


def _conversions(config: cfg.Config, env_fn):
    """(observation space, action space, observation(raw) -> agent's, action(agent's) -> env's) of a run's env.

    `gym:` and `custom:` tasks take the observations and actions of the user's own Gymnasium env;
    the other suites those of `director.envs.make_env(task)`.
    """
    from director.envs import gym_env, make_env
    from director.run.build import env_options
    if config.task.startswith(("gym:", "custom:")):
        if config.task.startswith("gym:"):
            raw = gym_env.make_raw(config.task)
        elif env_fn is None:
            raise gym_env.EnvError(f"task '{config.task}' was trained with an env_fn; pass it again: "
                                   f"director.load(logdir, env_fn=...)")
        else:
            raw = env_fn()
        adapter = gym_env.Adapter(raw.observation_space, raw.action_space, tuple(config.env.size))
        raw.close()
        return adapter.observation_space, adapter.action_space, adapter.observation, adapter.action
    env = make_env(config.task, **env_options(config))
    spaces = env.observation_space, env.action_space
    env.close()
    return (*spaces, lambda obs: obs, lambda action: action)


def _picklable(function) -> bool:
    """Whether env worker processes can receive `function` (a notebook's own functions they cannot import)."""
    main = sys.modules.get("__main__")
    if getattr(function, "__module__", None) == "__main__" and not hasattr(main, "__file__"):
        return False
    try:
        pickle.dumps(function)
    except (pickle.PicklingError, AttributeError, TypeError):
        return False
    return True
