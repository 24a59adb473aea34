"""Pin Pad: visit the coloured pads of a grid world in a fixed order (docs/envs.md).

The world is 16 columns (x = 0..15) by 14 rows (y = 0..13) of cells, ringed by
walls. A task `pinpad_<n>` has n pads, labelled 1..n; walking onto (or standing
still on) a pad appends its label to a history of the last n pads, and when the
history reads 1, 2, ..., n the agent gets +10 and the floor turns green for 10
steps, after which the player is teleported and the history cleared.

Observations are `{'image': uint8 [64, 64, 3]}`: a 16 x 16 cell grid (image row
= y, column = x) upsampled 4x, whose bottom two cell rows are a status bar
showing the history. Frames are assembled from precomputed backgrounds, so a
step costs a copy and a few slice assignments.
"""

from __future__ import annotations

import collections
from typing import Any

import gymnasium as gym
import numpy as np

from director.envs.errors import EnvError

# One pad is a tuple of inclusive cell boxes (x_first, x_last, y_first, y_last);
# a layout lists its pads in label order 1..n, as the reference's layouts do.
Box = tuple[int, int, int, int]
Pad = tuple[Box, ...]

_SEVEN: tuple[Pad, ...] = (
    ((1, 3, 1, 2), (1, 2, 3, 3)),
    ((13, 14, 10, 10), (12, 14, 11, 12)),
    ((1, 2, 5, 8),),
    ((12, 14, 1, 2), (13, 14, 3, 3)),
    ((13, 14, 5, 8),),
    ((1, 2, 10, 10), (1, 3, 11, 12)),
    ((6, 9, 11, 12),),
)

LAYOUTS: dict[str, tuple[Pad, ...]] = {
    "three": (
        ((1, 4, 1, 4),),
        ((6, 9, 9, 12),),
        ((11, 14, 1, 4),),
    ),
    "four": (
        ((1, 4, 1, 4),),
        ((11, 14, 9, 12),),
        ((1, 4, 9, 12),),
        ((11, 14, 1, 4),),
    ),
    "five": (
        ((1, 3, 2, 5),),
        ((11, 14, 10, 12),),
        ((1, 3, 8, 11),),
        ((11, 14, 1, 3),),
        ((12, 14, 5, 8),),
    ),
    "six": (
        ((1, 3, 1, 3),),
        ((12, 14, 10, 12),),
        ((1, 2, 5, 8),),
        ((1, 3, 10, 12),),
        ((12, 14, 1, 3),),
        ((13, 14, 5, 8),),
    ),
    "seven": _SEVEN,
    "eight": _SEVEN + (((6, 9, 1, 2),),),
}

# Pad colours by label (index 0 unused).
PAD_COLORS = np.array([
    (0, 0, 0), (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0),
    (255, 0, 255), (0, 255, 255), (128, 0, 128), (0, 128, 128),
], np.uint8)
WHITE = (255, 255, 255)
GREEN_FLOOR = (223, 255, 223)     # floor colour while the countdown runs
GRAY = (192, 192, 192)            # walls and the status bar
BLACK = (0, 0, 0)                 # the player

WIDTH, HEIGHT = 16, 14            # cells of the world (x, y)
IMAGE_CELLS = 16                  # the image is 16 x 16 cells: the world plus a 2-row status bar
CELL = 4                          # pixels per cell side
STATUS_Y = 14                     # cell row of the history entries
WALL, FLOOR = -1, 0               # tile codes; pads are their label 1..n
COUNTDOWN = 10                    # steps of green floor after a reward
REWARD = 10.0

# Action -> (dx, dy): no-op, down (y+1), up (y-1), right (x+1), left (x-1).
MOVES = ((0, 0), (0, 1), (0, -1), (1, 0), (-1, 0))


def tint(color: np.ndarray) -> np.ndarray:
    """10% colour + 90% white, truncated to uint8 like the reference (229.5 -> 229)."""
    return ((10 * color.astype(np.float64) + 90 * 255) / 100).astype(np.uint8)


def build_tiles(pads: tuple[Pad, ...]) -> np.ndarray:
    """Tile codes int8 [HEIGHT, WIDTH] indexed [y, x]: WALL, FLOOR, or pad label."""
    tiles = np.full((HEIGHT, WIDTH), FLOOR, np.int8)
    tiles[[0, -1], :] = WALL
    tiles[:, [0, -1]] = WALL
    for label, boxes in enumerate(pads, start=1):
        for x0, x1, y0, y1 in boxes:
            tiles[y0:y1 + 1, x0:x1 + 1] = label
    return tiles


class PinPad(gym.Env):
    """The Pin Pad world for one layout.

    State, public so tests and tools can drive the env to known states:
      player:    (x, y) cell of the player; assigning it moves the player
                 without registering a pad.
      history:   deque of the last n pad labels entered.
      countdown: steps left of the green post-reward phase (0 when inactive).
      steps:     steps taken since reset.
      tiles:     int8 [14, 16] indexed [y, x]: -1 wall, 0 floor, k pad label.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, layout: str, length: int = 2000):
        if layout not in LAYOUTS:
            raise EnvError(f"unknown Pin Pad layout '{layout}'; known: {', '.join(LAYOUTS)}")
        if int(length) < 1:
            raise EnvError(f"Pin Pad episode length must be >= 1, got {length}")
        self.render_mode = "rgb_array"
        self.layout = layout
        self.length = int(length)
        self.num_pads = len(LAYOUTS[layout])
        self.target = tuple(range(1, self.num_pads + 1))        # 1 -> 2 -> ... -> n
        self.tiles = build_tiles(LAYOUTS[layout])
        self._tile_rows = self.tiles.tolist()                    # fast [y][x] lookups in step
        ys, xs = np.nonzero(self.tiles != WALL)
        self._free_cells = list(zip(xs.tolist(), ys.tolist()))  # spawn cells (x, y), pads included
        self._backgrounds = self._render_backgrounds()
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (IMAGE_CELLS * CELL, IMAGE_CELLS * CELL, 3), np.uint8),
        })
        self.action_space = gym.spaces.Discrete(len(MOVES))
        self.player: tuple[int, int] | None = None
        self.history: collections.deque[int] = collections.deque(maxlen=self.num_pads)
        self.countdown = 0
        self.steps = 0

    def _render_backgrounds(self) -> np.ndarray:
        """uint8 [2, n + 1, 64, 64, 3]: frame without player and history, by
        (countdown > 0, label of the pad drawn in full colour or 0 for none)."""
        n = self.num_pads
        cells = np.empty((2, n + 1, IMAGE_CELLS, IMAGE_CELLS, 3), np.uint8)  # [green, current, y, x, rgb]
        for green in (0, 1):
            for current in range(n + 1):
                grid = cells[green, current]
                grid[:HEIGHT] = GREEN_FLOOR if green else WHITE
                grid[:HEIGHT][self.tiles == WALL] = GRAY
                for label in range(1, n + 1):
                    color = PAD_COLORS[label]
                    grid[:HEIGHT][self.tiles == label] = color if label == current else tint(color)
                grid[HEIGHT:] = GRAY                            # status bar, rows y = 14, 15
        return cells.repeat(CELL, axis=2).repeat(CELL, axis=3)   # 4x nearest upsampling

    def render(self) -> np.ndarray:
        """The current frame, uint8 [64, 64, 3]."""
        if self.player is None:
            raise RuntimeError("PinPad has no state before reset(); call reset() first")
        x, y = self.player
        image = self._backgrounds[int(self.countdown > 0), max(self._tile_rows[y][x], 0)].copy()
        image[y * CELL:(y + 1) * CELL, x * CELL:(x + 1) * CELL] = BLACK
        row = slice(STATUS_Y * CELL, (STATUS_Y + 1) * CELL)
        for i, label in enumerate(self.history):                 # entry i at x = 2i + 1
            image[row, (2 * i + 1) * CELL:(2 * i + 2) * CELL] = PAD_COLORS[label]
        return image

    def _random_cell(self) -> tuple[int, int]:
        return self._free_cells[int(self.np_random.integers(len(self._free_cells)))]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.player = self._random_cell()     # uniform over non-wall cells, pads included
        self.history.clear()
        self.countdown = 0
        self.steps = 0
        return {"image": self.render()}, {}

    def step(self, action):
        if self.player is None:
            raise RuntimeError("PinPad.step() called before reset(); call reset() first")
        action = int(action)
        if not 0 <= action < len(MOVES):
            raise ValueError(f"Pin Pad action must be an integer in 0..{len(MOVES) - 1}, got {action}")
        # (a) countdown; teleport and clear the history when it runs out.
        if self.countdown:
            self.countdown -= 1
            if self.countdown == 0:
                self.player = self._random_cell()
                self.history.clear()
        # (b) move unless the target cell is a wall.
        dx, dy = MOVES[action]
        x, y = self.player[0] + dx, self.player[1] + dy
        tile = self._tile_rows[y][x]
        if tile != WALL:
            self.player = (x, y)
        # (c) register a pad unless it is the last entry already.
        if tile > 0 and (not self.history or self.history[-1] != tile):
            self.history.append(tile)
        # (d) reward on completing the sequence outside the countdown.
        reward = 0.0
        if self.countdown == 0 and tuple(self.history) == self.target:
            reward = REWARD
            self.countdown = COUNTDOWN
        # (e) episode length.
        self.steps += 1
        return {"image": self.render()}, reward, False, self.steps >= self.length, {}


def make(task: str, size=(64, 64), repeat: int = 1) -> PinPad:
    """Builds `pinpad_<layout>`.

    Pin Pad only renders 64 x 64 frames and has no action repeat, so `size` must be
    (64, 64) and `repeat` 1 (`length` is applied by the registry's TimeLimit, seeding
    goes through `reset(seed=...)`).
    """
    prefix, _, layout = task.partition("_")
    if prefix != "pinpad" or layout not in LAYOUTS:
        raise EnvError(f"unknown Pin Pad task '{task}'; known: {', '.join('pinpad_' + k for k in LAYOUTS)}")
    try:
        ok = tuple(int(s) for s in size) == (64, 64)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise EnvError(f"Pin Pad renders 64x64 images only; got env.size={size!r}, accepted: [64, 64]")
    if repeat != 1:
        raise EnvError(f"Pin Pad needs env.repeat=1; got env.repeat={repeat!r}")
    return PinPad(layout)
