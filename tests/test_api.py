"""The Python API (director/api.py): train -> load -> act on the env's own observations -> evaluate."""

import json
import types

import gymnasium as gym
import numpy as np
import pytest
import torch

import director
from director.envs import EnvError

FAST = {"env.amount": 1, "train.train_fill": 150, "train.eval_fill": 0, "replay.chunk": 8}


def test_train_writes_the_cli_files_and_load_acts_like_the_agents_policy(tmp_path):
    logdir = director.train("gym:CartPole-v1", steps=250, configs=["debug"], overrides=FAST,
                            logdir=tmp_path / "run", agent="dreamer")
    assert logdir == tmp_path / "run"
    for name in ("config.yaml", "metrics.jsonl"):
        assert (logdir / name).exists()
    assert sorted(p.name for p in (logdir / "checkpoints").iterdir())[-1] == "ckpt_000000000250.pt"
    records = [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["step"] == 250 and records[-1]["train/updates"] > 0

    agent = director.load(logdir)
    assert agent.step == 250 and agent.config.agent == "dreamer" and agent.config.replay.chunk == 8
    assert agent.repeat == 1
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=0)
    action, state = agent.act(obs)  # a raw CartPole observation: float64 [4]
    assert env.action_space.contains(action) and not agent.reads_reward
    # The same as the agent's own policy on the adapted batch (mode actions, a fresh episode).
    batch = {"vector": obs.astype(np.float32)[None], "reward": np.zeros(1, np.float32),
             "is_first": np.ones(1, bool), "is_last": np.zeros(1, bool), "is_terminal": np.zeros(1, bool)}
    outputs, _ = agent.agent.policy(batch, None, "eval")
    assert action == int(np.argmax(outputs["action"][0]))
    total, done = 0.0, False
    while not done:  # a whole episode through act with the carried state
        obs, reward, terminated, truncated, _ = env.step(action)
        total, done = total + reward, terminated or truncated
        action, state = agent.act(obs, state, reward=reward)
    assert total >= 1
    summary = agent.evaluate(episodes=2)
    assert len(summary["returns"]) == 2 and summary["mean"] == pytest.approx(np.mean(summary["returns"]))
    assert all(length >= 1 for length in summary["lengths"])
    agent.reads_reward = True  # as an agent whose encoder reads the reward: after the first step it needs it
    first_action, state = agent.act(obs)
    with pytest.raises(ValueError, match="encoder reads the reward"):
        agent.act(obs, state)
    agent.act(obs, state, reward=1.0)


def test_which_configs_encode_the_reward():
    from director import config as cfg
    from director.api import reads_reward
    assert reads_reward(cfg.build(["dmc_proprio"]))
    assert not reads_reward(cfg.build(["dmc_proprio"], {"agent": "random"}))
    assert not reads_reward(cfg.build(["pinpad"])) and not reads_reward(cfg.build([]))  # `auto`: not the reward


class Shuttle(gym.Env):
    """A Box action in [0, 4]: the reward is the action's first coordinate; episodes of 12 steps."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)
        self.action_space = gym.spaces.Box(0.0, 4.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros((16, 16, 3), np.uint8), {}

    def step(self, action):
        self.t += 1
        return np.full((16, 16, 3), self.t, np.uint8), float(action[0]), False, self.t >= 12, {}


def test_an_env_fn_trains_in_process_when_it_cannot_be_pickled_and_load_needs_it_again(tmp_path):
    make = lambda: Shuttle()  # noqa: E731 - a lambda cannot be pickled for worker processes
    logdir = director.train(env_fn=make, steps=200, configs=["debug"], logdir=tmp_path / "run",
                            overrides={**FAST, "env.size": [16, 16], "env.parallel": "process", "env.repeat": 2,
                                       "replay.chunk": 6, "encoder.cnn_kernels": [4, 4], "decoder.cnn_kernels": [6, 6]})
    agent = director.load(logdir, env_fn=make)
    torch.manual_seed(0)  # the manager samples its goals also in eval mode
    assert agent.config.task == "custom:lambda" and agent.config.env.parallel == "none"
    assert set(agent.observation_space) == {"image"}
    image = np.zeros((16, 16, 3), np.uint8)
    action, state = agent.act(image)
    batch = {"image": image[None], "reward": np.zeros(1, np.float32), "is_first": np.ones(1, bool),
             "is_last": np.zeros(1, bool), "is_terminal": np.zeros(1, bool)}
    torch.manual_seed(0)
    outputs, _ = agent.agent.policy(batch, None, "eval")
    # The agent's [-1, 1] action mapped onto the env's own bounds [0, 4] (unclipped, as in training).
    np.testing.assert_allclose(action, (outputs["action"][0] + 1) / 2 * 4, rtol=1e-5, atol=1e-5)
    assert agent.repeat == 2  # each action for 2 steps of the raw env, as in training and `evaluate`
    assert agent.evaluate(episodes=1)["lengths"] == [6]
    with pytest.raises(EnvError, match="trained with an env_fn; pass it again"):
        director.load(logdir)


def test_load_of_a_run_without_checkpoints_says_how_to_name_one(tmp_path):
    from director.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match=r"no checkpoint in .*`checkpoint=` of director.load"):
        director.load(tmp_path)


@pytest.mark.parametrize("episodes", [0, -1, 2.5])
def test_evaluate_refuses_a_count_of_episodes_it_cannot_play(episodes):
    # Before any env is built: -1 played no episode and waited for ever, 0 returned a NaN mean.
    with pytest.raises(ValueError, match="episodes must be an integer >= 1"):
        from director import config as cfg
        unbuilt = types.SimpleNamespace(config=cfg.defaults(), env_fn=None, agent=None)  # no env, no agent
        director.TrainedAgent.evaluate(unbuilt, episodes=episodes)


def test_an_env_fn_with_a_task_of_the_registry_is_refused_before_any_work(tmp_path):
    # It reached the suite's maker as an option the maker does not take ("takes no env option env_fn").
    from director import config as cfg
    from director.config import ConfigError

    with pytest.raises(ConfigError, match="env_fn builds the env of a custom: task.*'pinpad_three'"):
        director.train("pinpad_three", env_fn=Shuttle, steps=100, configs=["debug"], logdir=tmp_path / "run")
    assert not (tmp_path / "run").exists()
    config = cfg.build(["debug"], {"task": "gym:CartPole-v1", "logdir": str(tmp_path / "gym")})
    config.save(tmp_path / "gym" / "config.yaml")
    with pytest.raises(ConfigError, match="'gym:CartPole-v1', which director builds itself"):
        director.load(tmp_path / "gym", env_fn=Shuttle)  # act ignored it, evaluate failed on it
