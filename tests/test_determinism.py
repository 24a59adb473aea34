"""Same seed on CPU -> the same run: metrics, replay episodes and weights of two `debug` runs agree.

The two runs are separate processes with different PYTHONHASHSEED values, so an order that
depends on string hashing (set iteration) would show up as a difference.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

WALL_CLOCK = ("fps",)  # metrics that measure time, not the run


def train(logdir, agent, steps, hash_seed):
    command = [sys.executable, "-m", "director.cli", "train", "--configs", "pinpad", "debug",
               "--agent", agent, "--task", "pinpad_three", "--logdir", str(logdir), "--device", "cpu",
               "--threads", "1", "--env.parallel", "none", "--train.log_every", "100", "--steps", str(steps)]
    env = dict(os.environ, PYTHONHASHSEED=str(hash_seed))
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def records(logdir):
    lines = (logdir / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k not in WALL_CLOCK} for line in lines]


def episodes(logdir):
    """The replay's episodes in the order they were written (names hold time and a random id)."""
    out = []
    for path in sorted((logdir / "replay").glob("*.npz")):
        with np.load(path) as file:
            out.append({key: file[key] for key in file.files})
    return out


@pytest.mark.parametrize("agent", ["dreamer", pytest.param("director", marks=pytest.mark.slow)])
def test_two_runs_with_the_same_seed_are_identical_for_500_steps(tmp_path, agent):
    runs = [tmp_path / "a", tmp_path / "b"]
    processes = [train(logdir, agent, 500, hash_seed) for logdir, hash_seed in zip(runs, (1, 2))]
    for process in processes:
        output, _ = process.communicate(timeout=600)
        assert process.returncode == 0, output
    first, second = map(records, runs)
    assert [r["step"] for r in first] == [2, 102, 202, 302, 402, 500]
    assert "train/model_loss" in first[-1] and any(k.startswith("report/") for k in first[-1])
    for a, b in zip(first, second):
        assert a == b, {k: (a.get(k), b.get(k)) for k in set(a) | set(b) if a.get(k) != b.get(k)}
    assert len(first) == len(second)
    replay_a, replay_b = map(episodes, runs)
    assert len(replay_a) == len(replay_b) > 0
    for a, b in zip(replay_a, replay_b):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    states = [torch.load(logdir / "checkpoints" / "ckpt_000000000500.pt", weights_only=True)["agent"]
              for logdir in runs]
    for key, value in states[0]["modules"].items():
        assert torch.equal(value, states[1]["modules"][key]), key
