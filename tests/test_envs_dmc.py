"""Control Suite tasks `dmc_<domain>_<task>[_<f>hz]` (docs/envs.md)."""

import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest
from test_envs_wrappers import check_rollout, same_rollouts

from director.envs import EnvError, dmc, make_env

# not importorskip: MUJOCO_GL must be set before dm_control is imported
needs_dmc = pytest.mark.skipif(importlib.util.find_spec("dm_control") is None,
                               reason="the 'dmc' extra is not installed")


def test_parse_task_handles_underscored_domains_and_frequency():
    assert dmc.parse_task("dmc_ball_in_cup_catch") == ("ball_in_cup", "catch", None)
    assert dmc.parse_task("dmc_humanoid_CMU_run") == ("humanoid_CMU", "run", None)
    assert dmc.parse_task("dmc_walker_walk_100hz") == ("walker", "walk", 100.0)
    with pytest.raises(EnvError, match="known"):
        dmc.parse_task("dmc_walker_fly")
    with pytest.raises(EnvError, match="at least 1 Hz"):
        dmc.parse_task("dmc_walker_walk_0hz")


def test_configure_headless_gl_prefers_egl_and_falls_back_to_osmesa(monkeypatch):
    monkeypatch.setenv("PYOPENGL_PLATFORM", "x")  # monkeypatch restores both variables afterwards
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    assert dmc.configure_headless_gl() == "glfw"  # an explicit choice is kept
    for returncode, expected in ((0, "egl"), (1, "osmesa")):
        monkeypatch.delenv("MUJOCO_GL")
        monkeypatch.delenv("PYOPENGL_PLATFORM")
        for module in ("mujoco", "dm_control"):
            monkeypatch.delitem(sys.modules, module, raising=False)
        seen = {}

        def fake_run(args, env, seen=seen, returncode=returncode, **kwargs):
            seen.update(env)
            return subprocess.CompletedProcess(args, returncode)

        monkeypatch.setattr(subprocess, "run", fake_run)
        assert dmc.configure_headless_gl() == expected
        assert os.environ["MUJOCO_GL"] == expected and seen["MUJOCO_GL"] == "egl"


@needs_dmc
def test_walker_spaces_rollout_and_fast_render_settings():
    env = make_env("dmc_walker_walk", size=[64, 64], repeat=1, seed=0)
    assert set(env.observation_space) == {"image", "orientations", "height", "velocity"}
    assert env.observation_space["orientations"].shape == (14,)
    assert env.observation_space["height"].shape == (1,)  # scalar expanded
    assert env.action_space.shape == (6,)
    steps = check_rollout(env, steps=100, seed=0, image_shape=(64, 64, 3))
    assert not any(terminated or truncated for _, _, terminated, truncated in steps)
    assert steps[-1][0]["image"].std() > 0  # a real render, not a blank buffer
    vis = env.unwrapped.dm_env.physics.model.vis
    assert (vis.quality.shadowsize, vis.global_.offwidth, vis.global_.offheight, vis.quality.offsamples) == (
        256, 64, 64, 0)
    env.close()


@needs_dmc
def test_same_seed_same_rollout_and_other_seed_differs():
    runs = [check_rollout(make_env("dmc_cartpole_swingup", seed=seed), steps=20, seed=seed) for seed in (3, 3, 4)]
    assert same_rollouts(runs[0], runs[1])
    assert not same_rollouts(runs[0], runs[2])


@needs_dmc
def test_repeat_sums_rewards_of_the_single_steps():
    single = make_env("dmc_cartpole_swingup", repeat=1, seed=5)
    double = make_env("dmc_cartpole_swingup", repeat=2, seed=5)
    single.reset(), double.reset()
    for action in (0.7, -0.3, 1.0):
        a = np.array([action], np.float32)
        _, r1, *_ = single.step(a)
        obs1, r2, *_ = single.step(a)
        obs2, r, *_ = double.step(a)
        assert r == pytest.approx(r1 + r2)
        np.testing.assert_allclose(obs2["position"], obs1["position"], rtol=1e-6)
        np.testing.assert_array_equal(obs2["image"], obs1["image"])


@needs_dmc
def test_episode_of_1000_physics_steps_ends_truncated():
    env = make_env("dmc_cartpole_balance", repeat=8, seed=0)  # 1000 control steps / 8 = 125 agent steps
    env.reset()
    ends = [env.step(np.zeros(1, np.float32))[2:4] for _ in range(125)]
    assert ends[-1] == (False, True) and all(end == (False, False) for end in ends[:-1])


@needs_dmc
def test_quadruped_renders_camera_2_by_default():
    env = make_env("dmc_quadruped_walk", seed=0)
    obs, _ = env.reset()
    physics = env.unwrapped.dm_env.physics
    np.testing.assert_array_equal(obs["image"], physics.render(64, 64, camera_id=2))
    assert not np.array_equal(obs["image"], physics.render(64, 64, camera_id=0))


@needs_dmc
def test_frequency_suffix_sets_the_control_timestep():
    env = make_env("dmc_cartpole_balance_20hz", repeat=4, seed=0)  # 10 s at 20 Hz = 200 control steps
    assert env.unwrapped.dm_env.control_timestep() == pytest.approx(0.05)
    env.reset()
    ends = [env.step(np.zeros(1, np.float32))[2:4] for _ in range(50)]
    assert ends[-1] == (False, True) and not any(any(end) for end in ends[:-1])
    with pytest.raises(EnvError, match="Hz"):
        make_env("dmc_walker_walk_300hz")  # 1/300 s is no multiple of the 2.5 ms physics step


@needs_dmc
def test_an_observation_keeps_its_image_after_later_steps():
    env = make_env("dmc_cartpole_swingup", seed=0)
    first, _ = env.reset(seed=0)
    image = first["image"].copy()
    for _ in range(5):
        later, *_ = env.step(np.ones(1, np.float32))
    np.testing.assert_array_equal(first["image"], image)  # not the renderer's buffer, drawn over since
    assert not np.array_equal(later["image"], image)
    env.close()


@needs_dmc
def test_close_frees_the_render_context_and_the_process_exits_quietly(tmp_path):
    script = ("import numpy as np\n"
              "from director.envs import make_env\n"
              "env = make_env('dmc_cartpole_swingup', seed=0)\n"
              "env.reset(); env.step(np.zeros(1, np.float32))\n"
              "env.close(); env.close()\n"
              "print('contexts', env.unwrapped.dm_env.physics._contexts)\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                            cwd=tmp_path, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert result.returncode == 0 and "contexts None" in result.stdout, result.stderr
    assert "Exception ignored" not in result.stderr and "Traceback" not in result.stderr, result.stderr
