"""The Agent interface (director/agent.py): what the random agent, Dreamer and Director have in common."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from director import config as cfg
from director.agent import REWARD_TRANSFORMS, Agent, RandomAgent
from director.dists import symlog
from director.run.build import make_agent
from director.spaces import ActionSpace

IMAGE = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)})
DISCRETE = ActionSpace(gym.spaces.Discrete(5))
TINY = {"rssm.deter": 32, "task": "pinpad_three"}


def build(agent, **overrides):
    torch.manual_seed(0)
    config = cfg.build(["pinpad", "debug"], {**TINY, "agent": agent, **overrides})
    return make_agent(config, IMAGE, DISCRETE, torch.device("cpu"))


def batch(b=2, t=6, seed=0):
    rng = np.random.default_rng(seed)
    out = {"image": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
           "action": DISCRETE.sample(b * t, rng).reshape(b, t, 5),
           "reward": rng.normal(size=(b, t)).astype(np.float32) * 3,
           "is_first": np.zeros((b, t), bool), "is_last": np.zeros((b, t), bool),
           "is_terminal": np.zeros((b, t), bool)}
    out["is_first"][:, 0] = True
    return out


def obs(n=3, first=True):
    data = {k: v[:, 0] for k, v in batch(b=n).items() if k != "action"}
    data["is_first"] = np.full(n, first)
    return data


@pytest.mark.parametrize("name", cfg.AGENTS)
def test_every_agent_implements_the_interface(name):
    agent = build(name)
    assert isinstance(agent, Agent)
    outputs, state = agent.policy(obs(), None, "train")
    assert outputs["action"].shape == (3, 5) and outputs["action"].dtype == np.float32
    np.testing.assert_array_equal(outputs["action"].sum(-1), np.ones(3))
    outputs, state = agent.policy(obs(first=False), state, "eval")
    assert outputs["action"].shape == (3, 5)
    metrics = agent.update(batch())
    assert isinstance(metrics, dict) and isinstance(agent.report(batch()), dict)
    state_dict = agent.state_dict()
    agent.load_state_dict(state_dict)
    if name == "random":
        assert agent.optimizers() == {} and metrics == {}
    else:
        assert agent.optimizers() and all(opt.steps == 1 for opt in agent.optimizers().values())


def test_the_agents_table_matches_the_accepted_names():
    assert {type(build(name)).__name__ for name in cfg.AGENTS} == {"Director", "Dreamer", "RandomAgent"}
    with pytest.raises(cfg.ConfigError, match="known: director, dreamer, random"):
        make_agent(cfg.Config({"agent": "ppo"}), IMAGE, DISCRETE, torch.device("cpu"))


def test_networks_are_modules_the_agent_owns():
    agent = build("director")
    assert not hasattr(agent, "train")  # an update is `update`; `nn.Module.train(mode)` is the networks'
    assert set(agent.nets) == {"wm", "goal_ae", "manager", "worker"}
    assert agent.nets["wm"] is agent.wm and agent.nets["worker"] is agent.worker
    agent.nets.train(False)
    assert not any(m.training for m in agent.nets.modules())
    agent.nets.train(True)
    assert all(m.training for m in agent.nets.modules())
    # The checkpoint's module keys are the networks' paths, as the optimisers' names are.
    assert set(agent.state_dict()["modules"]) == set(agent.nets.state_dict())
    assert set(agent.optimizers()) == {"wm", "goal_ae", "manager", "manager.critics.extr",
                                       "manager.critics.expl", "worker", "worker.critics.goal"}


def test_policy_state_is_a_dict_and_the_older_tuple_still_works():
    agent = build("dreamer")
    torch.manual_seed(1)
    out, state = agent.policy(obs())
    assert set(state) == {"latent", "action", "carry"}
    torch.testing.assert_close(state["action"], torch.as_tensor(out["action"]))
    torch.manual_seed(2)
    out_dict, _ = agent.policy(obs(first=False), state)
    torch.manual_seed(2)
    out_tuple, _ = agent.policy(obs(first=False), (state["latent"], state["action"], state["carry"]))
    np.testing.assert_array_equal(out_dict["action"], out_tuple["action"])


def test_random_agent_state_round_trip_repeats_its_actions():
    agent = RandomAgent(DISCRETE, seed=3)
    state = agent.state_dict()
    first = agent.policy(obs())[0]["action"]
    other = RandomAgent(DISCRETE, seed=4)
    other.load_state_dict(state)
    np.testing.assert_array_equal(other.policy(obs())[0]["action"], first)


@pytest.mark.parametrize("name", ["off", "sign", "tanh", "symlog"])
def test_reward_transform_applies_to_batches_and_observations(name):
    agent = build("dreamer", transform_rewards=name)
    data = batch()
    expected = {"off": lambda r: r, "sign": torch.sign, "tanh": torch.tanh, "symlog": symlog}[name]
    reward = torch.as_tensor(data["reward"])
    torch.testing.assert_close(agent.preprocess(data)["reward"], expected(reward))
    torch.testing.assert_close(agent.preprocess(obs())["reward"], expected(torch.as_tensor(obs()["reward"])))
    assert set(REWARD_TRANSFORMS) == set(cfg.REWARD_TRANSFORMS)


def test_unknown_reward_transform_fails_before_any_work():
    with pytest.raises(cfg.ConfigError, match="transform_rewards.*off, sign, tanh, symlog"):
        cfg.check_values(cfg.build(["pinpad", "debug"], {"transform_rewards": "clip"}))
