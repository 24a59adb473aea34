"""Tiny environments for the fast learning tests (tests/test_learning.py).

They speak the Gymnasium API with `{'image': uint8 [S, S, 3]}` observations like the project's envs.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

SIZE = 16  # image side; the learning tests use 2-layer CNNs that fit it
COLOURS = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]], np.uint8)


class ColourBandit(gym.Env):
    """Each step shows one of `n` uniformly drawn colours; action k earns reward 1 (given with the next
    observation) when it names the colour shown. Episodes last `length` observations (truncated, never
    terminal), so the best return is length − 1 and a random policy earns (length − 1)/n."""

    def __init__(self, n: int = 2, length: int = 16):
        self.n, self.length = n, length
        self.observation_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)})
        self.action_space = gym.spaces.Discrete(n)
        self.colour, self.t = 0, 0

    def _obs(self):
        return {"image": np.broadcast_to(COLOURS[self.colour], (SIZE, SIZE, 3)).copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.colour = 0, int(self.np_random.integers(self.n))
        return self._obs(), {}

    def step(self, action):
        reward = float(int(action) == self.colour)
        self.t += 1
        self.colour = int(self.np_random.integers(self.n))
        return self._obs(), reward, False, self.t >= self.length - 1, {}


MOVES = ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1))  # stay, right, left, down, up


class GridModel(nn.Module):
    """Exact latent dynamics of a `width` × `height` grid, standing in for a trained world model in
    imagination: a cell (x, y) is the state {deter: one-hot x ⊕ one-hot y, stoch: the same two
    one-hots [2, max(width, height)]}; `img_step` applies one of the 5 `MOVES` (clamped at the borders);
    `predict` gives continue 1 everywhere and reward 1 on `reward_cell`."""

    def __init__(self, width: int, height: int, reward_cell: tuple[int, int] | None = None):
        super().__init__()
        self.width, self.height, self.classes = width, height, max(width, height)
        self.rssm = self  # imagination calls model.rssm.img_step
        self.reward_cell = reward_cell
        self.register_buffer("moves", torch.tensor(MOVES))

    def state(self, xy: torch.Tensor) -> dict[str, torch.Tensor]:
        """Cells [..., 2] (int) -> model states."""
        stoch = F.one_hot(xy, self.classes).float()  # [..., 2, C]
        return {"deter": stoch.flatten(-2), "stoch": stoch, "logit": torch.zeros_like(stoch)}

    def cell(self, state: dict[str, torch.Tensor]) -> torch.Tensor:
        return state["stoch"].argmax(-1)

    def img_step(self, prev, action, sample: bool = True):
        xy = self.cell(prev) + self.moves[action.argmax(-1)]
        limit = torch.tensor([self.width - 1, self.height - 1])
        return self.state(torch.minimum(xy.clamp(min=0), limit))

    def predict(self, states, head: str) -> torch.Tensor:
        lead = states["deter"].shape[:-1]
        if head == "cont" or self.reward_cell is None:
            return torch.ones(lead) if head == "cont" else torch.zeros(lead)
        return (self.cell(states) == torch.tensor(self.reward_cell)).all(-1).float()
