"""DeepMind Control Suite tasks `dmc_<domain>_<task>[_<f>hz]` (docs/envs.md).

64×64 render from camera 0 (quadruped: 2), action repeat with summed rewards,
`terminated` when the discount is 0, every state observation as a float32
vector key. Headless rendering is set up before MuJoCo is imported
(`configure_headless_gl`), and the fast offscreen-render settings of
`fast_render_settings` are applied before the first render.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from collections.abc import Callable

import gymnasium as gym

from director.envs.errors import EnvError
from director.envs.wrappers import DmEnvAdapter, NormalizeAction

# dm_control.suite.ALL_TASKS (dm_control 1.0.x), as (domain, task).
SUITE_TASKS = (
    ("acrobot", "swingup"), ("acrobot", "swingup_sparse"), ("ball_in_cup", "catch"),
    ("cartpole", "balance"), ("cartpole", "balance_sparse"), ("cartpole", "swingup"),
    ("cartpole", "swingup_sparse"), ("cartpole", "two_poles"), ("cartpole", "three_poles"),
    ("cheetah", "run"), ("dog", "stand"), ("dog", "walk"), ("dog", "trot"), ("dog", "run"),
    ("dog", "fetch"), ("finger", "spin"), ("finger", "turn_easy"), ("finger", "turn_hard"),
    ("fish", "upright"), ("fish", "swim"), ("hopper", "stand"), ("hopper", "hop"),
    ("humanoid", "stand"), ("humanoid", "walk"), ("humanoid", "run"), ("humanoid", "run_pure_state"),
    ("humanoid_CMU", "stand"), ("humanoid_CMU", "walk"), ("humanoid_CMU", "run"),
    ("lqr", "lqr_2_1"), ("lqr", "lqr_6_2"), ("manipulator", "bring_ball"), ("manipulator", "bring_peg"),
    ("manipulator", "insert_ball"), ("manipulator", "insert_peg"), ("pendulum", "swingup"),
    ("point_mass", "easy"), ("point_mass", "hard"), ("quadruped", "walk"), ("quadruped", "run"),
    ("quadruped", "escape"), ("quadruped", "fetch"), ("reacher", "easy"), ("reacher", "hard"),
    ("stacker", "stack_2"), ("stacker", "stack_4"), ("swimmer", "swimmer6"), ("swimmer", "swimmer15"),
    ("walker", "stand"), ("walker", "walk"), ("walker", "run"),
)
TASKS = tuple(f"dmc_{domain}_{task}" for domain, task in SUITE_TASKS)
PATTERN = r"dmc_(?:{})(?:_\d+hz)?".format("|".join(re.escape(f"{d}_{t}") for d, t in SUITE_TASKS))
DEFAULT_CAMERAS = {"quadruped": 2}  # every other domain renders camera 0

_GL_PROBE = """
import mujoco
model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
renderer = mujoco.Renderer(model, 8, 8)
renderer.update_scene(mujoco.MjData(model))
assert renderer.render().shape == (8, 8, 3)
"""


def configure_headless_gl() -> str:
    """Picks MUJOCO_GL when it is unset: `egl` if a probe render works, else `osmesa`.

    Must run before `mujoco` / `dm_control` are imported (they read the variable
    at import); does nothing when the variable is set or MuJoCo is already
    imported. The choice is written to os.environ, so worker processes inherit
    it. Returns the backend in use ('' if unknown).
    """
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules or "dm_control" in sys.modules:
        warnings.warn("mujoco/dm_control was imported before MUJOCO_GL was set, so rendering may need a "
                      "display; set MUJOCO_GL=egl (or osmesa) before importing them", stacklevel=2)
        return ""
    backend = "osmesa"
    try:
        probe = subprocess.run(
            [sys.executable, "-c", _GL_PROBE], env={**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"},
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
        if probe.returncode == 0:
            backend = "egl"
    except (OSError, subprocess.TimeoutExpired):
        pass
    os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def fast_render_settings(visual, size: tuple[int, int]) -> None:
    """Cheap offscreen rendering (docs/envs.md, Benchmark): 256² shadow map, an offscreen buffer of
    the render size, no multisampling. `visual` is `MjModel.vis` or an MJCF
    `<visual>` element; apply before the first render."""
    height, width = int(size[0]), int(size[1])
    global_ = visual.global_ if hasattr(visual, "global_") else getattr(visual, "global")
    global_.offwidth, global_.offheight = width, height
    visual.quality.shadowsize = 256
    visual.quality.offsamples = 0


class CameraRenderer:
    """Renders uint8 [H, W, 3] images of one camera, reusing the camera between calls.

    `physics` returns the env's current Physics; a new camera is made when it
    changes (composer envs recompile their physics at reset). Reusing the camera
    saves the scene allocation of `Physics.render` (~1.5x faster at 64x64).
    `camera` is an id or a camera name.
    """

    def __init__(self, physics: Callable[[], object], size: tuple[int, int], camera: int | str):
        self._physics, self._size, self._camera_id = physics, (int(size[0]), int(size[1])), camera
        self._camera, self._camera_physics = None, None

    def __call__(self):
        from dm_control.mujoco import engine

        physics = self._physics()
        if self._camera is None or self._camera_physics is not physics:
            self._camera = engine.Camera(physics, self._size[0], self._size[1], camera_id=self._camera_id)
            self._camera_physics = physics
        return self._camera.render()

    def close(self) -> None:
        """Drops the camera (and its scene), so that the physics can free its rendering context."""
        self._camera, self._camera_physics = None, None


def parse_task(task: str) -> tuple[str, str, float | None]:
    """'dmc_walker_walk_100hz' -> ('walker', 'walk', 100.0); the frequency is None without suffix."""
    match = re.fullmatch(r"dmc_(.+?)(?:_(\d+)hz)?", task)
    if match:
        for domain, name in SUITE_TASKS:
            if match.group(1) == f"{domain}_{name}":
                if match.group(2) is not None and int(match.group(2)) == 0:
                    raise EnvError(f"Control Suite task '{task}': the control rate must be at least 1 Hz")
                return domain, name, float(match.group(2)) if match.group(2) else None
    raise EnvError(f"unknown Control Suite task '{task}'; known: {', '.join(TASKS)} (optionally with _<f>hz)")


class DMC(DmEnvAdapter):
    """One Control Suite task; observation keys as the suite names them."""

    def __init__(self, domain: str, name: str, size=(64, 64), camera: int = -1, repeat: int = 1,
                 seed: int | None = None, frequency: float | None = None):
        configure_headless_gl()
        from dm_control import suite
        from dm_control.rl import control

        env = suite.load(domain, name, task_kwargs={"random": seed})
        if frequency:  # the same physics and task stepped at another control rate; same time limit (s)
            time_limit = env._step_limit * env.control_timestep()  # seconds
            try:
                env = control.Environment(env.physics, env.task, time_limit=time_limit,
                                          control_timestep=1.0 / frequency)
            except ValueError as error:  # a control step that is no multiple of the physics step
                raise EnvError(f"cannot run dmc_{domain}_{name} at {frequency:g} Hz: {error}") from None
        size = (int(size[0]), int(size[1]))
        camera = DEFAULT_CAMERAS.get(domain, 0) if camera in (-1, None) else int(camera)
        fast_render_settings(env.physics.model.vis, size)
        render = CameraRenderer(lambda: env.physics, size, camera)
        super().__init__(env, render, size, env.task.random, repeat=repeat)


def make(task: str, size=(64, 64), camera: int = -1, repeat: int = 1, seed: int | None = None) -> gym.Env:
    """`dmc_<domain>_<task>[_<f>hz]` with actions in [-1, 1]."""
    domain, name, frequency = parse_task(task)
    return NormalizeAction(DMC(domain, name, size, camera, repeat, seed, frequency))
