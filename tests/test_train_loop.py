"""The training loop (docs/algorithm.md §9.2): its phases, and a random-agent run that resumes."""

import json
import os
import pathlib
import signal
import types

import numpy as np
import pytest

from director import cli, distributed
from director import config as cfg
from director.agent import RandomAgent
from director.checkpoint import CheckpointDir
from director.logger import Logger
from director.replay import Replay
from director.run import build
from director.run.control import Interrupted
from director.run.episodes import EpisodeStats
from director.run.train import Trainer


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
    # 2 envs, 31 transitions per episode: each env finishes an episode every 31 steps of its own, and the
    # run's end keeps the 150 - 4 * 31 = 26 steps of each env's unfinished episode, so every step is kept
    assert len(episodes) == 2 * (300 // 2 // 31) + 2
    with np.load(episodes[0]) as episode:
        assert episode["image"].shape == (31, 64, 64, 3) and episode["is_first"][0]
    lengths = []
    for path in episodes:
        with np.load(path) as episode:
            lengths.append(len(episode["reward"]))
            assert episode["is_first"][0] and episode["is_last"][-1] and episode["is_last"].sum() == 1
            assert not episode["is_terminal"].any()
    assert sorted(lengths) == [26, 26] + [31] * 8 and sum(lengths) == 300
    assert "kept the envs' unfinished episodes in the replay (52 steps)" in capsys.readouterr().out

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
    assert len(list(logdir.glob("events.out.tfevents.*"))) == 1  # the resumed run continued the event file


class RecordingAgent:
    """An agent without networks that records at which env step the loop calls it, and how."""

    class Opt:
        steps, skipped = 0, 0

    def __init__(self, act_space):
        self.random = RandomAgent(act_space, 0)
        self.opt = self.Opt()
        self.trainer = None
        self.calls: list[tuple] = []

    def policy(self, obs, state=None, mode="train", video=False):
        self.calls.append(("policy", self.trainer.step, mode, video))
        outputs, _ = self.random.policy(obs)
        if video:
            outputs["log_goal"] = np.ones((len(obs["is_first"]), *obs["image"].shape[1:]), np.float32)
        return outputs, (state or 0) + 1

    def update(self, batch):
        self.calls.append(("update", self.trainer.step, batch["image"].shape[:2]))
        self.opt.steps += 1
        return {"loss": 1.0}

    def report(self, batch):
        self.calls.append(("report", self.trainer.step))
        return {"value": 2.0}

    def optimizers(self):
        return {"fake": self.opt}

    def state_dict(self):
        return {"steps": self.opt.steps}

    def load_state_dict(self, state):
        self.opt.steps = state["steps"]


def recording_trainer(tmp_path, replay_dirs=False, **overrides):
    """A Trainer of a RecordingAgent on Pin Pad with 2 envs and episodes of 20 steps (21 transitions); with
    `replay_dirs` its replays keep their episodes in tmp_path/replay and tmp_path/eval_replay and load them."""
    config = cfg.build(["pinpad", "debug"], {
        "task": "pinpad_three", "device": "cpu", "env.length": 20, "batch_size": 2, "train.steps": 80,
        "train.train_fill": 30, "train.eval_fill": 20, "train.train_every": 10, "train.log_every": 25,
        "train.save_every": 1000, "train.video_every": 1000, "train.pretrain": 2, **overrides})
    driver = build.make_driver(config)
    agent = RecordingAgent(driver.act_space)
    logger = Logger(tmp_path, terminal=False, tensorboard=False)
    replay, eval_replay = (Replay(tmp_path / name if replay_dirs else None, 1000, 12, seed=seed)
                           for seed, name in enumerate(["replay", "eval_replay"]))
    if replay_dirs:
        replay.load(), eval_replay.load()
    trainer = Trainer(agent, RandomAgent(driver.act_space, 0), replay, driver, logger,
                      CheckpointDir(tmp_path / "checkpoints"), build.settings(config), EpisodeStats("^$", "^$", "^$"),
                      eval_replay=eval_replay)
    agent.trainer = trainer
    return trainer, agent


def test_the_phases_fill_the_replays_with_random_actions_then_train_every_train_every_steps(tmp_path):
    trainer, agent = recording_trainer(tmp_path)
    driver, eval_replay = trainer.driver, trainer.eval_replay
    trainer.run()
    driver.close()
    policy = [c for c in agent.calls if c[0] == "policy"]
    updates = [c for c in agent.calls if c[0] == "update"]
    reports = [c[1] for c in agent.calls if c[0] == "report"]
    # Eval prefill: its 20 steps (and an episode of 21) are not counted; the train prefill then needs 30 steps
    # and an episode of each env: 2 envs x 21 transitions = step 42, where the agent takes over.
    assert eval_replay.episodes >= 1 and eval_replay.steps >= 20
    start = policy[0][1]
    assert start == 42 and all(mode == "train" for _, _, mode, _ in policy)
    assert agent.calls.index(policy[0]) == 2 and [u[1] for u in updates[:2]] == [42, 42]  # pretrain 2
    assert all(shape == (2, 12) for *_, shape in updates)
    # In the train phase: an update at the first transition and then every 10 env steps.
    assert [u[1] for u in updates[2:]] == [43, 53, 63, 73] and trainer.learner.updates == 6
    # Log lines after vector steps (2 env steps each) at the first one, then whenever 25 more have passed
    # (2, 28, 52, 78) and at the end; reports (a train and an eval batch) only at those while training.
    logged = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == [2, 28, 52, 78, 80]
    assert reports == [52, 52, 78, 78, 80, 80]
    assert "report/value" in logged[2] and "eval/value" in logged[2] and "report/value" not in logged[1]
    assert [r["train/updates"] for r in logged] == [0, 0, 3, 6, 6]
    assert trainer.step == 80 and trainer.logged_step == 80


@pytest.mark.parametrize("ranks", [1, 4])
def test_updates_per_env_step_are_the_same_on_more_ranks_than_train_every(tmp_path, ranks):
    # Each transition is one env step of every rank (the step grows by the ranks): with train_every 2 and 3
    # updates each time, 100 env steps make 50 x 3 updates, whether 1 rank takes them or 4 ranks 25 each.
    trainer, _ = recording_trainer(tmp_path, **{"train.train_every": 2, "train.train_steps": 3})
    trainer.driver.close()
    trainer.world = distributed.World(size=ranks)
    updates = []
    trainer._update = lambda: updates.append(trainer.step)
    for _ in range(100 // ranks):
        trainer._count({}, 0)
        trainer._update_if_due({}, 0)
    assert trainer.step == 100 and len(updates) == 150
    # Due at env steps 1, 3, 5, ...: one process updates at those steps; 4 ranks take steps 1 and 3 together.
    assert updates[:6] == ([1, 1, 1, 3, 3, 3] if ranks == 1 else [4] * 6)


def _episode_frames(directory):
    return [np.load(path)["image"].tobytes() for path in sorted(directory.glob("*.npz"))]


def test_a_run_stopped_while_prefilling_writes_other_episodes_when_started_again(tmp_path):
    # No checkpoint holds a prefill, so the same command prefills again, from the same seeds; the episodes it
    # writes must still differ from the eval replay's and from the first start's (2 envs x 21 transitions).
    first, _ = recording_trainer(tmp_path, replay_dirs=True, **{"train.train_fill": 90})

    def stop(transition, worker):
        if first.phase.name == "prefill" and first.step >= 50:
            first.lockstep.signals.signal = signal.SIGINT
    first.driver.on_step(stop)
    with pytest.raises(Interrupted, match="while prefilling"):
        first.run()
    first.driver.close()
    assert len(_episode_frames(tmp_path / "replay")) == 2 and len(_episode_frames(tmp_path / "eval_replay")) == 2
    again, agent = recording_trainer(tmp_path, replay_dirs=True, **{"train.train_fill": 90})
    again.run()
    again.driver.close()
    train, evals = _episode_frames(tmp_path / "replay"), _episode_frames(tmp_path / "eval_replay")
    assert len(evals) == 2 and len(train) >= 6
    assert not set(train) & set(evals)
    assert len(set(train)) == len(train)


def test_more_steps_after_a_run_that_ended_while_prefilling_finish_the_prefill_first(tmp_path):
    # 2 envs x 21 transitions: both envs ended an episode at step 42, but `--steps 44` ends the run before the
    # prefill's 60 steps; a longer run on the same logdir prefills to 60 before the agent acts or trains.
    short, agent = recording_trainer(tmp_path, replay_dirs=True, **{"train.steps": 44, "train.train_fill": 60})
    short.run()
    short.driver.close()
    assert short.step == 44 and short.replay.episodes == 2 and agent.calls == []
    longer, agent = recording_trainer(tmp_path, replay_dirs=True, **{"train.steps": 100, "train.train_fill": 60})
    longer.run()
    longer.driver.close()
    policy = [c[1] for c in agent.calls if c[0] == "policy"]
    updates = [c[1] for c in agent.calls if c[0] == "update"]
    assert policy[0] == 60 and updates[:3] == [60, 60, 61]  # pretrain's 2 updates, then the first train update


def test_the_metric_files_reach_the_disk_before_each_checkpoint(tmp_path, monkeypatch):
    # A power loss must not leave a checkpoint at step S without the records before S (the resumed run would
    # then have a gap): every checkpoint's fsync comes after one of metrics.jsonl and the event file.
    synced = []
    fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(os.readlink(f"/proc/self/fd/{fd}")) or fsync(fd))
    trainer, _ = recording_trainer(tmp_path, **{"train.save_every": 20})
    trainer.logger = Logger(tmp_path, terminal=False, tensorboard=True)
    trainer.run()
    trainer.driver.close()
    names = [pathlib.Path(path).name for path in synced]
    checkpoints = [i for i, name in enumerate(names) if name.startswith(".ckpt_")]  # their temporary files
    assert len(checkpoints) >= 3
    for i in checkpoints:
        assert names[i - 2] == "metrics.jsonl" and names[i - 1].startswith("events.out.tfevents.")


def test_the_first_goal_video_holds_a_whole_episode_of_the_agent(tmp_path):
    # The video clock fires in the prefill, whose episodes end where the agent takes over (step 42): the
    # episode recorded under the random agent is dropped, and the agent's first episode recorded whole.
    trainer, agent = recording_trainer(tmp_path, **{"train.steps": 100})
    videos = []
    trainer.logger.video = lambda step, name, frames: videos.append((step, name, frames))
    trainer.run()
    trainer.driver.close()
    assert [(step, name) for step, name, _ in videos] == [
        (84, "episode/policy_image"), (84, "episode/policy_image_with_goal")]
    frames, with_goal = videos[0][2], videos[1][2]
    assert frames.shape == (21, 64, 64, 3) and with_goal.shape == (21, 64, 128, 3)
    assert (with_goal[:, :, :64] == frames).all() and (with_goal[:, :, 64:] == 255).all()  # frame | goal


def test_a_resumed_run_measures_env_steps_per_second_from_its_own_start(tmp_path, monkeypatch):
    # A clock that advances one second per reading: each fps value is the env steps since the previous reading.
    seconds = iter(range(10**6))
    monkeypatch.setattr("director.run.control.time", types.SimpleNamespace(time=lambda: float(next(seconds))))
    trainer, _ = recording_trainer(tmp_path)
    trainer.run()
    trainer.driver.close()
    resumed, _ = recording_trainer(tmp_path, **{"train.steps": 120})
    resumed.run()
    resumed.driver.close()
    first = next(record for record in _records(tmp_path) if record["step"] > 80)
    assert first["fps"] == first["step"] - 80  # the 80 steps of the first process are not counted again


def test_cartpole_trains_with_auto_keys_after_a_clear_error_about_its_short_episodes(tmp_path, capsys):
    # Vector observations need no preset (auto keys); CartPole's random episodes (~20 steps) are shorter than
    # the default chunk, which stops the prefill at once with a chunk that works.
    common = ["train", "--configs", "debug", "--task", "gym:CartPole-v1", "--steps", "300", "--device", "cpu",
              "--env.amount", "1", "--train.train_fill", "150", "--train.eval_fill", "0"]
    assert cli.main(common + ["--replay.chunk", "64", "--logdir", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    chunk = err.split("--replay.chunk ")[1].split()[0]
    assert "shorter than replay.chunk=64" in err and int(chunk) < 64
    assert cli.main(common + ["--replay.chunk", chunk, "--logdir", str(tmp_path / "b")]) == 0
    records = _records(tmp_path / "b")
    assert records[-1]["step"] == 300 and records[-1]["train/updates"] > 0
    assert np.isfinite(records[-1]["train/model_loss_mean"])


@pytest.mark.parametrize("phase", ["eval prefill", "prefill"])
def test_a_prefill_whose_episodes_never_end_stops_with_a_clear_error(tmp_path, monkeypatch, phase):
    # Pin Pad without a time limit never ends an episode, and the replay keeps finished episodes only: each
    # prefill gives up after 100 x its fill (the floor lowered from 1,000 to 0 steps) instead of waiting for good.
    from director.run import episodes
    monkeypatch.setattr(episodes, "PATIENCE_FLOOR", 0)
    fills = {"train.eval_fill": 10, "train.train_fill": 1000} if phase == "eval prefill" else {
        "train.eval_fill": 0, "train.train_fill": 10}
    trainer, agent = recording_trainer(tmp_path, **{"env.length": 10**9, "train.steps": 5000, **fills})
    try:
        with pytest.raises(episodes.EndlessEpisodes, match=rf"^the {phase} took 1,002 env steps and its replay still "
                           r"holds no finished episode of at least replay.chunk=12 steps .*--env.length N"):
            trainer.run()
    finally:
        trainer.driver.close()
    assert issubclass(episodes.EndlessEpisodes, cfg.ConfigError)  # the CLI prints it as one line with exit status 2
    assert not [c for c in agent.calls if c[0] == "update"]
