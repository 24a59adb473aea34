"""Which config and logdir a run gets: device presets, user config files, safe logdir names (run/resolve.py)."""

import pytest

from director import cli
from director import config as cfg
from director.run import resolve


def test_without_presets_a_cpu_run_gets_small_and_a_gpu_run_the_paper_sizes(tmp_path, capsys):
    config, _ = resolve.resolve_run([], {"device": "cpu", "logdir": str(tmp_path / "a")})
    assert config.rssm.deter == 256 and config.encoder.cnn_depth == 16  # small
    assert "presets: small (no --configs given" in capsys.readouterr().out
    assert resolve.device_presets("cuda") == () and resolve.device_presets("cuda:1") == ()
    named, _ = resolve.resolve_run(["debug"], {"device": "cpu", "logdir": str(tmp_path / "b")})
    assert named.rssm.deter == 1024 and named.rssm.units == 64  # a named preset replaces the device's


def test_a_resumed_run_does_not_claim_the_device_presets_that_it_does_not_apply(tmp_path, capsys):
    config, logdir = resolve.resolve_run(["debug"], {"device": "cpu", "logdir": str(tmp_path / "run")})
    config.save(logdir / "config.yaml") if logdir.mkdir() is None else None
    capsys.readouterr()
    again, _ = resolve.resolve_run([], {"device": "cpu", "logdir": str(logdir)})
    out = capsys.readouterr().out
    assert again == config and again.rssm.deter == 1024  # the saved debug config, not small
    assert "presets: small" not in out and "continuing the run" in out


def test_one_preset_name_given_as_a_string_is_that_preset(tmp_path):
    # director.train(configs="debug") is the debug preset, not the presets d, e, b, u, g.
    config, _ = resolve.resolve_run("debug", {"logdir": str(tmp_path / "run")})
    assert config == resolve.resolve_run(["debug"], {"logdir": str(tmp_path / "run")})[0]
    assert config.rssm.units == 64 and config.batch_size == 8


def test_a_user_config_file_merges_like_a_preset_before_the_overrides(tmp_path):
    path = tmp_path / "my.yaml"
    path.write_text("rssm: {deter: 96}\n'.*\\.units': 48\ntrain.steps: 1000\nseed: 4\n")
    config, _ = cli.resolve_run(["--configs", "debug", "--config", str(path), "--seed", "5",
                                 "--logdir", str(tmp_path / "run")])
    assert config.rssm.deter == 96 and config.actor.units == 48 and config.train.steps == 1000
    assert config.rssm.units == 48  # the file's regex came after debug's
    assert config.seed == 5         # the override came after the file
    path.write_text("rssm: {detr: 96}\n")
    with pytest.raises(cfg.ConfigError, match=r"config file .*my.yaml: unknown config key 'rssm.detr'"):
        cli.resolve_run(["--config", str(path), "--logdir", str(tmp_path / "other")])


def test_a_config_mapping_from_python_merges_like_a_config_file(tmp_path):
    # director.train(config={...}) hands the mapping over as resolve_run's file list does.
    config, _ = resolve.resolve_run(["debug"], {"seed": 5, "logdir": str(tmp_path / "run")},
                                    [{"rssm": {"deter": 96}, ".*\\.units": 48, "seed": 4}])
    assert config.rssm.deter == 96 and config.actor.units == 48 and config.seed == 5
    with pytest.raises(cfg.ConfigError, match=r"the config mapping: unknown config key 'rssm.detr'"):
        resolve.resolve_run([], {"logdir": str(tmp_path / "other")}, [{"rssm": {"detr": 96}}])


def test_default_logdir_names_are_safe_for_file_systems(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config, logdir = cli.resolve_run(["--configs", "debug", "--task", "gym:ALE/Pong-v5"])
    assert str(logdir) == "logdir/director_gym_ALE_Pong-v5" and config.logdir == str(logdir)
    assert resolve.safe_name("gym:my mod:Env-v0") == "gym_my_mod_Env-v0"
