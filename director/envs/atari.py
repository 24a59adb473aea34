"""Atari 2600 games `atari_<game>` through ale-py (docs/envs.md).

Full 18-action set, sticky actions with p = 0.25 (`sticky`), frame skip
`repeat` with the rewards summed and the image max-pooled over the last two
frames, 1–30 random no-ops at reset, optional grayscale (`gray`), area resize
to `size`, a cap of 108,000 emulator frames per episode. With `lives` a lost
life ends the episode as terminal at the frame that lost it (the next reset
restarts the game). Every episode end is terminal, the frame cap included
(is_terminal = is_last).
"""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np

from director.envs.errors import EnvError
from director.envs.wrappers import image_space, resize_image

# The 55 games of the paper's Atari benchmark (appendix K), as ale-py ROM ids.
GAMES = (
    "alien", "amidar", "assault", "asterix", "asteroids", "atlantis", "bank_heist", "battle_zone",
    "beam_rider", "berzerk", "bowling", "boxing", "breakout", "centipede", "chopper_command",
    "crazy_climber", "demon_attack", "double_dunk", "enduro", "fishing_derby", "freeway", "frostbite",
    "gopher", "gravitar", "hero", "ice_hockey", "jamesbond", "kangaroo", "krull", "kung_fu_master",
    "montezuma_revenge", "ms_pacman", "name_this_game", "phoenix", "pitfall", "pong", "private_eye",
    "qbert", "riverraid", "road_runner", "robotank", "seaquest", "skiing", "solaris", "space_invaders",
    "star_gunner", "tennis", "time_pilot", "tutankham", "up_n_down", "venture", "video_pinball",
    "wizard_of_wor", "yars_revenge", "zaxxon",
)
TASKS = tuple(f"atari_{game}" for game in GAMES)
PATTERN = r"atari_(?:{})".format("|".join(GAMES))
MAX_FRAMES = 108_000
STICKY_PROBABILITY = 0.25
MAX_NOOPS = 30


class Atari(gym.Env):
    """One game; observation {'image': uint8 [H, W, 1 or 3]}, action Discrete(18).

    The emulator runs with frame skip 1; this class repeats each action
    `repeat` frames and max-pools the last two. `noops` is the
    largest number of random no-op frames at reset (0 disables them).
    """

    metadata = {"render_modes": ["rgb_array"]}
    render_mode = "rgb_array"

    def __init__(self, game: str, size=(64, 64), repeat: int = 4, gray: bool = True, sticky: bool = True,
                 lives: bool = False, seed: int | None = None, noops: int = MAX_NOOPS):
        if int(repeat) < 1:
            raise EnvError(f"Atari frame skip (env.repeat) must be >= 1, got {repeat}")
        import ale_py

        self._ale_env = ale_py.AtariEnv(
            game=game, obs_type="grayscale" if gray else "rgb", frameskip=1,
            repeat_action_probability=STICKY_PROBABILITY if sticky else 0.0,
            full_action_space=True, max_num_frames_per_episode=MAX_FRAMES)
        self._ale = self._ale_env.ale
        self._size = (int(size[0]), int(size[1]))
        self._repeat, self._lives, self._noops = int(repeat), bool(lives), int(noops)
        self._seed = seed
        self._channels = 1 if gray else 3
        self.observation_space = gym.spaces.Dict({"image": image_space(self._size, self._channels)})
        self.action_space = gym.spaces.Discrete(int(self._ale_env.action_space.n))
        self._image = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = self._seed if seed is None else seed
        self._seed = None  # later resets continue the RNG streams
        super().reset(seed=seed)
        frame, _ = self._ale_env.reset(seed=None if seed is None else int(seed))
        while True:  # 1..noops random no-op frames; start again if the game ends during them
            for _ in range(int(self.np_random.integers(1, self._noops + 1)) if self._noops else 0):
                frame, _, terminated, truncated, _ = self._ale_env.step(0)
                if terminated or truncated:
                    break
            else:
                break
            frame, _ = self._ale_env.reset()
        self._last_lives = self._ale.lives()
        return {"image": self._pooled(frame, None)}, {}

    def step(self, action):
        reward, previous, frame, done = 0.0, None, None, False
        for _ in range(self._repeat):
            previous = frame
            frame, frame_reward, terminated, truncated, _ = self._ale_env.step(int(action))
            reward += float(frame_reward)
            lives = self._ale.lives()
            lost_life, self._last_lives = lives < self._last_lives, lives
            done = terminated or truncated or (self._lives and lost_life)
            if done:  # with `lives`, the frame that lost the life is the episode's last
                break
        # is_terminal = is_last (the 108k-frame cap counts as terminal)
        return {"image": self._pooled(frame, previous)}, reward, bool(done), False, {}

    def render(self):
        return self._image

    def close(self):
        self._ale_env.close()

    def _pooled(self, frame: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
        """Max over the last two frames [210, 160(, 3)], resized to [H, W, C]."""
        if previous is not None:
            frame = np.maximum(frame, previous)
        self._image = resize_image(frame, self._size)
        return self._image


def make(task: str, size=(64, 64), repeat: int = 4, gray: bool = True, sticky: bool = True,
         lives: bool = False, seed: int | None = None) -> gym.Env:
    """`atari_<game>` for one of the 55 games of GAMES."""
    match = re.fullmatch(PATTERN, task)
    if not match:
        raise EnvError(f"unknown Atari task '{task}'; known: {', '.join(TASKS)}")
    return Atari(task[len("atari_"):], size, repeat, gray, sticky, lives, seed)
