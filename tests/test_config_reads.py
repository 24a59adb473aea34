"""Every key of the defaults is read by the code: a key that nothing reads would be a setting that does nothing.

For each preset (with `debug` sizes on top) the test builds the preset's env and agent from a tracked config and
runs one update, a few policy steps and a report; one short training run adds the keys of the run layer.
"""

import sys

import fake_deepmind_lab
import numpy as np
import pytest
import torch

from director import bench
from director import config as cfg
from director.envs import make_env
from director.run.build import env_options, make_agent, train
from director.spaces import ActionSpace

# Small enough for one update per preset in well under a second.
TINY = {"rssm.deter": 32, "batch_size": 2, "replay.chunk": 6, "worker_report_horizon": 2, "env.length": 12,
        "device": "cpu", "threads": 1}
PRESETS = [name for name in cfg.presets() if name not in (*cfg.NOT_PRESETS, "debug")]


@pytest.fixture(scope="module")
def reads():
    """{preset: the config keys its debug update, acting and report read}."""
    torch.manual_seed(0)
    found, envs = {}, {}
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(sys.modules, "deepmind_lab", fake_deepmind_lab)  # DMLab has no pip package
        for preset in PRESETS:
            config = cfg.build([preset, "debug"], TINY).tracked()
            cfg.check_values(config)
            options = env_options(config)
            if config.task not in envs:
                env = make_env(config.task, **options)
                envs[config.task] = (env.observation_space, ActionSpace(env.action_space))
                env.close()
            obs_space, act_space = envs[config.task]
            agent = make_agent(config, obs_space, act_space, torch.device("cpu"))
            rng = np.random.default_rng(0)
            agent.update(bench.synthetic_batch(obs_space, act_space, config.batch_size, config.replay.chunk, rng))
            obs = bench.policy_observations(bench.synthetic_batch(obs_space, act_space, 2, 1, rng), 2)
            state = None
            for mode in ("train", "eval"):
                _, state = agent.policy(obs, state, mode, video=True)
            agent.report(bench.synthetic_batch(obs_space, act_space, config.batch_size, config.replay.chunk, rng))
            found[preset] = config.reads
    return found


@pytest.fixture(scope="module")
def run_reads(tmp_path_factory):
    """The keys a short training run of Director reads (the run layer's: replay, train, env, logdir, ...)."""
    logdir = tmp_path_factory.mktemp("reads") / "run"
    config = cfg.build(["pinpad", "debug"], {**TINY, "logdir": str(logdir), "train.steps": 40, "train.train_fill": 24,
                                             "train.eval_fill": 24, "train.train_every": 8, "train.log_every": 20,
                                             "env.amount": 1}).tracked()
    cfg.check_values(config)
    train(config)
    return config.reads


def test_every_default_key_is_read(reads, run_reads):
    unread = set(cfg.defaults().flat) - set().union(run_reads, *reads.values())
    assert not unread, f"default config keys that no preset's update, acting, report or run reads: {sorted(unread)}"


def test_tracking_records_leaves_and_whole_subtrees():
    config = cfg.defaults().tracked()
    assert config.reads == set()
    assert config.rssm.deter == 1024 and config.retnorm.to_dict()["impl"] == "std"
    assert config["train"]["steps"] > 0
    assert config.reads == {"rssm.deter", "retnorm.impl", "retnorm.decay", "retnorm.max", "train.steps"}
    assert config.update({"seed": 3}).seed == 3 and "seed" in config.reads  # updates keep the record
    assert cfg.defaults().to_dict() and cfg.defaults().reads == set()       # untracked configs record nothing
