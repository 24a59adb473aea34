"""LocoNav mazes (docs/envs.md): maps, spawn/goal cells, goal reward semantics, camera, coverage."""

import importlib.util
import re

import numpy as np
import pytest
from test_envs_wrappers import check_rollout, same_rollouts

from director.envs import EnvError, loconav, make_env
from director.envs.loconav_maps import MAPS, WALL_COLORS

# (row, col) of P and G read off the reference's maps, and the map size.
CELLS = {"maze_s": ((8, 2), (2, 8), 11), "maze_m": ((8, 2), (2, 2), 11),
         "maze_l": ((11, 5), (2, 2), 14), "maze_xl": ((14, 2), (2, 8), 17)}
PROPRIO = re.compile(r".*(joints|sensors|actuator|effectors|appendages|bodies|height|zaxis).*")  # loconav preset


def test_maps_are_the_reference_maps():
    assert set(MAPS) == set(CELLS)
    for name, (spawn, goal, size) in CELLS.items():
        rows = MAPS[name]
        assert len(rows) == size and all(len(row) == size for row in rows)
        assert loconav.find_token(rows, "P") == spawn and loconav.find_token(rows, "G") == goal
        assert set("".join(rows)) <= set(".PG*123456789")
    assert MAPS["maze_m"][0] == "66668887777" and MAPS["maze_xl"][-1] == "11111112222.11111"
    assert WALL_COLORS["1"] == pytest.approx((0x1F / 255, 0x77 / 255, 0xB4 / 255))  # tab10 blue
    assert WALL_COLORS["*"] == (0.8, 0.8, 0.8)


def test_cell_center_formula():
    # ((x - (W - 1) / 2) * 1.2, -(y - (H - 1) / 2) * 1.2)
    np.testing.assert_allclose(loconav.cell_center(2, 2, 11, 11), [-3.6, 3.6])
    np.testing.assert_allclose(loconav.cell_center(11, 5, 14, 14), [-1.8, -5.4])


def test_unknown_task_is_rejected():
    with pytest.raises(EnvError, match="known"):
        loconav.parse_task("loconav_ant_maze_q")
    assert loconav.parse_task("loconav_quadruped_maze_l_20hz") == ("quadruped", "maze_l", 20.0)
    with pytest.raises(EnvError, match="at least 1 Hz"):
        loconav.parse_task("loconav_ant_maze_m_0hz")


needs_loconav = pytest.mark.skipif(
    importlib.util.find_spec("dm_control") is None or importlib.util.find_spec("labmaze") is None,
    reason="the 'loconav' extra is not installed")


def _teleport(env, xy):
    inner = env.unwrapped
    inner.walker.set_pose(inner.dm_env.physics, position=[xy[0], xy[1], 0.6])


@needs_loconav
@pytest.mark.parametrize("maze", sorted(CELLS))
def test_spawn_and_goal_are_at_the_map_cells(maze):
    (spawn_row, spawn_col), (goal_row, goal_col), size = CELLS[maze]
    env = make_env(f"loconav_ant_{maze}", seed=0)
    env.reset()
    inner = env.unwrapped
    np.testing.assert_allclose(inner.arena.target_positions[0][:2], loconav.cell_center(goal_row, goal_col, size, size))
    np.testing.assert_allclose(inner.walker_xy(), loconav.cell_center(spawn_row, spawn_col, size, size), atol=1e-6)


@needs_loconav
def test_ant_spaces_egocentric_camera_and_rollout():
    env = make_env("loconav_ant_maze_m", size=[64, 64], seed=0)
    inner = env.unwrapped
    assert env.action_space.shape == (8,)
    vectors = set(env.observation_space) - {"image"}
    assert vectors and all(PROPRIO.match(key) for key in vectors)
    assert {"walker_joints_pos", "walker_joints_vel", "walker_world_zaxis"} <= vectors
    assert not any("camera" in key for key in vectors)
    steps = check_rollout(env, steps=100, seed=0, image_shape=(64, 64, 3))
    assert not any(terminated or truncated for _, _, terminated, truncated in steps)
    physics = inner.dm_env.physics
    assert physics.model.id2name(4, "camera") == "walker/egocentric"  # the reference's camera id 4 for the ant
    np.testing.assert_array_equal(steps[-1][0]["image"], physics.render(64, 64, camera_id="walker/egocentric"))


@needs_loconav
def test_quadruped_spaces_and_rollout():
    env = make_env("loconav_quadruped_maze_s", seed=0)
    assert env.action_space.shape == (12,)
    inner_low = env.env.action_space.low  # the XML's ctrl ranges behind the [-1, 1] normalisation
    np.testing.assert_allclose(inner_low[:3], [-1, -1, -0.8])
    vectors = set(env.observation_space) - {"image"}
    assert all(PROPRIO.match(key) for key in vectors)
    assert {"walker_actuator_activations", "walker_sensors_gyro", "walker_sensors_force"} <= vectors
    steps = check_rollout(env, steps=100, seed=0, image_shape=(64, 64, 3))
    assert not any(terminated for _, _, terminated, _ in steps)
    assert steps[-1][0]["walker_body_height"][0] > 0.2  # the body stays up under random actions


@needs_loconav
def test_same_seed_same_rollout():
    runs = [check_rollout(make_env("loconav_ant_maze_s", seed=4), steps=15, seed=4) for _ in range(2)]
    assert same_rollouts(*runs)


@needs_loconav
@pytest.mark.parametrize("walker", ["ant", "quadruped"])
def test_reward_is_zero_before_and_one_every_step_after_touching_the_goal(walker):
    env = make_env(f"loconav_{walker}_maze_m", seed=0)
    _, info = env.reset()
    inner = env.unwrapped
    spawn = inner.walker_xy()
    assert info["log_coverage"] == 1
    zero = np.zeros(env.action_space.shape, np.float32)
    assert [env.step(zero)[1] for _ in range(5)] == [0.0] * 5
    _teleport(env, inner.arena.target_positions[0])
    rewards, ends = [], []
    for step in range(6):
        if step == 2:
            _teleport(env, spawn)  # walk away: the goal stays activated
        _, reward, terminated, truncated, info = env.step(zero)
        rewards.append(reward)
        ends.append(terminated or truncated)
    assert rewards == [1.0] * 6 and not any(ends)
    np.testing.assert_allclose(inner.walker_xy(), spawn, atol=0.2)  # no respawn, we are where we put it
    assert info["log_coverage"] == 2  # the spawn cell and the goal cell


@needs_loconav
def test_again_respawns_after_the_goal():
    env = make_env("loconav_ant_maze_m", seed=0, again=True)
    env.reset()
    inner = env.unwrapped
    spawn = inner.walker_xy()
    _teleport(env, inner.arena.target_positions[0])
    _, reward, terminated, _, _ = env.step(np.zeros(8, np.float32))
    assert reward == 1.0 and not terminated
    np.testing.assert_allclose(inner.walker_xy(), spawn, atol=1e-6)


@needs_loconav
@pytest.mark.parametrize("hz", [5, 25])  # at 25 Hz the summed float time steps stay below 60 s after 1,500 steps
def test_episode_length_is_60_seconds_of_control(hz):
    env = make_env(f"loconav_ant_maze_s_{hz}hz", seed=0)
    inner = env.unwrapped
    inner._render = lambda: np.zeros((64, 64, 3), np.uint8)  # physics only, for speed
    env.reset()
    ends = [env.step(np.zeros(8, np.float32))[2:4] for _ in range(60 * hz)]
    assert ends[-1] == (False, True) and not any(any(end) for end in ends[:-1])
    default = make_env("loconav_ant_maze_s", seed=0).unwrapped.dm_env
    assert default.control_timestep() == pytest.approx(0.02)  # 50 Hz: 3000 steps
    assert default.physics.timestep() == pytest.approx(0.005)


@needs_loconav
def test_termination_and_weaker_options():
    env = make_env("loconav_ant_maze_m", seed=0, termination=True, weaker=0.5)
    env.reset()
    inner = env.unwrapped
    env.step(np.full(8, 0.8, np.float32))
    np.testing.assert_allclose(inner.dm_env.physics.data.ctrl, 0.4)  # actions scaled by `weaker`
    inner.walker.set_pose(inner.dm_env.physics, quaternion=[0, 1, 0, 0])  # upside down: aliveness -1
    _, _, terminated, truncated, _ = env.step(np.zeros(8, np.float32))
    assert terminated and not truncated
