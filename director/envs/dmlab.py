"""DeepMind Lab levels `dmlab_<level>` (docs/envs.md).

RGB 64×64 image, the IMPALA 9-action set, action repeat `repeat` (4 in the
preset) done by the engine with the rewards summed, a seeded reset per episode
drawn from the env's RNG. DMLab-30 level names map to
`contributed/dmlab30/<level>`; any other name is passed to the engine as is.
Mode `train` maps a `_test` level to `_train`; mode `eval` maps `_train` to
`_test` and allows the held-out levels with a fixed mixer seed. With
`episodic` every episode end is terminal (is_terminal = is_last); without it
episode ends are truncations.

`deepmind_lab` has no PyPI package; it is imported only inside `make`.
"""

from __future__ import annotations

import importlib

import gymnasium as gym
import numpy as np

from director.envs.errors import EnvError
from director.envs.wrappers import image_space

DMLAB30 = (
    "rooms_collect_good_objects_train", "rooms_collect_good_objects_test",
    "rooms_exploit_deferred_effects_train", "rooms_exploit_deferred_effects_test",
    "rooms_select_nonmatching_object", "rooms_watermaze", "rooms_keys_doors_puzzle",
    "language_select_described_object", "language_select_located_object", "language_execute_random_task",
    "language_answer_quantitative_question", "lasertag_one_opponent_small", "lasertag_three_opponents_small",
    "lasertag_one_opponent_large", "lasertag_three_opponents_large", "natlab_fixed_large_map",
    "natlab_varying_map_regrowth", "natlab_varying_map_randomized", "skymaze_irreversible_path_hard",
    "skymaze_irreversible_path_varied", "psychlab_arbitrary_visuomotor_mapping",
    "psychlab_continuous_recognition", "psychlab_sequential_comparison", "psychlab_visual_search",
    "explore_object_locations_small", "explore_object_locations_large", "explore_obstructed_goals_small",
    "explore_obstructed_goals_large", "explore_goal_locations_small", "explore_goal_locations_large",
    "explore_object_rewards_few", "explore_object_rewards_many",
)
TASKS = tuple(f"dmlab_{level}" for level in DMLAB30)
PATTERN = r"dmlab_\w+"
EVAL_MIXER_SEED = 0x600D5EED

# The IMPALA action set: (look left/right pixels, look down/up, strafe left/right,
# move back/forward, fire, jump, crouch) per discrete action.
ACTION_NAMES = ("LOOK_LEFT_RIGHT_PIXELS_PER_FRAME", "LOOK_DOWN_UP_PIXELS_PER_FRAME", "STRAFE_LEFT_RIGHT",
                "MOVE_BACK_FORWARD", "FIRE", "JUMP", "CROUCH")
IMPALA_ACTIONS = (
    (0, 0, 0, 1, 0, 0, 0),     # forward
    (0, 0, 0, -1, 0, 0, 0),    # backward
    (0, 0, -1, 0, 0, 0, 0),    # strafe left
    (0, 0, 1, 0, 0, 0, 0),     # strafe right
    (-20, 0, 0, 0, 0, 0, 0),   # look left
    (20, 0, 0, 0, 0, 0, 0),    # look right
    (-20, 0, 0, 1, 0, 0, 0),   # look left + forward
    (20, 0, 0, 1, 0, 0, 0),    # look right + forward
    (0, 0, 0, 0, 1, 0, 0),     # fire
)

INSTALL_HINT = (
    "DeepMind Lab has no pip package: build it from source (the google-deepmind/lab repository, "
    "`bazel build -c opt //python/pip_package:build_pip_package`, then pip-install the wheel it writes) "
    "so that `import deepmind_lab` works in this Python")


def level_path(level: str, mode: str) -> str:
    """The engine's level name for `level` in `mode` ('train' or 'eval')."""
    if mode == "train" and level.endswith("_test"):
        level = level[: -len("_test")] + "_train"
    elif mode == "eval" and level.endswith("_train"):
        level = level[: -len("_train")] + "_test"
    return f"contributed/dmlab30/{level}" if level in DMLAB30 else level


class DMLab(gym.Env):
    """One level; observation {'image': uint8 [H, W, 3]}, action Discrete(9)."""

    metadata = {"render_modes": ["rgb_array"]}
    render_mode = "rgb_array"

    def __init__(self, lab_module, level: str, size=(64, 64), repeat: int = 4, episodic: bool = True,
                 seed: int | None = None, mode: str = "train"):
        if mode not in ("train", "eval"):
            raise EnvError(f"unknown DMLab mode '{mode}'; accepted: train, eval")
        if int(repeat) < 1:
            raise EnvError(f"DMLab action repeat must be >= 1, got {repeat}")
        height, width = int(size[0]), int(size[1])
        config = {"width": str(width), "height": str(height), "logLevel": "WARN"}
        if mode == "eval":
            config.update(allowHoldOutLevels="true", mixerSeed=str(EVAL_MIXER_SEED))
        self._lab = lab_module.Lab(level_path(level, mode), ["RGB_INTERLEAVED"], config=config)
        names = [spec["name"] for spec in self._lab.action_spec()]
        order = [ACTION_NAMES.index(name) for name in names]  # engine order -> our column
        self._actions = np.array([[action[i] for i in order] for action in IMPALA_ACTIONS], np.intc)
        self._repeat, self._episodic = int(repeat), bool(episodic)
        self._random = np.random.RandomState(None if seed is None else int(seed) % 2**32)  # as `reset(seed=)`
        self._image = np.zeros((height, width, 3), np.uint8)
        self.observation_space = gym.spaces.Dict({"image": image_space((height, width), 3)})
        self.action_space = gym.spaces.Discrete(len(IMPALA_ACTIONS))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._random.seed(int(seed) % 2**32)
        self._lab.reset(seed=int(self._random.randint(0, 2**31 - 1)))
        return {"image": self._observe()}, {}

    def step(self, action):
        reward = float(self._lab.step(self._actions[int(action)], num_steps=self._repeat))
        last = not self._lab.is_running()
        image = self._image if last else self._observe()  # no observations after the episode ended
        terminated = last and self._episodic
        return {"image": image}, reward, terminated, last and not terminated, {}

    def render(self):
        return self._image

    def close(self):
        self._lab.close()

    def _observe(self) -> np.ndarray:
        self._image = np.asarray(self._lab.observations()["RGB_INTERLEAVED"], np.uint8)
        return self._image


def make(task: str, size=(64, 64), repeat: int = 4, episodic: bool = True, seed: int | None = None,
         mode: str = "train") -> gym.Env:
    """`dmlab_<level>`; fails with build instructions when deepmind_lab is not importable."""
    try:
        lab_module = importlib.import_module("deepmind_lab")
    except ImportError:
        raise EnvError(f"task '{task}' needs the deepmind_lab module. {INSTALL_HINT}") from None
    return DMLab(lab_module, task[len("dmlab_"):], size, repeat, episodic, seed, mode)
