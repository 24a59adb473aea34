"""The agent's view of an env's action space, shared by the agents and the driver that steps the envs."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class ActionSpace:
    """One-hot vectors [A] for a Discrete(A) space, or vectors in [-1, 1]^A for a 1-D Box."""

    def __init__(self, space: gym.Space):
        if isinstance(space, gym.spaces.Discrete):
            self.discrete, self.shape = True, (int(space.n),)
        elif isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
            self.discrete, self.shape = False, tuple(space.shape)
        else:
            raise ValueError(f"unsupported action space {space}; accepted: Discrete, 1-D Box")
        self.space = space

    def to_env(self, action: np.ndarray) -> Any:
        """One agent action [A] -> what env.step takes."""
        if self.discrete:
            return int(np.argmax(action))
        return np.asarray(action, dtype=self.space.dtype)

    def zeros(self, n: int) -> np.ndarray:
        return np.zeros((n, *self.shape), np.float32)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Uniformly random agent actions [n, A]."""
        if self.discrete:
            return np.eye(self.shape[0], dtype=np.float32)[rng.integers(0, self.shape[0], n)]
        return rng.uniform(-1, 1, (n, *self.shape)).astype(np.float32)
