"""Building a run from a config (director/run/build.py): env options, the device, settings."""

import pytest
import torch

from director import config as cfg
from director.envs import EnvError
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
