"""Pieces shared by the environment suites (docs/envs.md).

- `ActionRepeat`: repeats an action and sums the rewards.
- `NormalizeAction`: a Box action space with finite bounds seen as [-1, 1].
- `DictObservation`: Box or Dict observations as the registry's Dict layout.
- `SeedFirstReset`: the `seed` option applied at the first reset.
- `DmEnvAdapter`: a `dm_env` environment (dm_control) as a Gymnasium env.
- `resize_image`, `as_vector`, `image_space`, `vector_space`: small helpers.

Layouts: images are uint8 `[H, W, C]` (C = 1 for grayscale); vectors are
float32 `[n]` (scalars become `[1]`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from director.envs.errors import EnvError


def image_space(size: tuple[int, int], channels: int) -> gym.spaces.Box:
    """uint8 images [H, W, C] for `size` = (H, W)."""
    return gym.spaces.Box(0, 255, (int(size[0]), int(size[1]), int(channels)), np.uint8)


def vector_space(n: int) -> gym.spaces.Box:
    """Unbounded float32 vectors [n]."""
    return gym.spaces.Box(-np.inf, np.inf, (int(n),), np.float32)


def as_vector(value: Any) -> np.ndarray:
    """Any array or scalar flattened to float32 [n] (a scalar becomes [1])."""
    return np.asarray(value, np.float32).reshape(-1)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 [h, w] or [h, w, C] -> uint8 [H, W, C] with area interpolation.

    Uses OpenCV's INTER_AREA when OpenCV is installed and Pillow's BOX filter
    (the same box average) otherwise. Returns the input (with a channel axis)
    when it already has the requested size.
    """
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[:, :, None]
    height, width = int(size[0]), int(size[1])
    if image.shape[:2] == (height, width):
        return image
    try:
        import cv2
    except ImportError:
        cv2 = None
    if cv2 is not None:
        resized = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    else:
        from PIL import Image
        channels = [Image.fromarray(image[:, :, c]).resize((width, height), Image.BOX)
                    for c in range(image.shape[2])]
        resized = np.stack([np.asarray(c) for c in channels], -1)
    return resized.reshape(height, width, image.shape[2])


class ActionRepeat(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Repeats each action `repeat` times, summing the rewards; stops early at an episode end.

    The observation and info are those of the last inner step.
    """

    def __init__(self, env: gym.Env, repeat: int):
        gym.utils.RecordConstructorArgs.__init__(self, repeat=repeat)
        super().__init__(env)
        if int(repeat) < 1:
            raise EnvError(f"action repeat must be >= 1, got {repeat}")
        self.repeat = int(repeat)

    def step(self, action):
        total = 0.0
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info


class SeedFirstReset(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Passes `seed` to the first reset that is called without one; later resets continue the env's RNG."""

    def __init__(self, env: gym.Env, seed: int | None):
        gym.utils.RecordConstructorArgs.__init__(self, seed=seed)
        super().__init__(env)
        self._seed = None if seed is None else int(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed, self._seed = (self._seed if seed is None else seed), None
        return self.env.reset(seed=seed, options=options)


class NormalizeAction(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """A Box action space seen as [-1, 1]: a -> low + (a + 1) / 2 · (high − low).

    Dimensions whose bounds are not both finite pass through unchanged. Values
    outside [-1, 1] are mapped by the same affine function, not clipped.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env)
        space = env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise EnvError(f"NormalizeAction needs a Box action space, got {space}")
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        finite = np.isfinite(low) & np.isfinite(high)
        self._low = np.where(finite, low, -1.0)
        self._high = np.where(finite, high, 1.0)
        self.action_space = gym.spaces.Box(-1.0, 1.0, space.shape, np.float32)

    def action(self, action):
        action = np.asarray(action, np.float64)
        return (self._low + (action + 1.0) / 2.0 * (self._high - self._low)).astype(
            self.env.action_space.dtype)


# Keys that every step carries next to the env's observations (docs/algorithm.md §1.2); `log_*` names are info values.
RESERVED_KEYS = ("action", "reward", "is_first", "is_last", "is_terminal", "cont")


def _is_image(space: gym.Space) -> bool:
    return (isinstance(space, gym.spaces.Box) and space.dtype == np.uint8
            and (len(space.shape) == 2 or (len(space.shape) == 3 and space.shape[-1] in (1, 3, 4))))


class DictObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Box or Dict observations in the registry's layout.

    An image (uint8 Box [h, w] or [h, w, C], C in 1, 3, 4) is resized to `size`
    and keeps its key (`image` for a bare Box); any other Box becomes a float32
    vector key (`vector` for a bare Box). Other spaces (Discrete, MultiDiscrete,
    Tuple, nested Dict, ...) and keys that a step carries anyway (RESERVED_KEYS,
    `log_*`) raise EnvError.
    """

    def __init__(self, env: gym.Env, size: tuple[int, int]):
        gym.utils.RecordConstructorArgs.__init__(self, size=tuple(size))
        super().__init__(env)
        space = env.observation_space
        if isinstance(space, gym.spaces.Dict):
            items = dict(space.spaces)
            self._bare = None
        elif isinstance(space, gym.spaces.Box):
            self._bare = "image" if _is_image(space) else "vector"
            items = {self._bare: space}
        else:
            raise EnvError(
                f"unsupported observation space {space}; accepted: Box (image or vector) or a Dict of Boxes")
        reserved = [key for key in items if key in RESERVED_KEYS or key.startswith("log_")]
        if reserved:
            raise EnvError(
                f"observation key(s) {', '.join(map(repr, reserved))} are reserved: every step carries its own "
                f"{', '.join(RESERVED_KEYS)}, and `log_*` names are for info values to log; rename them in the env")
        self._size = (int(size[0]), int(size[1]))
        self._images, self._vectors, spaces = [], [], {}
        for key, sub in items.items():
            if _is_image(sub):
                channels = 1 if len(sub.shape) == 2 else sub.shape[-1]
                spaces[key] = image_space(self._size, channels)
                self._images.append(key)
            elif isinstance(sub, gym.spaces.Box):
                spaces[key] = vector_space(int(np.prod(sub.shape)))
                self._vectors.append(key)
            else:
                raise EnvError(f"unsupported observation space {sub} for key '{key}'; "
                               "accepted: uint8 image Boxes and numeric Boxes")
        self.observation_space = gym.spaces.Dict(spaces)

    def observation(self, observation):
        items = {self._bare: observation} if self._bare else observation
        out = {key: resize_image(items[key], self._size) for key in self._images}
        out.update({key: as_vector(items[key]) for key in self._vectors})
        return out


class DmEnvAdapter(gym.Env):
    """A `dm_env.Environment` as a Gymnasium env with the registry's conventions.

    Args:
      env: the dm_env environment.
      render: callable returning the current uint8 image [H, W, 3].
      size: (H, W) of the rendered image.
      random_state: the env's np.random.RandomState; `reset(seed=s)` reseeds it.
      repeat: action repeat; the rewards of the inner steps are summed and only
        the last observation is rendered.
      drop: observation keys to leave out.

    Observations: `image` plus one float32 [n] key per non-empty dm_env
    observation ('/' in names becomes '_'). The action space has the true
    bounds of the action spec (wrap with NormalizeAction). `terminated` is an
    episode end with discount 0; any other episode end is `truncated`.
    """

    metadata = {"render_modes": ["rgb_array"]}
    render_mode = "rgb_array"

    def __init__(self, env, render: Callable[[], np.ndarray], size: tuple[int, int],
                 random_state: np.random.RandomState, repeat: int = 1, drop: tuple[str, ...] = ()):
        if int(repeat) < 1:
            raise EnvError(f"action repeat must be >= 1, got {repeat}")
        self._env, self._render, self._random_state = env, render, random_state
        self._repeat = int(repeat)
        self._keys = {name: name.replace("/", "_") for name, spec in env.observation_spec().items()
                      if name not in drop and int(np.prod(spec.shape)) > 0}
        spaces = {"image": image_space(size, 3)}
        for name, key in self._keys.items():
            if key == "image":
                raise EnvError(f"observation '{name}' would shadow the rendered 'image'")
            spaces[key] = vector_space(int(np.prod(env.observation_spec()[name].shape)))
        self.observation_space = gym.spaces.Dict(spaces)
        spec = env.action_spec()
        self.action_space = gym.spaces.Box(
            np.broadcast_to(spec.minimum, spec.shape).astype(np.float32),
            np.broadcast_to(spec.maximum, spec.shape).astype(np.float32), spec.shape, np.float32)
        self._last_image = None

    @property
    def dm_env(self):
        """The wrapped dm_env environment."""
        return self._env

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._random_state.seed(int(seed) % 2**32)
        timestep = self._env.reset()
        return self._observation(timestep.observation), self._info()

    def step(self, action):
        action = np.asarray(action, np.float64)
        reward = 0.0
        for _ in range(self._repeat):
            timestep = self._env.step(action)
            reward += float(timestep.reward or 0.0)
            if timestep.last():
                break
        terminated = bool(timestep.last() and timestep.discount == 0)
        truncated = bool(timestep.last() and not terminated)
        return self._observation(timestep.observation), reward, terminated, truncated, self._info()

    def render(self):
        return self._last_image

    def close(self):
        """Frees the physics' native data and rendering context (dm_control's own `close` does neither, and an
        unfreed context raises in MuJoCo's exit hook), then closes the env. The env is not usable after it."""
        getattr(self._render, "close", lambda: None)()
        physics = getattr(self._env, "physics", None)
        if physics is not None and hasattr(physics, "free"):
            physics.free()
        self._env.close()

    def _observation(self, raw: Mapping[str, Any]) -> dict[str, np.ndarray]:
        # A copy: the renderer hands out a view of its one pixel buffer, which the next render overwrites.
        self._last_image = np.array(self._render(), np.uint8)
        out = {"image": self._last_image}
        out.update({key: as_vector(raw[name]) for name, key in self._keys.items()})
        return out

    def _info(self) -> dict[str, Any]:
        """Per-step info; suites add their `log_*` values here."""
        return {}
