"""The train loop: Every, episode statistics, and a random-agent run that resumes (docs/algorithm.md §9.2)."""

import json

import numpy as np
import pytest

from director import cli
from director.run.control import Every
from director.run.episodes import EpisodeStats


def test_every_fires_first_then_each_period_without_drift():
    every = Every(10)
    fired = [step for step in (3, 5, 12, 13, 14, 29, 33, 42, 43) if every(step)]
    # first call fires and sets last = 3; then >= 13 (last 13), >= 23 -> 29 (last 23), >= 33, >= 43
    assert fired == [3, 13, 29, 33, 43]
    assert every.last == 43


def test_every_catches_up_by_whole_periods_after_a_jump():
    every = Every(4)
    assert every(0)
    assert every(11)          # last -> 8 (0 + 2 * 4), not 11
    assert not every(11)
    assert every(12)


def test_every_zero_never_fires():
    every = Every(0)
    assert not any(every(step) for step in range(5))


def _step(reward, first=False, last=False, **logs):
    transition = {"reward": np.float32(reward), "is_first": first, "is_last": last}
    transition.update({k: np.float32(v) for k, v in logs.items()})
    return transition


def test_episode_stats_values_on_a_hand_made_episode():
    stats = EpisodeStats(sum_keys="^log_gem$", mean_keys="^log_(gem|speed)$", max_keys="^log_speed$")
    rewards = [0.0, 1.0, 0.0, 0.05, 2.0]
    gems = [0, 0, 3, 1, 0]
    speed = [0.5, 1.5, 1.0, 2.0, 0.0]
    out = None
    for t, (r, g, s) in enumerate(zip(rewards, gems, speed)):
        # a second env's episode interleaved must not leak into env 0's statistics
        assert stats.add(_step(7.0, first=t == 0, log_gem=9, log_speed=9, log_zero=0), worker=1) is None
        out = stats.add(_step(r, first=t == 0, last=t == 4, log_gem=g, log_speed=s, log_zero=0), worker=0)
        if t < 4:
            assert out is None
    assert out["episode/length"] == 4                               # steps - 1
    assert out["episode/score"] == pytest.approx(3.05)
    assert out["episode/reward_rate"] == pytest.approx(2 / 5)       # rewards >= min + 0.1: 1.0 and 2.0
    assert out["logs/sum_gem"] == pytest.approx(4.0)
    assert out["logs/mean_gem"] == pytest.approx(0.8)
    assert out["logs/mean_speed"] == pytest.approx(1.0)
    assert out["logs/max_speed"] == pytest.approx(2.0)
    assert "logs/sum_zero" not in out and "logs/max_gem" not in out  # always zero / not matched


def _records(logdir):
    return [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]


def test_random_agent_run_writes_metrics_and_replay_and_resumes(tmp_path, capsys):
    logdir = tmp_path / "run"
    args = ["train", "--configs", "pinpad", "debug", "--agent", "random", "--task", "pinpad_three",
            "--logdir", str(logdir), "--env.length", "30", "--train.log_every", "50",
            "--train.save_every", "100", "--train.video_every", "100", "--device", "cpu", "--threads", "1"]
    assert cli.main(args + ["--steps", "300"]) == 0
    first = _records(logdir)
    steps = [r["step"] for r in first]
    assert steps == sorted(set(steps)) and steps[-1] == 300
    scores = [r["episode/score"] for r in first if "episode/score" in r]
    assert scores and all(s >= 0 for s in scores)
    assert all(r["episode/length"] == 30 for r in first if "episode/length" in r)
    assert all(r["train/updates"] == 0 for r in first)  # the random agent has nothing to train
    episodes = sorted((logdir / "replay").glob("*.npz"))
    # 2 envs, 31 transitions per episode: each env finishes an episode every 31 steps of its own
    assert len(episodes) == 2 * (300 // 2 // 31)
    with np.load(episodes[0]) as episode:
        assert episode["image"].shape == (31, 64, 64, 3) and episode["is_first"][0]
    capsys.readouterr()

    assert cli.main(args + ["--steps", "500"]) == 0
    out = capsys.readouterr().out
    assert "resumed from ckpt_000000000300.pt at step 300" in out
    assert f"replay holds {len(episodes)} episodes" in out
    records = _records(logdir)
    steps = [r["step"] for r in records]
    assert steps[:len(first)] == [r["step"] for r in first]      # the first run's records stay
    assert steps == sorted(set(steps)) and steps[-1] == 500       # no step twice, continues to 500
    assert steps[len(first)] > 300
    assert len(list((logdir / "replay").glob("*.npz"))) > len(episodes)
