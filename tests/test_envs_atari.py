"""Atari games `atari_<game>` (docs/envs.md): frame skip with max-pooling, no-ops, lives, frame cap."""

import numpy as np
import pytest

from director.envs import EnvError, make_env

ale_py = pytest.importorskip("ale_py")
pytest.importorskip("cv2")
from test_envs_wrappers import check_rollout, same_rollouts  # noqa: E402

from director.envs import atari  # noqa: E402
from director.envs.wrappers import resize_image  # noqa: E402

PRESET = dict(size=[64, 64], repeat=4, gray=True, sticky=True, lives=False)


def test_spaces_and_random_rollout():
    env = make_env("atari_pong", seed=0, **PRESET)
    assert env.action_space.n == 18  # full action set
    check_rollout(env, steps=100, seed=0, image_shape=(64, 64, 1))
    rgb = make_env("atari_breakout", seed=0, **{**PRESET, "gray": False})
    check_rollout(rgb, steps=20, seed=0, image_shape=(64, 64, 3))


def test_same_seed_same_rollout():
    runs = [check_rollout(make_env("atari_pong", seed=seed, **PRESET), steps=60, seed=seed) for seed in (1, 1)]
    assert same_rollouts(*runs)


@pytest.mark.parametrize("gray", [True, False])
def test_frame_skip_max_pools_the_last_two_frames_of_a_frameskip_1_replay(gray):
    env = atari.Atari("pong", size=(64, 64), repeat=4, gray=gray, sticky=True, seed=11, noops=0)
    manual = ale_py.AtariEnv(game="pong", obs_type="grayscale" if gray else "rgb", frameskip=1,
                             repeat_action_probability=0.25, full_action_space=True,
                             max_num_frames_per_episode=108_000)
    obs, _ = env.reset()
    frame, _ = manual.reset(seed=11)
    np.testing.assert_array_equal(obs["image"], resize_image(frame, (64, 64)))
    rng = np.random.default_rng(0)
    pooling_mattered = False
    for _ in range(150):
        action = int(rng.integers(18))
        obs, reward, *_ = env.step(action)
        frames, rewards = [], []
        for _ in range(4):
            frame, frame_reward, *_ = manual.step(action)
            frames.append(frame)
            rewards.append(frame_reward)
        expected = resize_image(np.maximum(frames[-2], frames[-1]), (64, 64))
        np.testing.assert_array_equal(obs["image"], expected)
        assert reward == sum(rewards)
        pooling_mattered |= not np.array_equal(expected, resize_image(frames[-1], (64, 64)))
    assert pooling_mattered  # the ball and paddles move between the two frames


def test_reset_plays_1_to_30_random_noops():
    env = atari.Atari("pong", seed=0)
    counts = []
    for seed in range(12):
        env.reset(seed=seed)
        counts.append(env._ale.getEpisodeFrameNumber())
    assert all(1 <= count <= 30 for count in counts) and len(set(counts)) > 3


def test_lives_option_ends_the_episode_at_a_life_loss():
    for lives in (True, False):
        env = atari.Atari("breakout", repeat=4, lives=lives, seed=0)
        env.reset()
        rng = np.random.default_rng(0)
        start = env._ale.lives()
        for _ in range(3000):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(18)))
            if env._ale.lives() < start:
                break
        assert env._ale.lives() == start - 1  # a life was lost in this step
        assert terminated is lives and not truncated


@pytest.mark.parametrize("lives", [True, False])
def test_a_lost_life_ends_the_step_at_its_frame_with_lives(lives):
    # With `lives` the episode ends at the frame that lost the life, not after the rest of the frame skip.
    env = atari.Atari("breakout", repeat=4, lives=lives, seed=0)
    env.reset()
    inner, frames = env._ale_env.step, []  # the lives after each emulator frame of the agent step

    def step(action):
        result = inner(action)
        frames.append(env._ale.lives())
        return result

    env._ale_env.step = step
    rng = np.random.default_rng(0)
    for _ in range(3000):
        start = env._ale.lives()
        frames.clear()
        terminated = env.step(int(rng.integers(18)))[2]
        if env._ale.lives() < start:
            break
    assert terminated is lives
    if lives:
        assert frames[-1] == start - 1 and all(count == start for count in frames[:-1])
    else:
        assert len(frames) == 4


def test_frame_cap_ends_the_episode_as_terminal(monkeypatch):
    monkeypatch.setattr(atari, "MAX_FRAMES", 40)
    env = atari.Atari("pong", repeat=4, seed=0, noops=0)
    env.reset()
    ends = [env.step(0)[2:4] for _ in range(10)]  # 10 agent steps = 40 frames
    assert ends[-1] == (True, False) and not any(any(end) for end in ends[:-1])


def test_unknown_game_and_bad_repeat_are_rejected():
    with pytest.raises(EnvError, match="repeat"):
        atari.make("atari_pong", repeat=0)
    with pytest.raises(EnvError, match="unknown task"):
        make_env("atari_tetris")
