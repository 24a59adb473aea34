"""A stand-in for the `deepmind_lab` module, with the parts of its API that the adapter uses.

`Lab(level, observations, config, renderer, level_cache)`: `action_spec()` lists the 7 action
dimensions by name, `reset(episode, seed)`, `step(action, num_steps) -> reward` (np.intc [7]),
`is_running()`, `observations()` -> {'RGB_INTERLEAVED': uint8 [height, width, 3]}, `close()`.
Scripted behaviour: an episode lasts `EPISODE_FRAMES` engine frames; the reward of a step is
the sum over its frames of the MOVE_BACK_FORWARD value; the image is filled with the number of
frames played so far (mod 256). Every instance is appended to `INSTANCES` for inspection.
"""

import numpy as np

ACTION_NAMES = ("LOOK_LEFT_RIGHT_PIXELS_PER_FRAME", "LOOK_DOWN_UP_PIXELS_PER_FRAME", "STRAFE_LEFT_RIGHT",
                "MOVE_BACK_FORWARD", "FIRE", "JUMP", "CROUCH")
EPISODE_FRAMES = 40
INSTANCES = []


class Lab:
    action_names = ACTION_NAMES  # the engine's order of the action dimensions

    def __init__(self, level, observations, config=None, renderer="software", level_cache=None):
        if observations != ["RGB_INTERLEAVED"]:
            raise ValueError(f"unknown observations {observations}")
        self.level, self.config = level, dict(config or {})
        assert all(isinstance(value, str) for value in self.config.values()), "config values must be str"
        self.width, self.height = int(self.config["width"]), int(self.config["height"])
        self.resets, self.steps = [], []  # (episode, seed) per reset; (action, num_steps) per step
        self.frames, self.running = 0, False
        INSTANCES.append(self)

    def action_spec(self):
        return [{"name": name, "min": -1024, "max": 1024} for name in self.action_names]

    def reset(self, episode=-1, seed=None):
        self.resets.append((episode, seed))
        self.frames, self.running = 0, True

    def step(self, action, num_steps=1):
        if not self.running:
            raise RuntimeError("step() after the episode ended")
        action = np.asarray(action)
        assert action.dtype == np.intc and action.shape == (7,)
        self.steps.append((action.copy(), num_steps))
        played = min(num_steps, EPISODE_FRAMES - self.frames)
        self.frames += played
        self.running = self.frames < EPISODE_FRAMES
        return float(played * action[self.action_names.index("MOVE_BACK_FORWARD")])

    def is_running(self):
        return self.running

    def observations(self):
        if not self.running:
            raise RuntimeError("no observations after the episode ended")
        return {"RGB_INTERLEAVED": np.full((self.height, self.width, 3), self.frames % 256, np.uint8)}

    def close(self):
        self.running = False
