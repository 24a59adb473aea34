"""`director eval`: episodes with mode actions from a saved run, summary.json and videos."""

import json
import os
import shutil

import imageio.v3 as iio
import numpy as np
import pytest
import torch

import director
from director import cli
from director.checkpoint import CheckpointDir
from director.lock import LogdirLock
from director.run.evaluate import EpisodeCollector, split_quota


def train_args(logdir, agent, steps):
    return ["train", "--configs", "pinpad", "debug", "--agent", agent, "--task", "pinpad_three",
            "--logdir", str(logdir), "--device", "cpu", "--threads", "1", "--env.length", "20",
            "--train.train_fill", "40", "--train.eval_fill", "0", "--train.train_every", "10",
            "--train.save_every", "20", "--train.log_every", "1000", "--steps", str(steps)]


@pytest.fixture(scope="module")
def random_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("random") / "run"
    assert cli.main(train_args(logdir, "random", 100)) == 0
    return logdir


@pytest.fixture(scope="module")
def dreamer_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("dreamer") / "run"
    assert cli.main(train_args(logdir, "dreamer", 60)) == 0
    return logdir


@pytest.fixture(scope="module")
def pendulum_runs(tmp_path_factory):
    """{agent: logdir} of tiny runs on a Box-action task, whose returns tell apart every action taken."""
    runs = {}
    for agent in ("random", "dreamer"):
        runs[agent] = tmp_path_factory.mktemp(agent) / "pendulum"
        assert cli.main(["train", "--configs", "debug", "--agent", agent, "--task", "gym:Pendulum-v1",
                         "--logdir", str(runs[agent]), "--device", "cpu", "--threads", "1", "--env.amount", "1",
                         "--env.length", "30", "--replay.chunk", "8", "--train.train_fill", "40",
                         "--train.eval_fill", "0", "--train.train_every", "20", "--steps", "60"]) == 0
    return runs


def summary(logdir):
    return json.loads((logdir / "eval" / "summary.json").read_text())


def test_split_quota_spreads_episodes_over_envs():
    assert split_quota(10, 4) == [3, 3, 2, 2]
    assert split_quota(1, 3) == [1, 0, 0]
    assert sum(split_quota(7, 2)) == 7


def test_collector_takes_each_envs_quota_of_whole_episodes_with_goal_frames():
    collector = EpisodeCollector([2, 1], video_key="image")
    # (is_first, is_last, reward) of env 0 and env 1 at each step; env 1 starts mid-episode.
    steps = [((1, 0, 0), (0, 0, 9)), ((0, 0, 1), (1, 0, 0)), ((0, 1, 2), (0, 0, 3)),
             ((1, 0, 0), (0, 1, 0)), ((0, 1, 5), (1, 0, 0)), ((1, 0, 0), (0, 1, 4))]
    for t, envs in enumerate(steps):
        first, last, reward = zip(*envs)
        obs = {"is_first": np.array(first, bool), "is_last": np.array(last, bool),
               "reward": np.array(reward, np.float32), "image": np.full((2, 4, 4, 3), t, np.uint8)}
        goal = np.full((2, 4, 4, 3), 0.5, np.float32)
        collector.add(obs, {"action": np.zeros((2, 5)), "log_goal": goal})
        assert collector.done == (t >= 4)
    assert [e["return"] for e in collector.episodes] == [3.0, 3.0, 5.0]  # env 0, env 1, env 0 again
    assert [e["length"] for e in collector.episodes] == [2, 2, 1]
    frames = np.stack(collector.episodes[1]["frames"])                     # env 1, steps 1..3
    assert frames.shape == (3, 4, 8, 3)                                    # frame | goal
    np.testing.assert_array_equal(frames[:, 0, 0, 0], [1, 2, 3])
    assert (frames[:, :, 4:] == 127).all()                                 # 0.5 * 255 -> uint8


def test_random_agent_eval_writes_a_reproducible_summary(random_run, capsys):
    newest = CheckpointDir(random_run / "checkpoints").latest()
    assert cli.main(["eval", "--logdir", str(random_run), "--episodes", "3", "--seed", "7"]) == 0
    out = capsys.readouterr().out
    first = summary(random_run)
    returns = first["returns"]
    assert first["episodes"] == 3 and len(returns) == 3 and first["lengths"] == [20, 20, 20]
    assert first["mean"] == pytest.approx(np.mean(returns)) and first["std"] == pytest.approx(np.std(returns))
    assert first["checkpoint"] == str(newest) and first["step"] == 100
    assert first["agent"] == "random" and first["videos"] == []
    assert f"return {first['mean']:.4g} ± {first['std']:.4g}" in out and "over 3 episodes" in out
    assert cli.main(["eval", "--logdir", str(random_run), "--episodes", "3", "--seed", "7"]) == 0
    assert summary(random_run)["returns"] == returns


def test_eval_runs_on_the_threads_asked_for_and_refuses_a_negative_count(random_run, capsys):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert cli.main(["eval", "--logdir", str(random_run), "--episodes", "1", "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    with pytest.raises(SystemExit):
        cli.main(["eval", "--logdir", str(random_run), "--threads", "-1"])
    assert "--threads must be >= 0, got -1" in capsys.readouterr().err


def test_dreamer_eval_with_an_older_checkpoint_another_task_and_video(dreamer_run, capsys):
    older = CheckpointDir(dreamer_run / "checkpoints").paths()[0]
    state = torch.load(older, weights_only=True)
    assert cli.main(["eval", "--logdir", str(dreamer_run), "--checkpoint", str(older), "--episodes", "2",
                     "--video", "--task", "pinpad_four", "--greedy-manager", "--device", "cpu"]) == 0
    result = summary(dreamer_run)
    assert result["step"] == state["step"] < 60 and result["checkpoint"] == str(older)
    assert result["task"] == "pinpad_four" and result["greedy_manager"] is True
    assert len(result["videos"]) == 2
    frames = iio.imread(result["videos"][0])
    assert frames.shape == (21, 64, 64, 3)  # reset + 20 steps, env frame only (Dreamer has no goal)
    # A later evaluation into the same folder leaves none of the earlier one's videos behind.
    mine = dreamer_run / "eval" / "my_notes.mp4"
    mine.write_bytes(b"")
    assert cli.main(["eval", "--logdir", str(dreamer_run), "--episodes", "1", "--video"]) == 0
    assert summary(dreamer_run)["videos"] == [str(dreamer_run / "eval" / "episode_000.mp4")]
    assert sorted(p.name for p in (dreamer_run / "eval").glob("*.mp4")) == ["episode_000.mp4", "my_notes.mp4"]
    assert cli.main(["eval", "--logdir", str(dreamer_run), "--episodes", "1"]) == 0
    assert sorted(p.name for p in (dreamer_run / "eval").glob("*.mp4")) == ["my_notes.mp4"]
    assert "removed 1 videos of an earlier evaluation" in capsys.readouterr().out


def test_director_eval_video_shows_the_goal_next_to_the_frame(tmp_path):
    logdir = tmp_path / "run"
    assert cli.main(train_args(logdir, "director", 44)) == 0  # prefill and the first update
    assert cli.main(["eval", "--logdir", str(logdir), "--episodes", "1", "--video"]) == 0
    result = summary(logdir)
    assert result["agent"] == "director" and len(result["returns"]) == 1
    assert iio.imread(result["videos"][0]).shape == (21, 64, 128, 3)  # frame | decoded goal


def test_eval_without_a_checkpoint_fails_with_a_message(tmp_path, capsys):
    assert cli.main(["eval", "--logdir", str(tmp_path)]) == 2
    assert f"error: no checkpoint in {tmp_path / 'checkpoints'}" in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_eval_on_an_unavailable_device_fails_with_a_message(random_run, capsys):
    assert cli.main(["eval", "--logdir", str(random_run), "--device", "cuda"]) == 2
    assert "CUDA is not available" in capsys.readouterr().err


def test_eval_falls_back_past_an_unusable_checkpoint_and_renames_it(dreamer_run, tmp_path):
    logdir = tmp_path / "run"
    shutil.copytree(dreamer_run, logdir)
    folder = CheckpointDir(logdir / "checkpoints")
    older, newest = folder.paths()[-2:]
    torch.save({"step": 999, "agent": {"modules": {}}}, newest)  # readable, but half an agent
    with pytest.warns(RuntimeWarning) as record:
        assert cli.main(["eval", "--logdir", str(logdir), "--episodes", "1"]) == 0
    assert "does not fit" in str(record[0].message) and "renamed" in str(record[1].message)
    assert summary(logdir)["checkpoint"] == str(older)
    assert newest.with_name(newest.name + ".unusable").exists() and folder.latest() == older


def test_eval_into_a_locked_logdir_fails_at_once_and_out_elsewhere_works(random_run, tmp_path, capsys):
    with LogdirLock(random_run, "train"):
        assert cli.main(["eval", "--logdir", str(random_run), "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert f"in use by process {os.getpid()}" in err and "--out DIR" in err
        out = tmp_path / "elsewhere"
        assert cli.main(["eval", "--logdir", str(random_run), "--episodes", "1", "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["episodes"] == 1


@pytest.mark.parametrize("agent", ["random", "dreamer"])
def test_one_seed_plays_the_same_episodes_in_director_eval_and_the_python_api(pendulum_runs, agent):
    logdir = pendulum_runs[agent]
    assert cli.main(["eval", "--logdir", str(logdir), "--episodes", "2", "--seed", "7"]) == 0
    returns = summary(logdir)["returns"]
    trained = director.load(logdir, device="cpu")
    assert trained.evaluate(episodes=2, seed=7)["returns"] == returns
    # Again: the sampling starts from the seed, not from where the last evaluation (or the checkpoint) left it.
    assert trained.evaluate(episodes=2, seed=7)["returns"] == returns
    assert trained.evaluate(episodes=2, seed=8)["returns"] != returns


def test_eval_on_a_task_of_other_spaces_says_that_the_task_is_the_cause(pendulum_runs, dreamer_run, capsys):
    logdir = pendulum_runs["dreamer"]
    with pytest.warns(RuntimeWarning, match="trying an older checkpoint"):  # none fits; none is renamed aside
        assert cli.main(["eval", "--logdir", str(logdir), "--task", "gym:MountainCarContinuous-v0"]) == 2
    err = capsys.readouterr().err
    assert "does not fit the agent" in err and "the run was trained on gym:Pendulum-v1, and --task takes a task " \
        "with the same observation and action spaces" in err
    assert not list((logdir / "checkpoints").glob("*.unusable"))
    assert cli.main(["eval", "--logdir", str(dreamer_run), "--task", "gym:CartPole-v1"]) == 2  # no image key
    err = capsys.readouterr().err
    assert "cannot build the dreamer agent" in err and "the run was trained on pinpad_three, and --task" in err


@pytest.mark.parametrize("episodes", [0, -3, 2.5, True])
def test_split_quota_refuses_a_count_it_cannot_play(episodes):
    # `run_episodes` collects until every quota is met: a negative quota would never be, zero gives no mean.
    with pytest.raises(ValueError, match="episodes must be an integer >= 1"):
        split_quota(episodes, 2)
