"""Crash safety: SIGKILL and resume, complete checkpoints, divergence, full or read-only disks,
crashing and hanging env workers.

The env classes below run inside forkserver workers, which import this module; its top-level
imports are kept light (no torch) so that a worker starts quickly. The tests import the rest.
"""

import contextlib
import errno
import functools
import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np
import pytest

from director.run.driver import Driver

TESTS = pathlib.Path(__file__).resolve().parent
ROOT = TESTS.parent


# --------------------------------------------------------------------------- test envs

class FlakyEnv(gym.Env):
    """8x8 frames, 2 actions, episodes of `length` steps; misbehaves once at step `fail_at`.

    `mode`: 'raise' (an exception), 'exit' (the worker process dies), 'hang' (sleeps far past any
    timeout). The marker file makes only the first worker misbehave, not its replacement.
    """

    observation_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)})
    action_space = gym.spaces.Discrete(2)

    def __init__(self, marker=None, fail_at=3, mode="raise", length=10):
        self.marker, self.fail_at, self.mode, self.length = marker, fail_at, mode, length
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return {"image": np.zeros((8, 8, 3), np.uint8)}, {}

    def step(self, action):
        self.t += 1
        if self.marker is not None and self.t == self.fail_at and not os.path.exists(self.marker):
            pathlib.Path(self.marker).touch()
            if self.mode == "raise":
                raise RuntimeError("FlakyEnv failed on purpose")
            if self.mode == "exit":
                os._exit(3)
            time.sleep(600)
        image = np.full((8, 8, 3), self.t, np.uint8)
        return {"image": image}, 1.0, False, self.t >= self.length, {}


class BrokenEnv(FlakyEnv):
    """Raises at step `fail_at` of every episode, in every worker."""

    def step(self, action):
        if self.t + 1 == self.fail_at:
            raise RuntimeError("BrokenEnv always fails")
        return super().step(action)


class NanObservation(FlakyEnv):
    """A float observation `x` besides the image; NaN at step `fail_at` (0: the reset) of the episodes in
    `bad_episodes` (counted from 0), or of every episode when `bad_episodes` is None."""

    observation_space = gym.spaces.Dict({"image": FlakyEnv.observation_space["image"],
                                         "x": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)})

    def __init__(self, fail_at=3, length=10, bad_episodes=None):
        super().__init__(fail_at=fail_at, length=length)
        self.bad_episodes, self.episode = bad_episodes, -1

    def reset(self, *, seed=None, options=None):
        self.episode += 1
        obs, info = super().reset(seed=seed)
        bad = self.fail_at == 0 and (self.bad_episodes is None or self.episode in self.bad_episodes)
        return {**obs, "x": np.array([0.0, np.nan if bad else 0.0], np.float32)}, info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        bad = self.bad_episodes is None or self.episode in self.bad_episodes
        x = np.array([self.t, np.nan if bad and self.t == self.fail_at else 0.0], np.float32)
        return {**obs, "x": x}, reward, terminated, truncated, info


def poison_replay_samples():
    """Every batch the replay samples has NaN rewards: every world-model loss is non-finite. (The driver
    keeps a NaN that an env returns out of the replay, so a batch is poisoned here instead.)"""
    from director.replay import Replay
    sample = Replay.sample

    def nan_sample(self, batch, out=None):
        out = sample(self, batch, out)
        out["reward"] = np.full_like(out["reward"], np.nan)
        return out
    Replay.sample = nan_sample


# --------------------------------------------------------------------------- helpers

def debug_config(logdir, **overrides):
    from director import config as cfg
    values = {"agent": "dreamer", "task": "pinpad_three", "device": "cpu", "threads": 1,
              "logdir": str(logdir), "env.length": 20, "train.train_fill": 40, "train.eval_fill": 20,
              "train.train_every": 10, "train.log_every": 20, "train.save_every": 40, "train.video_every": 40,
              "train.steps": 80}
    values.update(overrides)
    return cfg.build(["pinpad", "debug"], values)


def build(config, logdir):
    from director.logger import Logger
    from director.run.build import build_trainer, make_driver, setup_torch
    device = setup_torch(config)
    logger = Logger(logdir, terminal=False, tensorboard=False, videos=False)
    return build_trainer(config, logdir, logger, make_driver(config), device)


def assert_same(a, b, where="state"):
    """Nested dicts/lists/tuples of tensors, arrays and plain values are equal."""
    import torch
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True, msg=where)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


def check_logdir(logdir, allow_cut_last_line=False):
    """No file of the run is truncated or corrupt; returns (metric steps, checkpoint steps)."""
    import torch

    from director import config as cfg
    cfg.Config.load(logdir / "config.yaml")
    lines = (logdir / "metrics.jsonl").read_text().splitlines()
    records = []
    for i, line in enumerate(lines):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            assert allow_cut_last_line and i == len(lines) - 1, f"metrics.jsonl line {i + 1} is corrupt"
    steps = [r["step"] for r in records]
    assert all(b > a for a, b in zip(steps, steps[1:])), f"metric steps do not strictly increase: {steps}"
    for folder in ("replay", "eval_replay"):
        for path in (logdir / folder).glob("[!.]*.npz"):
            with np.load(path) as episode:
                lengths = {key: len(episode[key]) for key in episode.files}
            assert set(lengths.values()) == {int(path.stem.rsplit("-", 1)[1])}, path
    checkpoint_steps = []
    for path in sorted((logdir / "checkpoints").glob("ckpt_*.pt")):
        state = torch.load(path, weights_only=True)
        assert int(path.stem.split("_")[1]) == state["step"]
        checkpoint_steps.append(state["step"])
    return steps, checkpoint_steps


def parse_line(line):
    try:
        return json.loads(line)
    except json.JSONDecodeError:
        return None  # the line a kill cut short (check_logdir allows it only last)


def partial_files(logdir):
    return sorted(p for p in pathlib.Path(logdir).rglob("*.tmp"))


# --------------------------------------------------------------------------- SIGKILL and resume

def test_sigkill_at_a_random_point_after_a_checkpoint_then_resume(tmp_path):
    seed = random.randrange(2**31)
    delay = random.Random(seed).uniform(0.0, 5.0)
    logdir = tmp_path / "run"
    command = [sys.executable, "-m", "director.cli", "train", "--configs", "pinpad", "debug",
               "--agent", "dreamer", "--task", "pinpad_three", "--env.length", "100", "--device", "cpu",
               "--threads", "1", "--logdir", str(logdir), "--train.save_every", "60", "--train.video_every", "60",
               "--train.log_every", "60"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(tmp_path / "first.log", "w") as out:
        process = subprocess.Popen(command + ["--steps", "1000000"], stdout=out, stderr=subprocess.STDOUT,
                                   cwd=tmp_path, env=env)
        try:
            deadline = time.monotonic() + 240
            while not list((logdir / "checkpoints").glob("ckpt_*.pt")):
                assert process.poll() is None, (tmp_path / "first.log").read_text()
                assert time.monotonic() < deadline, "no checkpoint appeared"
                time.sleep(0.1)
            time.sleep(delay)
        finally:
            process.send_signal(signal.SIGKILL)
            process.wait()
    context = f"(killed {delay:.2f} s after the first checkpoint; random seed {seed})"

    _, checkpoint_steps = check_logdir(logdir, allow_cut_last_line=True)
    last = max(checkpoint_steps)
    last_path = logdir / "checkpoints" / f"ckpt_{last:012d}.pt"
    before = {p.name for p in (logdir / "replay").glob("[!.]*.npz")
              if p.stat().st_mtime <= last_path.stat().st_mtime}
    kept = [r for r in map(parse_line, (logdir / "metrics.jsonl").read_text().splitlines())
            if r is not None and r["step"] <= last]

    result = subprocess.run(command + ["--steps", str(last + 150)], capture_output=True, text=True,
                            cwd=tmp_path, env=env, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"resumed from {last_path.name} at step {last:,}" in result.stdout, context
    steps, checkpoint_steps = check_logdir(logdir)
    assert partial_files(logdir) == [], context
    assert max(checkpoint_steps) == last + 150, context               # training went past the checkpoint
    assert steps[-1] == last + 150 and any(last < s < last + 150 for s in steps), context
    records = [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]
    assert [r for r in records if r["step"] <= last] == kept, context  # the history up to it is untouched
    assert before <= {p.name for p in (logdir / "replay").glob("[!.]*.npz")}, context


def test_a_resume_after_sigkill_keeps_the_unfinished_episodes_the_checkpoint_counts(tmp_path):
    # Two envs with 400-step episodes: the prefill ends with the first two (802 steps), and every checkpoint
    # after it falls inside the next two, which only the checkpoint's own copy of them (replay/unfinished) holds.
    logdir = tmp_path / "run"
    command = [sys.executable, "-m", "director.cli", "train", "--configs", "pinpad", "debug",
               "--agent", "random", "--task", "pinpad_three", "--env.length", "400", "--replay.size", "100000",
               "--device", "cpu", "--threads", "1", "--logdir", str(logdir), "--train.save_every", "100"]
    with open(tmp_path / "first.log", "w") as out:
        process = subprocess.Popen(command + ["--steps", "1000000"], stdout=out, stderr=subprocess.STDOUT,
                                   cwd=tmp_path)
        try:
            deadline = time.monotonic() + 240
            # The prefill's end writes one at 804; the next, at 900, has 48 steps of each env's episode.
            while not any(int(p.stem[5:]) >= 900 for p in (logdir / "checkpoints").glob("ckpt_*.pt")):
                assert process.poll() is None, (tmp_path / "first.log").read_text()
                assert time.monotonic() < deadline, "no checkpoint appeared"
                time.sleep(0.02)
        finally:
            process.send_signal(signal.SIGKILL)
            process.wait()
    _, checkpoint_steps = check_logdir(logdir, allow_cut_last_line=True)
    last = max(checkpoint_steps)
    assert 900 <= last < 1602, last  # inside the second episodes
    assert list((logdir / "replay" / "unfinished").glob("worker*.npz"))

    result = subprocess.run(command + ["--steps", str(last)], capture_output=True, text=True, cwd=tmp_path,
                            timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    held = next(line for line in result.stdout.splitlines() if "replay holds" in line)
    episodes, steps = (int(word.replace(",", "")) for word in held.split()[3:6:2])
    recovered = int(held.split("(")[1].split()[0].replace(",", ""))
    assert episodes == 4 and steps >= last and recovered == steps - 802, held  # nothing the checkpoint counts lost
    assert not list((logdir / "replay" / "unfinished").glob("*.npz"))  # ended into episode files
    lengths = sorted(int(p.name.rsplit("-", 1)[1][:-4]) for p in (logdir / "replay").glob("[!.]*.npz"))
    assert lengths[-2:] == [401, 401] and sum(lengths[:2]) == recovered, lengths

def test_ctrl_c_saves_a_checkpoint_at_the_current_step_and_exits_cleanly(tmp_path):
    logdir = tmp_path / "run"
    command = [sys.executable, "-m", "director.cli", "train", "--configs", "pinpad", "debug",
               "--agent", "random", "--task", "pinpad_three", "--env.length", "20", "--device", "cpu",
               "--threads", "1", "--logdir", str(logdir), "--train.save_every", "200"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    process = subprocess.Popen(command + ["--steps", "100000000"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env)
    try:
        deadline = time.monotonic() + 240
        while not list((logdir / "checkpoints").glob("ckpt_*.pt")):
            assert process.poll() is None and time.monotonic() < deadline, process.communicate()
            time.sleep(0.1)
        time.sleep(0.5)
    finally:
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=120)
    assert process.returncode == 130 and "Traceback" not in err, out + err
    line = next(line for line in out.splitlines() if "stopped by SIGINT at step" in line)
    step = int(line.split("at step ")[1].split(";")[0].replace(",", ""))
    _, checkpoint_steps = check_logdir(logdir)
    assert max(checkpoint_steps) == step and f"ckpt_{step:012d}.pt" in line

    result = subprocess.run(command + ["--steps", str(step + 100)], capture_output=True, text=True,
                            cwd=tmp_path, env=env, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"resumed from ckpt_{step:012d}.pt at step {step:,}" in result.stdout
    steps, _ = check_logdir(logdir)
    assert steps[-1] == step + 100


# --------------------------------------------------------------------------- complete checkpoints

def test_checkpoint_restores_every_part_of_the_training_state(tmp_path):
    import torch
    logdir = tmp_path / "run"
    config = debug_config(logdir)
    first = build(config, logdir)
    first.run()
    rng = torch.get_rng_state()
    state = first.state_dict()
    assert first.learner.updates > 1 and first.driver.state is not None
    assert list(state) == ["step", "updates", "every", "agent", "random_agent", "replay", "torch_rng", "logged_step",
                           "nonfinite_updates", "driver", "episodes", "pending", "cuda_rng", "config", "eval_replay",
                           "videos"]

    second = build(config, logdir)
    assert second.restore()
    assert_same(second.state_dict()["agent"], state["agent"], "agent")  # weights, Adam, norms, counters
    assert torch.equal(torch.get_rng_state(), rng)
    for name in ("step", "updates", "nonfinite_updates", "logged_step", "every", "episodes", "pending",
                 "driver", "config", "videos"):
        assert_same(second.state_dict()[name], state[name], name)
    assert_same(second.replay.sample(4), first.replay.sample(4), "replay sample")
    assert_same(second.eval_replay.sample(4), first.eval_replay.sample(4), "eval replay sample")
    obs = {"is_first": np.zeros(3, bool)}
    assert_same(second.random_agent.policy(obs)[0], first.random_agent.policy(obs)[0], "random actions")

    # The next update is the same on both: optimiser moments, normalisers, AutoAdapt scales and
    # slow-critic counters all came back.
    batch = first.replay.sample(config.batch_size)
    torch.set_rng_state(rng)
    metrics_first = first.agent.update(batch)
    torch.set_rng_state(rng)
    metrics_second = second.agent.update(batch)
    assert_same(metrics_second, metrics_first, "metrics")
    assert_same(second.agent.state_dict(), first.agent.state_dict(), "agent after an update")
    second.driver.close()
    first.driver.close()


def test_restart_removes_partial_writes_and_a_cut_metrics_line(tmp_path):
    from director import checkpoint as ckpt
    from director.logger import JSONLOutput
    (tmp_path / "replay").mkdir()
    leftovers = [tmp_path / "replay" / ".x.npz.ab12.tmp", tmp_path / ".config.yaml.cd34.tmp"]
    for path in leftovers:
        path.write_bytes(b"half")
    (tmp_path / "replay" / "keep.npz").write_bytes(b"x")
    assert sorted(ckpt.remove_partial_writes(tmp_path)) == sorted(leftovers)
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] == ["keep.npz"]

    (tmp_path / "metrics.jsonl").write_text('{"step": 1}\n{"step": 2}\n{"step": 3}\n{"step": 4, "a')
    assert JSONLOutput(tmp_path).truncate_after(2) == 2
    assert (tmp_path / "metrics.jsonl").read_text() == '{"step": 1}\n{"step": 2}\n'


# --------------------------------------------------------------------------- non-finite losses

def test_nonfinite_updates_are_counted_and_divergence_stops_with_a_checkpoint(tmp_path, monkeypatch):
    from director.run.learner import TrainingDiverged

    def poison(trainer, updates):
        sample = trainer.replay.sample
        calls = {"n": 0}

        def nan_sample(batch):
            out = sample(batch)
            calls["n"] += 1
            if calls["n"] in updates:
                out["reward"] = np.full_like(out["reward"], np.nan)
            return out
        monkeypatch.setattr(trainer.replay, "sample", nan_sample)

    logdir = tmp_path / "some"
    trainer = build(debug_config(logdir, **{"train.steps": 100, "train.log_every": 1000}), logdir)
    poison(trainer, updates={2, 3})  # two of the updates see NaN rewards
    trainer.run()
    last = json.loads((logdir / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["train/nonfinite_updates"] == 2 and last["train/updates"] > 3
    trainer.driver.close()

    logdir = tmp_path / "all"
    trainer = build(debug_config(logdir, **{"train.max_nonfinite": 3, "train.steps": 1000}), logdir)
    poison(trainer, updates=set(range(1, 100)))
    with pytest.raises(TrainingDiverged, match="the wm loss was non-finite for 3 consecutive updates"):
        trainer.run()
    trainer.driver.close()
    from director import checkpoint as ckpt
    path, state = ckpt.CheckpointDir(logdir / "checkpoints").load_latest()
    assert state["nonfinite_updates"] == 3 and state["updates"] == 3
    assert state["agent"]["optimizers"]["wm"]["skipped"] == 3
    assert path.name == f"ckpt_{state['step']:012d}.pt"


def test_a_resumed_run_counts_skipped_updates_from_zero(tmp_path):
    import torch

    from director import checkpoint as ckpt
    logdir = tmp_path / "run"
    config = debug_config(logdir, **{"train.max_nonfinite": 3})
    first = build(config, logdir)
    first.run()
    first.driver.close()
    path = ckpt.CheckpointDir(logdir / "checkpoints").latest()
    state = torch.load(path, weights_only=True)
    for optimizer in state["agent"]["optimizers"].values():
        optimizer["skipped"] = 2  # an earlier process ended one skip short of the limit
    torch.save(state, path)

    second = build(config, logdir)
    assert second.restore()
    assert all(opt.skipped == 0 for opt in second.agent.optimizers().values())
    batch = second.replay.sample(config.batch_size)
    batch["reward"][:] = np.nan
    second.replay.sample = lambda size: batch
    second.learner.update()  # one non-finite update after the resume: no divergence
    assert second.agent.optimizers()["wm"].skipped == 1 and second.learner.diverged() is None
    second.driver.close()


def test_cli_reports_divergence_without_a_traceback(tmp_path):
    logdir = tmp_path / "run"
    args = ["train", "--configs", "pinpad", "debug", "--agent", "dreamer", "--task", "pinpad_three",
            "--logdir", str(logdir), "--device", "cpu", "--threads", "1", "--env.length", "20",
            "--train.train_fill", "40", "--train.eval_fill", "0", "--train.train_every", "10",
            "--train.max_nonfinite", "2"]
    code = (f"import sys; sys.path.insert(0, {str(TESTS)!r}); import test_crash; "
            f"test_crash.poison_replay_samples(); from director import cli; sys.exit(cli.main({args!r}))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                            timeout=300)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    last_line = result.stderr.strip().splitlines()[-1]
    assert last_line.startswith("error: the wm loss was non-finite for 2 consecutive updates"), result.stderr
    assert "with a checkpoint in" in result.stderr and list((logdir / "checkpoints").glob("ckpt_*.pt"))


# --------------------------------------------------------------------------- full or read-only disks

@contextlib.contextmanager
def unprivileged():
    """Runs the block with the effective uid of `nobody` when the tests run as root (root ignores modes)."""
    if os.geteuid() != 0:
        yield
        return
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)


def test_read_only_logdir_fails_before_any_work_with_a_clear_message():
    from director.run.build import RunFailed, train
    parent = pathlib.Path(tempfile.mkdtemp())
    try:
        parent.chmod(0o755)
        logdir = parent / "readonly"
        logdir.mkdir(mode=0o555)
        logdir.chmod(0o555)
        config = debug_config(logdir, agent="random")
        with unprivileged(), pytest.raises(RunFailed) as failure:
            train(config)
        assert str(failure.value.code) == f"error: the logdir {logdir} is not writable: Permission denied"
        assert list(logdir.iterdir()) == []
    finally:
        shutil.rmtree(parent)


def full_disk_after(monkeypatch, allowed: int):
    """The library's file writes fail with ENOSPC from write number `allowed` + 1 on, half-way through."""
    from director import checkpoint as ckpt
    real = ckpt._write_all
    calls = {"n": 0}

    def write(fd, data):
        calls["n"] += 1
        if calls["n"] > allowed:
            real(fd, bytes(data[:len(data) // 2]))
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(fd, data)
    monkeypatch.setattr(ckpt, "_write_all", write)
    return calls


@pytest.mark.parametrize("allowed, failing", [(0, "config.yaml"), (1, "eval_replay/"), (3, "metrics.jsonl"),
                                              (7, "/replay/"), (11, "checkpoints/ckpt_")])
def test_full_disk_fails_cleanly_and_leaves_no_partial_file(tmp_path, monkeypatch, allowed, failing):
    from director.run.build import RunFailed, train
    logdir = tmp_path / "run"
    config = debug_config(logdir, agent="random", **{"train.steps": 400, "train.save_every": 60})
    config.save(logdir / "config.yaml")
    calls = full_disk_after(monkeypatch, allowed)
    with pytest.raises(RunFailed) as failure:
        train(config)
    message = str(failure.value.code)
    assert message.startswith("error: cannot ") and message.endswith(": the disk is full"), message
    assert f"{logdir}/" in message and failing in message and calls["n"] == allowed + 1
    monkeypatch.undo()
    assert partial_files(logdir) == []
    if (logdir / "metrics.jsonl").exists():
        check_logdir(logdir)


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_atomic_files_get_the_mode_of_an_ordinary_new_file(tmp_path, umask):
    from director import checkpoint as ckpt
    old = os.umask(umask)
    try:
        ckpt.atomic_write_bytes(tmp_path / "a.bin", b"data")
    finally:
        os.umask(old)
    assert (tmp_path / "a.bin").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "a.bin").read_bytes() == b"data"


def test_failed_append_leaves_the_file_as_it_was(tmp_path, monkeypatch):
    from director.checkpoint import StorageError
    from director.logger import JSONLOutput
    output = JSONLOutput(tmp_path)
    output(1, {"a": 1.0})
    before = output.path.read_bytes()
    full_disk_after(monkeypatch, 0)
    with pytest.raises(StorageError, match=f"cannot append to {output.path}: the disk is full"):
        output(2, {"a": 2.0})
    assert output.path.read_bytes() == before
    (tmp_path / "new").mkdir()
    with pytest.raises(StorageError):
        JSONLOutput(tmp_path / "new")(1, {"a": 1.0})
    assert list((tmp_path / "new").iterdir()) == []  # a file the failed append created is gone again


# --------------------------------------------------------------------------- env workers

@pytest.mark.parametrize("mode", ["raise", "exit", "hang"])
def test_env_worker_that_crashes_or_hangs_is_restarted_and_counted(tmp_path, mode):
    marker = str(tmp_path / "failed_once")
    makers = [functools.partial(FlakyEnv, marker, fail_at=4, mode=mode), functools.partial(FlakyEnv)]
    seen = {0: [], 1: []}
    with Driver(makers, parallel=True, restart=True, timeout=2.0) as driver:
        driver.on_step(lambda transition, i: seen[i].append(transition))
        policy = lambda obs, state: (np.eye(2, dtype=np.float32)[np.zeros(len(obs["is_first"]), int)], state)
        for _ in range(20):
            driver.step(policy)
        assert driver.stats() == {"driver/env_restarts": 1.0, "driver/dropped_episodes": 1.0,
                                  "driver/nonfinite_obs": 0.0}
    assert os.path.exists(marker)
    firsts = [t for t, transition in enumerate(seen[0]) if transition["is_first"]]
    # env 0: reset, steps 1..3, then the failure at step 4 -> a fresh worker's reset; full episodes after
    assert firsts[:3] == [0, 4, 15]
    assert [int(t["image"][0, 0, 0]) for t in seen[0][4:15]] == list(range(11))
    assert [t for t, transition in enumerate(seen[1]) if transition["is_first"]] == [0, 11]  # unaffected


@pytest.mark.parametrize("number", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_env_workers_outlive_a_signal_to_the_process_group(number):
    # The trainer catches the signal and saves; its workers must still answer until it closes them.
    with Driver([functools.partial(FlakyEnv)] * 2, parallel=True, timeout=5.0) as driver:
        driver.step(_first_action)
        for env in driver.envs:
            os.kill(env.process.pid, number)
        time.sleep(0.5)
        for _ in range(3):
            driver.step(_first_action)
        assert all(env.process.is_alive() for env in driver.envs)
        assert driver.restarts == 0


def _first_action(obs, state):
    return np.eye(2, dtype=np.float32)[np.zeros(len(obs["is_first"]), int)], state


def test_an_env_that_always_fails_backs_off_exponentially_then_stops(monkeypatch, capsys):
    from director.run import driver as driver_module
    from director.run.driver import EnvFailed
    delays = []
    monkeypatch.setattr(driver_module, "time", type("Clock", (), {"sleep": staticmethod(delays.append)}))
    makers = [functools.partial(FlakyEnv), functools.partial(BrokenEnv, fail_at=2)]
    with Driver(makers, parallel=True, timeout=5.0, max_failures=4, backoff=0.5, max_backoff=1.5) as driver:
        driver.step(_first_action)  # resets
        with pytest.raises(EnvFailed, match=r"env 1 failed 4 times in a row .*BrokenEnv always fails"):
            for _ in range(10):
                driver.step(_first_action)
        assert driver.restarts == 3
    assert delays == [0.5, 1.0]  # before the 2nd and 3rd restart; none before the 1st
    printed = capsys.readouterr().out
    assert "env 1 crashed (RuntimeError: BrokenEnv always fails); restarting it (failure 1 in a row" in printed


def test_failures_separated_by_finished_episodes_do_not_add_up():
    makers = [functools.partial(NanObservation, fail_at=2, length=3, bad_episodes=range(0, 40, 2))]
    with Driver(makers, parallel=False, max_failures=2) as driver:
        for _ in range(60):  # 6 steps per pair: a bad episode cut at its NaN, then a finished one
            driver.step(_first_action)
        assert driver.nonfinite == 10 and driver.dropped_episodes == 10


@pytest.mark.parametrize("parallel, restart, why", [(False, True, "env.parallel is none"),
                                                    (True, False, r"restarts are off \(env.restart false\)")])
def test_a_crash_that_may_not_be_restarted_is_a_clear_error(tmp_path, parallel, restart, why):
    from director.run.driver import EnvFailed
    makers = [functools.partial(FlakyEnv, str(tmp_path / "marker"), fail_at=2)]
    with Driver(makers, parallel=parallel, restart=restart, timeout=5.0) as driver:
        driver.step(_first_action)
        with pytest.raises(EnvFailed, match=f"env 0 crashed and {why}, so it is not restarted: "
                                            r".*FlakyEnv failed on purpose"):
            driver.step(_first_action)
            driver.step(_first_action)


@pytest.mark.parametrize("parallel", [False, True])
def test_a_nonfinite_observation_is_named_and_its_episode_dropped(parallel, capsys):
    makers = [functools.partial(FlakyEnv), functools.partial(NanObservation, fail_at=3, bad_episodes=[0])]
    seen = []
    with Driver(makers, parallel=parallel, timeout=5.0) as driver:
        driver.on_step(lambda transition, i: seen.append((i, transition)) if i == 1 else None)
        for _ in range(15):
            driver.step(_first_action)
        assert driver.stats()["driver/nonfinite_obs"] == 1.0 and driver.stats()["driver/dropped_episodes"] == 1.0
        assert driver.restarts == 0  # a reset, not a restart
    assert "[driver] env 1 returned non-finite values in 'x'; dropping its episode and resetting it" \
        in capsys.readouterr().out
    assert all(np.isfinite(t["x"]).all() for _, t in seen)
    firsts = [k for k, (_, t) in enumerate(seen) if t["is_first"]]
    assert firsts == [0, 3, 14]  # steps 1, 2 of the bad episode, then a fresh episode in place of step 3


def test_an_env_that_always_returns_nan_stops_after_max_failures():
    from director.run.driver import EnvFailed
    with Driver([functools.partial(NanObservation, fail_at=0)], parallel=False, max_failures=3) as driver:
        with pytest.raises(EnvFailed, match=r"env 0 failed 3 times in a row .*non-finite values in 'x'"):
            driver.step(_first_action)


def test_driver_state_round_trip_reseeds_the_envs_deterministically():
    from director.envs import make_env
    make = functools.partial(make_env, "pinpad_three")
    policy = lambda obs, state: (np.eye(5, dtype=np.float32)[np.ones(len(obs["is_first"]), int)],
                                 {"steps": len(obs["is_first"])})

    def first_images(driver):
        seen = []
        driver.on_step(lambda transition, i: seen.append(transition["image"]))
        driver.step(policy)
        return seen

    with Driver([make] * 2, parallel=False, seed=3) as driver:
        for _ in range(5):
            driver.step(policy)
        state = driver.state_dict()
    assert state["steps"] == 5 and state["policy_state"] == {"steps": 2}
    with Driver([make] * 2, parallel=False, seed=3) as a, Driver([make] * 2, parallel=False, seed=3) as b, \
            Driver([make] * 2, parallel=False, seed=3) as fresh:
        a.load_state_dict(state)
        b.load_state_dict(state)
        assert a.steps == 5 and a.state == {"steps": 2}
        resumed = first_images(a)
        assert all(np.array_equal(x, y) for x, y in zip(resumed, first_images(b)))
        # not the episodes the run started with
        assert not all(np.array_equal(x, y) for x, y in zip(resumed, first_images(fresh)))
    with Driver([make] * 3, parallel=False, seed=3) as more:
        more.load_state_dict(state)
        assert more.state is None  # per-env state of 2 envs does not fit 3
