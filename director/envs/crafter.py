"""Crafter `crafter_reward` / `crafter_noreward` (docs/envs.md) and the Crafter score.

Observation {'image': uint8 [64, 64, 3]}, action Discrete(17), action repeat
must be 1. `terminated` = (info['discount'] == 0), i.e. the player died; the
10,000-step time-out is `truncated`. Every step's info carries `log_reward`
(the task reward of this step, also for `crafter_noreward`) and one
`log_achievement_<name>` per achievement (22) holding how often it was
unlocked so far this episode.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from director.envs.errors import EnvError
from director.envs.wrappers import image_space

TASKS = ("crafter_reward", "crafter_noreward")
ACHIEVEMENTS = (
    "collect_coal", "collect_diamond", "collect_drink", "collect_iron", "collect_sapling",
    "collect_stone", "collect_wood", "defeat_skeleton", "defeat_zombie", "eat_cow", "eat_plant",
    "make_iron_pickaxe", "make_iron_sword", "make_stone_pickaxe", "make_stone_sword",
    "make_wood_pickaxe", "make_wood_sword", "place_furnace", "place_plant", "place_stone",
    "place_table", "wake_up",
)


def crafter_score(success_rates: dict[str, float]) -> float:
    """The Crafter paper's score: exp(mean_i ln(1 + 100·s_i)) − 1, in percent.

    `success_rates` maps each achievement to the fraction s_i in [0, 1] of
    episodes in which it was unlocked at least once.
    """
    if not success_rates:
        raise ValueError("crafter_score needs at least one achievement success rate")
    rates = np.asarray(list(success_rates.values()), np.float64)
    if np.any((rates < 0) | (rates > 1)):
        raise ValueError(f"success rates must lie in [0, 1], got {success_rates}")
    return float(np.exp(np.mean(np.log1p(100.0 * rates))) - 1.0)


class CrafterScore:
    """The task's episode metric: `episode/crafter_score` over every episode finished so far.

    Called with a finished episode's log values {name: values [T]}; an achievement counts as
    unlocked in the episode when its `achievement_<name>` value was ever above 0.
    """

    def __init__(self):
        self.achievements: dict[str, int] = {}  # episodes in which each achievement was unlocked
        self.episodes = 0

    def __call__(self, logs: dict[str, np.ndarray]) -> dict[str, float]:
        achieved = {name: bool(values.max() > 0) for name, values in logs.items() if name.startswith("achievement_")}
        if not achieved:
            return {}
        self.episodes += 1
        for name, success in achieved.items():
            self.achievements[name] = self.achievements.get(name, 0) + int(success)
        return {"episode/crafter_score": crafter_score({k: v / self.episodes for k, v in self.achievements.items()})}

    def state_dict(self) -> dict:
        return {"achievements": dict(self.achievements), "episodes_with_achievements": self.episodes}

    def load_state_dict(self, state: dict) -> None:
        self.achievements = dict(state.get("achievements", {}))
        self.episodes = int(state.get("episodes_with_achievements", 0))


class Crafter(gym.Env):
    """Gymnasium view of `crafter.Env` with the info of the module docstring."""

    metadata = {"render_modes": ["rgb_array"]}
    render_mode = "rgb_array"

    def __init__(self, reward: bool = True, size=(64, 64), seed: int | None = None):
        import crafter

        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0] % (2**31 - 1))
        # crafter takes (width, height)
        self._env = crafter.Env(size=(int(size[1]), int(size[0])), reward=reward, seed=int(seed))
        self.observation_space = gym.spaces.Dict({"image": image_space(size, 3)})
        self.action_space = gym.spaces.Discrete(int(self._env.action_space.n))
        self._image = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:  # crafter derives each episode's world from (seed, episode index)
            self._env._seed, self._env._episode = int(seed), 0
        self._image = self._env.reset()
        info = {"log_reward": 0.0, **{f"log_achievement_{name}": 0.0 for name in ACHIEVEMENTS}}
        return {"image": self._image}, info

    def step(self, action):
        self._image, reward, done, raw = self._env.step(int(action))
        terminated = bool(raw["discount"] == 0)
        info = {"log_reward": float(raw["reward"])}
        info.update({f"log_achievement_{name}": float(raw["achievements"].get(name, 0))
                     for name in ACHIEVEMENTS})
        return {"image": self._image}, float(reward), terminated, bool(done and not terminated), info

    def render(self):
        return self._image


def make(task: str, size=(64, 64), repeat: int = 1, seed: int | None = None) -> gym.Env:
    """`crafter_reward` or `crafter_noreward` (the task reward is then only logged)."""
    if task not in TASKS:
        raise EnvError(f"unknown Crafter task '{task}'; known: {', '.join(TASKS)}")
    if int(repeat) != 1:
        raise EnvError(f"Crafter needs env.repeat 1, got {repeat}")
    return Crafter(reward=task == "crafter_reward", size=size, seed=seed)
