"""LocoNav mazes `loconav_<walker>_<maze>[_<f>hz]` (docs/envs.md).

A dm_control locomotion walker (`ant`: dm_control's Ant; `quadruped`: the
Control Suite quadruped body as a locomotion walker, see `Quadruped`) in a
labmaze arena built from the text maps of `loconav_maps` (cell 1.2 m, walls
2 m high, walls coloured per map character), spawn at P with random yaw, a
non-colliding goal sphere of radius 1.2 m at G.

Reward (again=False, default): 1 at every step in which the goal sphere is
activated; it stays activated (and invisible) after the first touch, the
walker is not respawned and the episode never terminates, so an episode's
return is the number of its steps after first touching the goal. Episodes are
60 s of control at f Hz (50 by default: 3000 steps). again=True: dm_control's
RepeatSingleGoalMaze with up to 1000 respawns; termination=True: episodes end
(terminal) when the walker's aliveness drops below −0.5; `weaker` scales the
actions.

Observations: `image` = render from the walker's egocentric camera (found by
name), plus every non-empty walker observable as a float32 vector
(`walker_joints_pos`, ...). Info: `log_coverage` = number of distinct
integer-rounded (x, y) world positions of the torso this episode.
"""

from __future__ import annotations

import pathlib
import re

import gymnasium as gym
import numpy as np

from director.envs.dmc import CameraRenderer, configure_headless_gl, fast_render_settings
from director.envs.errors import EnvError
from director.envs.loconav_maps import MAPS, WALL_COLORS
from director.envs.wrappers import DmEnvAdapter, NormalizeAction

WALKERS = ("ant", "quadruped")
ARENAS = ("maze_s", "maze_m", "maze_l", "maze_xl")
TASKS = tuple(f"loconav_{walker}_{arena}" for walker in WALKERS for arena in ARENAS)
PATTERN = r"loconav_(?:{})_(?:{})(?:_\d+hz)?".format("|".join(WALKERS), "|".join(ARENAS))
CELL_SIZE = 1.2       # labmaze xy_scale (m)
WALL_HEIGHT = 2.0     # m
TARGET_RADIUS = 1.2   # m
EPISODE_SECONDS = 60.0
DEFAULT_HZ = 50.0


def cell_center(row: int, col: int, height: int, width: int) -> np.ndarray:
    """World (x, y) of the centre of map cell (row, col)."""
    return np.array([(col - (width - 1) / 2) * CELL_SIZE, -(row - (height - 1) / 2) * CELL_SIZE])


def find_token(rows: tuple[str, ...], token: str) -> tuple[int, int]:
    """(row, col) of the single `token` in a text map."""
    cells = [(r, c) for r, line in enumerate(rows) for c, char in enumerate(line) if char == token]
    if len(cells) != 1:
        raise EnvError(f"the map must hold exactly one '{token}', found {len(cells)}")
    return cells[0]


def parse_task(task: str) -> tuple[str, str, float]:
    """'loconav_ant_maze_m_100hz' -> ('ant', 'maze_m', 100.0)."""
    match = re.fullmatch(r"loconav_({})_({})(?:_(\d+)hz)?".format("|".join(WALKERS), "|".join(ARENAS)), task)
    if not match:
        raise EnvError(f"unknown LocoNav task '{task}'; known: {', '.join(TASKS)} (optionally with _<f>hz)")
    if match.group(3) is not None and int(match.group(3)) == 0:
        raise EnvError(f"LocoNav task '{task}': the control rate must be at least 1 Hz")
    return match.group(1), match.group(2), float(match.group(3) or DEFAULT_HZ)


def _build_classes():
    """The dm_control-dependent classes, defined once dm_control may be imported."""
    from dm_control import composer, mjcf
    from dm_control.composer.observation import observable
    from dm_control.locomotion.tasks import random_goal_maze
    from dm_control.locomotion.walkers import legacy_base

    class FlatTexture(composer.Entity):
        """A texture provider for MazeWithTargets: one flat colour."""

        def _build(self, name: str, rgb: tuple[float, float, float]):
            self._mjcf_root = mjcf.RootElement(model=name)
            self._textures = [self._mjcf_root.asset.add(
                "texture", type="2d", name="flat", builtin="flat", rgb1=rgb, width=100, height=100)]

        @property
        def mjcf_model(self):
            return self._mjcf_root

        @property
        def textures(self):
            return self._textures

    class Quadruped(legacy_base.Walker):
        """The Control Suite quadruped (12 actuators, ctrl ranges of its XML) as a locomotion walker.

        Built from dm_control's suite/quadruped.xml without its floor, walls,
        terrain, ball, target, global camera and rangefinders.
        """

        def _build(self, name: str = "walker", initializer=None):
            super()._build(initializer=initializer)
            import dm_control.suite
            path = pathlib.Path(dm_control.suite.__file__).with_name("quadruped.xml")
            self._mjcf_root = mjcf.from_path(str(path))
            self._mjcf_root.model = name
            root = self._mjcf_root
            for kind, element_name in (("geom", "floor"), ("geom", "wall_px"), ("geom", "wall_py"),
                                       ("geom", "wall_nx"), ("geom", "wall_ny"), ("geom", "terrain"),
                                       ("site", "target"), ("camera", "global"), ("body", "ball"),
                                       ("hfield", "terrain"), ("joint", "root")):
                root.find(kind, element_name).remove()
            for sensor in root.sensor.rangefinder:
                sensor.site.remove()
                sensor.remove()
            for texture in root.asset.texture:
                if texture.type == "skybox":
                    texture.remove()
            for setting in root.visual.all_children():  # the arena's visual settings apply
                setting.set_attributes(**{key: None for key in setting.get_attributes()})
            root.option.set_attributes(timestep=None)  # the task sets the physics timestep
            self._prev_action = np.zeros(len(self.actuators))

        def _build_observables(self):
            return QuadrupedObservables(self)

        def initialize_episode(self, physics, random_state):
            self._prev_action[:] = 0.0

        def apply_action(self, physics, action, random_state):
            super().apply_action(physics, action, random_state)
            self._prev_action[:] = action

        @property
        def mjcf_model(self):
            return self._mjcf_root

        @property
        def upright_pose(self):
            from dm_control.locomotion.walkers import base
            return base.WalkerPose()

        @composer.cached_property
        def actuators(self):
            return tuple(self._mjcf_root.find_all("actuator"))

        @composer.cached_property
        def root_body(self):
            return self._mjcf_root.find("body", "torso")

        @composer.cached_property
        def bodies(self):
            return tuple(self._mjcf_root.find_all("body"))

        @composer.cached_property
        def observable_joints(self):
            return tuple(self._mjcf_root.find_all("joint"))

        @composer.cached_property
        def end_effectors(self):
            return tuple(self._mjcf_root.find("body", f"toe_{leg}")
                         for leg in ("front_left", "front_right", "back_right", "back_left"))

        @composer.cached_property
        def egocentric_camera(self):
            return self._mjcf_root.find("camera", "egocentric")

        @composer.cached_property
        def ground_contact_geoms(self):
            return tuple(geom for body in self.end_effectors for geom in body.find_all("geom"))

        @property
        def prev_action(self):
            return self._prev_action

        def aliveness(self, physics):
            return (physics.bind(self.root_body).xmat[-1] - 1.0) / 2.0

    class QuadrupedObservables(legacy_base.WalkerObservables):
        """Joints, body height, toe positions, world z-axis, actuator activations, IMU, force/torque."""

        @composer.observable
        def actuator_activations(self):
            return observable.MJCFFeature("act", self._entity.actuators)

        @property
        def proprioception(self):
            return [self.joints_pos, self.joints_vel, self.body_height, self.end_effectors_pos,
                    self.world_zaxis, self.actuator_activations]

        @property
        def kinematic_sensors(self):
            return [self.sensors_gyro, self.sensors_accelerometer, self.sensors_velocimeter]

        @property
        def dynamic_sensors(self):
            return [self.sensors_force, self.sensors_torque]

    class GoalMaze(random_goal_maze.RepeatSingleGoalMaze):
        """RepeatSingleGoalMaze with the goal semantics of docs/envs.md.

        again=False: once touched, the goal pays 1 per step for the rest of the
        episode, without respawn or termination. again=True: the stock task with
        up to 1000 respawns. In both, the discount is 0 in the step in which the
        walker's aliveness falls below the threshold (composer reads the
        discount before `should_terminate_episode`, where NullGoalMaze sets it).
        """

        def __init__(self, again: bool, **kwargs):
            self._again = again
            super().__init__(max_repeats=1000 if again else 0, **kwargs)

        def after_step(self, physics, random_state):
            if self._again:
                return super().after_step(physics, random_state)
            random_goal_maze.NullGoalMaze.after_step(self, physics, random_state)
            self._rewarded_this_step = self._target.activated

        def should_terminate_episode(self, physics):
            if self._again:
                return bool(super().should_terminate_episode(physics))
            return random_goal_maze.NullGoalMaze.should_terminate_episode(self, physics)

        def get_discount(self, physics):
            failed = self._failure_termination or self._walker.aliveness(physics) < self._aliveness_threshold
            return 0.0 if failed else 1.0

    return FlatTexture, Quadruped, GoalMaze


_CLASSES = None


def _classes():
    global _CLASSES
    if _CLASSES is None:
        _CLASSES = _build_classes()
    return _CLASSES


class LocoNav(DmEnvAdapter):
    """One maze task; see the module docstring. Attributes `walker`, `arena`, `map` (the text rows)."""

    def __init__(self, walker: str, arena: str, size=(64, 64), camera: int = -1, repeat: int = 1,
                 seed: int | None = None, hz: float = DEFAULT_HZ, again: bool = False,
                 termination: bool = False, weaker: float = 1.0):
        configure_headless_gl()
        import labmaze
        from dm_control import composer
        from dm_control.locomotion.arenas import mazes
        from dm_control.locomotion.props import target_sphere
        from dm_control.locomotion.walkers import ant

        flat_texture, quadruped, goal_maze = _classes()
        rows = MAPS[arena]
        self.map = rows
        walls = sorted({char for row in rows for char in row if char in WALL_COLORS})
        maze = labmaze.FixedMazeWithRandomGoals(entity_layer="\n".join(rows) + "\n")
        self.arena = mazes.MazeWithTargets(
            maze=maze, xy_scale=CELL_SIZE, z_height=WALL_HEIGHT, aesthetic="default",
            wall_textures={char: flat_texture(name=f"wall_{'gray' if char == '*' else char}",
                                              rgb=WALL_COLORS[char]) for char in walls})
        self.walker = ant.Ant() if walker == "ant" else quadruped()
        control_timestep = 1.0 / hz
        task = goal_maze(
            again=again, walker=self.walker, maze_arena=self.arena,
            target=target_sphere.TargetSphere(radius=TARGET_RADIUS, height_above_ground=0.0),
            target_reward_scale=1.0, randomize_spawn_rotation=True,
            aliveness_threshold=-0.5 if termination else -1.0, contact_termination=False,
            physics_timestep=min(control_timestep / 4, 0.02), control_timestep=control_timestep)
        # We render the egocentric camera ourselves, once per step.
        self.walker.observables.egocentric_camera.enabled = False
        size = (int(size[0]), int(size[1]))
        fast_render_settings(self.arena.mjcf_model.visual, size)
        # Composer ends an episode once the summed physics time reaches the limit; half a control step below
        # 60 s makes that round(60 * hz) steps, whichever way the float sum of the time steps rounds.
        env = composer.Environment(task, time_limit=EPISODE_SECONDS - 0.5 * control_timestep, random_state=seed,
                                   strip_singleton_obs_buffer_dim=True)
        camera = self.walker.egocentric_camera.full_identifier if camera in (-1, None) else int(camera)
        render = CameraRenderer(lambda: env.physics, size, camera)
        self._weaker = float(weaker)
        self._visited: set[tuple[int, int]] = set()
        super().__init__(env, render, size, env.random_state, repeat=repeat)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._visited = set()
        return super().reset(seed=seed, options=options)

    def step(self, action):
        return super().step(np.asarray(action, np.float64) * self._weaker)

    def walker_xy(self) -> np.ndarray:
        """World (x, y) of the walker's torso."""
        return np.array(self.dm_env.physics.bind(self.walker.root_body).xpos[:2])

    def _info(self):
        self._visited.add(tuple(int(v) for v in np.round(self.walker_xy())))
        return {"log_coverage": float(len(self._visited))}


def make(task: str, size=(64, 64), camera: int = -1, repeat: int = 1, seed: int | None = None,
         again: bool = False, termination: bool = False, weaker: float = 1.0) -> gym.Env:
    """`loconav_<walker>_<maze>[_<f>hz]` with actions in [-1, 1]."""
    walker, arena, hz = parse_task(task)
    return NormalizeAction(LocoNav(walker, arena, size, camera, repeat, seed, hz, again, termination, weaker))
