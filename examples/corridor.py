"""A custom Gymnasium env for director: walk right along a corridor to reach its end.

Observations are a small vector [position, steps left]; actions are Discrete(2): 0 left, 1 right.
The env registers itself as `Corridor-v0` when imported, so all three ways work (docs/custom_envs.md):

    director train --task gym:corridor:Corridor-v0 --replay.chunk 16 --steps 20000   # from this folder
    python examples/train_corridor.py                                                # env_fn, Python API
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class Corridor(gym.Env):
    """Position 0..length; reward 1 at the end (the episode then ends), -0.01 per step before it."""

    metadata = {"render_modes": []}

    def __init__(self, length: int = 8, max_steps: int = 32):
        self.length, self.max_steps = length, max_steps
        self.observation_space = gym.spaces.Box(0.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.position = self.steps = 0

    def _obs(self) -> np.ndarray:
        return np.asarray([self.position / self.length, 1 - self.steps / self.max_steps], np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.position = int(self.np_random.integers(0, self.length // 2))
        self.steps = 0
        return self._obs(), {}

    def step(self, action):
        self.position = int(np.clip(self.position + (1 if int(action) == 1 else -1), 0, self.length))
        self.steps += 1
        reached = self.position == self.length
        reward = 1.0 if reached else -0.01
        return self._obs(), reward, reached, self.steps >= self.max_steps, {}


gym.register("Corridor-v0", entry_point=Corridor)
