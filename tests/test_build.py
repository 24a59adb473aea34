"""Building a run from a config (director/run/build.py): env options, the device, settings."""

import numpy as np
import pytest
import torch

from director import config as cfg
from director.distributed import World
from director.envs import EnvError
from director.run import build
from director.run.build import env_options, make_driver, resolve_device, settings


def config(**overrides):
    return cfg.build(["pinpad", "debug"], {"task": "pinpad_three", **overrides})


def test_env_options_are_those_the_maker_takes_and_any_other_that_was_changed():
    assert env_options(config()) == {"size": [64, 64], "repeat": 1, "length": 100}
    assert env_options(config(**{"env.gray": True}))["gray"] is True
    atari = env_options(config(task="atari_pong"))
    assert set(atari) == {"size", "repeat", "gray", "sticky", "lives", "length"}


def test_a_changed_option_the_task_does_not_take_fails_naming_those_it_takes():
    with pytest.raises(EnvError, match="task 'pinpad_three' takes no env option gray; it takes: size, repeat, length"):
        make_driver(config(**{"env.gray": True}))


def test_settings_come_from_the_train_block():
    s = settings(config(**{"train.save_every": 7, "train.video_every": 9, "batch_size": 3}))
    assert (s.save_every, s.video_every, s.batch_size, s.log_every) == (7, 9, 3, 300)


def test_device_resolution():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(cfg.ConfigError, match="CUDA is not available; use --device cpu or auto"):
            resolve_device("cuda:0")


@pytest.mark.parametrize("task, parallel, processes", [
    ("pinpad_three", "auto", False), ("gym:CartPole-v1", "auto", True), ("custom:mine", "auto", True),
    ("pinpad_three", "process", True), ("gym:CartPole-v1", "none", False)])
def test_auto_runs_pinpad_in_this_process_and_other_suites_in_workers(task, parallel, processes):
    assert build.env_processes(config(task=task, **{"env.parallel": parallel})) is processes


def test_threads_0_share_the_cores_among_ranks_and_leave_one_to_each_env_worker():
    in_process = config(**{"env.parallel": "auto"})
    workers = config(task="gym:CartPole-v1", **{"env.amount": 2, "env.parallel": "auto"})
    one, two_ranks = World(), World(rank=1, size=2, local_rank=1, local_size=2)
    assert build.default_threads(in_process, one, cores=16) == 16
    assert build.default_threads(workers, one, cores=16) == 14
    assert build.default_threads(workers, two_ranks, cores=16) == 6
    assert build.default_threads(in_process, two_ranks, cores=16) == 8
    assert build.default_threads(workers, one, cores=2) == 1  # never fewer than one


def test_setup_torch_sets_the_threads_unless_omp_num_threads_chose_them(monkeypatch):
    default = torch.get_num_threads()
    try:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        build.setup_torch(config(threads=0, task="gym:CartPole-v1", **{"env.amount": 2, "env.parallel": "auto"}))
        assert torch.get_num_threads() == max(1, build.TORCH_THREADS - 2)
        build.setup_torch(config(threads=3))
        assert torch.get_num_threads() == 3
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        build.setup_torch(config(threads=0))
        assert torch.get_num_threads() == 3  # torch's own setting, which follows OMP_NUM_THREADS, stays
    finally:
        torch.set_num_threads(default)


def test_env_parallel_accepts_auto_process_and_none_only():
    with pytest.raises(cfg.ConfigError, match="env.parallel='threads' is not accepted; accepted: auto, process, none"):
        cfg.check_values(config(**{"env.parallel": "threads"}))


def test_the_run_says_its_device_threads_envs_and_precision():
    run = config(**{"env.parallel": "auto"})
    with make_driver(run, amount=1) as driver:
        agent = build.make_agent(run, driver.obs_space, driver.act_space, torch.device("cpu"))
    threads = torch.get_num_threads()
    said = build.how_it_computes(run, torch.device("cpu"), agent)
    assert said == f"cpu, {threads} torch thread(s), envs in this process; precision float32: set in the config"
    gym_run = config(task="gym:CartPole-v1", **{"env.parallel": "auto"})
    assert build.how_it_computes(gym_run, torch.device("cpu"), object()) == \
        f"cpu, {threads} torch thread(s), envs in worker processes"


def test_the_eval_replay_samples_chunks_as_the_train_replay_does(tmp_path):
    from test_replay import decode, make_episode

    # With prio_starts 1 and prio_ends 0 the first chunk of a 40-step episode is drawn 9/41 of the time and the
    # last 1/41 (the defaults, prio_ends 1, would draw the last 9/41): in both replays alike.
    run = config(**{"replay.chunk": 8, "replay.prio_starts": 1.0, "replay.prio_ends": 0.0, "train.eval_fill": 100})
    replays = build.make_replays(run, tmp_path, World())
    for replay in replays:
        replay.add_episode(make_episode(40, tag=1))
        starts = np.concatenate([decode(replay.sample(500))[1] for _ in range(20)])
        assert abs(np.mean(starts == 0) - 9 / 41) < 0.03 and np.mean(starts == 32) < 0.05
    assert replays[1].directory == tmp_path / "eval_replay"
    assert build.make_replays(config(**{"train.eval_fill": 0}), tmp_path / "other", World())[1] is None
