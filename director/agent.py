"""The agent interface shared by the random, Dreamer and Director agents.

    policy(obs, state, mode) -> (outputs, state)
        obs: dict of numpy arrays [N, ...] (the driver's latest observations of
        N envs, with `is_first` marking episode starts); outputs['action'] is
        [N, A] (one-hot rows for discrete spaces, [-1, 1] for boxes); other
        outputs are `log_*` arrays for visualisation (e.g. `log_goal` images).
        mode: 'train' (sample), 'eval' (mode actions).
    train(batch) -> metrics        batch: dict of numpy arrays [B, T, ...]
    report(batch) -> metrics       scalars, images [H, W, C] and videos [T, H, W, C]
    state_dict() / load_state_dict(state)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from director.run.driver import ActionSpace

AGENTS = ("director", "dreamer", "random")


class RandomAgent:
    """Uniform random actions; fills the replay and is the floor of every curve."""

    def __init__(self, act_space: ActionSpace, seed: int = 0):
        self.act_space = act_space
        self.rng = np.random.default_rng(seed)

    def policy(self, obs: dict[str, np.ndarray], state: Any = None, mode: str = "train"):
        n = len(obs["is_first"])
        return {"action": self.act_space.sample(n, self.rng)}, state

    def train(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        return {}

    def report(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]


def make_agent(config, obs_space, act_space: ActionSpace):
    """Builds the agent named by `config.agent`."""
    name = config.agent
    if name == "random":
        return RandomAgent(act_space, config.seed)
    if name == "dreamer":
        from director.dreamer import Dreamer
        return Dreamer(config, obs_space, act_space)
    if name == "director":
        from director.hierarchy import Director
        return Director(config, obs_space, act_space)
    raise ValueError(f"unknown agent '{name}'; known: {', '.join(AGENTS)}")
