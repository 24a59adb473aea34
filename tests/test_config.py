import re

import pytest
import yaml

from director import config as cfg
from director.cli import resolve_run


def test_defaults_hold_reference_values():
    c = cfg.defaults()
    assert c.rssm.deter == 1024 and c.rssm.stoch == 32 and c.rssm.classes == 32
    assert c.model_opt.lr == 1e-4 and c.model_opt.eps == 1e-6 and c.model_opt.clip == 100.0
    assert c.imag_horizon == 16 and c.discount == 0.99 and c.return_lambda == 0.95
    assert c.env_skill_duration == 8 and c.skill_shape == [8, 8]
    assert c.manager_rews.expl == 0.1 and c.worker_rews.goal == 1.0
    assert c.replay.chunk == 64 and c.batch_size == 16 and c.train.train_every == 16


def test_presets_apply_in_order():
    a = cfg.build(["debug", "small"])
    b = cfg.build(["small", "debug"])
    assert a.rssm.units == 256 and a.batch_size == 8  # small sets units, not batch
    assert b.rssm.units == 64
    assert a.rssm.deter == 256 and b.rssm.deter == 256  # debug keeps deter


def test_debug_regex_touches_only_matching_keys():
    c = cfg.build(["debug"])
    assert c.actor.layers == 2 and c.critic.units == 64 and c.goal_decoder.layers == 2
    assert c.rssm.units == 64 and c.rssm.deter == 1024
    assert c.encoder.mlp_layers == 4 and c.encoder.mlp_units == 512  # not `.layers`
    assert c.model_opt.wd == 0.0 and c.actor_opt.wd == 0.0


def test_overrides_dotted_and_regex():
    names, overrides = cfg.parse_overrides(
        ["--configs", "pinpad", "small", "--rssm.deter", "512", r"--.*\.units", "128",
         "--train.log_keys_video", "image", "depth", "--steps", "1e4"], {"steps": "train.steps"})
    assert names == ["pinpad", "small"]
    c = cfg.build(names, overrides)
    assert c.rssm.deter == 512
    assert c.actor.units == 128 and c.rssm.units == 128 and c.reward_head.units == 128
    assert c.encoder.mlp_units == 256  # untouched by the regex
    assert c.train.log_keys_video == ["image", "depth"]
    assert c.train.steps == 10000 and isinstance(c.train.steps, int)



def test_command_line_words_are_read_by_the_keys_type_and_strings_stay_as_typed():
    argv = ["--logdir", "12:30", "--encoder.mlp_keys", "[xy]", "--logger.wandb_project", "no",
            "--task", "2024-01-01", "--batch_size", "010", "--env.size", "[32, 48]", "--slow_target", "off",
            "--train.log_keys_video", "1.50", "--model_opt.lr", "1_000"]
    c = cfg.build([], cfg.parse_overrides(argv)[1])
    assert (c.logdir, c.encoder.mlp_keys, c.logger.wandb_project, c.task) == ("12:30", "[xy]", "no", "2024-01-01")
    assert c.batch_size == 10 and c.env.size == [32, 48] and c.slow_target is False  # YAML 1.1: 8, ..., False
    assert c.train.log_keys_video == ["1.50"] and c.model_opt.lr == 1000.0
    spelled = cfg.build([], cfg.parse_overrides(["--discount", ".inf", "--actor_opt.lr", "inf",
                                                 "--batch_size", "0x10"])[1])  # YAML's and Python's spellings
    assert spelled.discount == float("inf") and spelled.actor_opt.lr == float("inf") and spelled.batch_size == 16
    with pytest.raises(cfg.ConfigError, match="train.expl_until' was removed"):
        cfg.build([], cfg.parse_overrides(["--train.expl_until", "5"])[1])
    assert cfg.build([], cfg.parse_overrides(["--train.expl_until", "0"])[1]) == cfg.defaults()  # its only value


def test_an_image_size_of_one_number_is_refused_with_the_key_named():
    with pytest.raises(cfg.ConfigError, match=r"env.size=\[32\].*two integers"):
        cfg.check_values(cfg.build([], {"env.size": 32}))

def test_type_errors():
    with pytest.raises(cfg.ConfigError, match="rssm.deter.*expects int"):
        cfg.build([], {"rssm.deter": "big"})
    with pytest.raises(cfg.ConfigError, match="expects bool"):
        cfg.build([], {"slow_target": 3})
    with pytest.raises(cfg.ConfigError, match="expects int"):
        cfg.build([], {"batch_size": 2.5})
    c = cfg.build([], {"discount": 1, "model_opt.lr": "3e-4"})
    assert c.discount == 1.0 and isinstance(c.discount, float) and c.model_opt.lr == 3e-4


def test_unknown_key_names_nearest():
    with pytest.raises(cfg.ConfigError, match="unknown config key 'rssm.detr'.*rssm.deter"):
        cfg.build([], {"rssm.detr": 3})
    with pytest.raises(cfg.ConfigError, match="unknown preset 'smal'"):
        cfg.build(["smal"])
    with pytest.raises(cfg.ConfigError, match="group of keys"):
        cfg.build([], {"rssm": 3})


def test_a_misspelt_preset_or_a_key_without_its_group_names_the_near_ones():
    with pytest.raises(cfg.ConfigError, match=r"unknown preset 'smal'; did you mean small\? known: small, "):
        cfg.build(["smal"])
    with pytest.raises(cfg.ConfigError, match=r"unknown preset 'nothing_like_it'; known: small, "):
        cfg.build(["nothing_like_it"])
    with pytest.raises(cfg.ConfigError, match=r"unknown config key 'lr'; did you mean model_opt.lr, actor_opt.lr, "
                                              r"critic_opt.lr, goal_opt.lr"):
        cfg.build([], {"lr": 3e-4})


def test_configs_without_a_preset_name_is_an_error_not_the_device_presets():
    with pytest.raises(cfg.ConfigError, match="--configs needs one or more preset names"):
        cfg.parse_overrides(["--configs", "--seed", "1"])
    with pytest.raises(cfg.ConfigError, match="--configs needs one or more preset names"):
        cfg.parse_overrides(["--seed", "1", "--configs"])
    assert cfg.parse_overrides(["--configs=debug", "small"]) == (["debug", "small"], {})


def test_a_yaml_word_read_as_a_bool_for_a_string_key_says_to_quote_it(tmp_path):
    path = tmp_path / "my.yaml"
    path.write_text("transform_rewards: off\n")  # YAML 1.1: False
    with pytest.raises(cfg.ConfigError, match=r"transform_rewards' expects str like 'off', got bool False: YAML reads "
                                              r"a bare off, on, yes, no, true or false as a bool; quote the word"):
        cfg.defaults().update(cfg.load_yaml(path))
    path.write_text("transform_rewards: 'off'\n")
    assert cfg.defaults().update(cfg.load_yaml(path)).transform_rewards == "off"


def test_config_is_immutable_and_update_returns_copy():
    c = cfg.defaults()
    with pytest.raises(AttributeError):
        c.seed = 3
    d = c.update({"seed": 3})
    assert c.seed == 0 and d.seed == 3
    assert c.diff(d) == {"seed": (0, 3)}


def test_save_and_load_round_trip(tmp_path):
    c = cfg.build(["debug"], {"seed": 5, "encoder.mlp_keys": "$^"})
    c.save(tmp_path / "config.yaml")
    assert cfg.Config.load(tmp_path / "config.yaml") == c
    # A saved file with a stale key fails with its name.
    data = yaml.safe_load((tmp_path / "config.yaml").read_text())
    data["removed_key"] = 1
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(cfg.ConfigError, match="removed_key"):
        cfg.Config.load(tmp_path / "bad.yaml")


def test_restart_uses_saved_config_and_reports_changes(tmp_path, capsys):
    logdir = tmp_path / "run"
    config, path = resolve_run(["--configs", "debug", "--logdir", str(logdir), "--seed", "3"])
    config.save(path / "config.yaml")
    capsys.readouterr()
    # Same logdir, no presets: the saved config (debug, seed 3) is used as it is.
    again, _ = resolve_run(["--logdir", str(logdir)])
    assert again == config and again.batch_size == 8
    # An override on restart changes the saved value and is reported.
    changed, _ = resolve_run(["--logdir", str(logdir), "--steps", "500"])
    assert changed.train.steps == 500 and changed.seed == 3
    assert "train.steps" in capsys.readouterr().out


def test_value_checks():
    with pytest.raises(cfg.ConfigError, match="agent"):
        resolve_run(["--agent", "dremer", "--logdir", "/nonexistent/x"])
    from director.envs import EnvError
    with pytest.raises(EnvError, match="unknown task 'pinpd_three'; known: pinpad_three"):
        resolve_run(["--task", "pinpd_three", "--logdir", "/nonexistent/x"])


def test_every_numeric_key_has_a_range_that_its_defaults_and_presets_meet():
    defaults = cfg.defaults()
    numeric = cfg.numeric_keys(defaults)
    assert "discount" in numeric and "env.size" in numeric and "seed" in numeric
    assert [key for key in numeric if cfg.range_of(key) is None] == []
    unused = [pattern for pattern in cfg.ranges()
              if not any(key == pattern or re.fullmatch(pattern, key) for key in numeric)]
    assert unused == []  # no range for a key that is gone
    for name in cfg.presets():
        if name not in cfg.NOT_PRESETS:
            cfg.check_ranges(cfg.build([name]))


def test_intervals_include_and_exclude_their_ends_and_refuse_inf_and_nan():
    closed, open_ = cfg.Interval.parse("[0, 1]"), cfg.Interval.parse("(0, inf)")
    assert 0 in closed and 1 in closed and 1.5 not in closed and -1e-9 not in closed
    assert 0 not in open_ and 1e300 in open_ and float("inf") not in open_ and float("nan") not in open_
    with pytest.raises(cfg.ConfigError, match="not written like"):
        cfg.Interval.parse("0..1")
    with pytest.raises(cfg.ConfigError, match=r"rssm.deter=0 is out of range; accepted: an integer in \[1, inf\)"):
        cfg.check_ranges(cfg.build(["debug"], {"rssm.deter": 0}))


def test_a_seed_that_a_generator_would_refuse_is_a_config_error():
    # torch.manual_seed raised "Overflow when unpacking long long" at build for seeds of 2**64 and more.
    cfg.check_ranges(cfg.build(["debug"], {"seed": 2**32 - 1}))
    with pytest.raises(cfg.ConfigError, match=r"seed=18446744073709551616 is out of range"):
        cfg.check_ranges(cfg.build(["debug"], {"seed": 2**64}))


def test_ranges_is_not_a_preset():
    with pytest.raises(cfg.ConfigError, match="unknown preset 'ranges'"):
        cfg.build(["ranges"])


def test_a_saved_config_of_an_earlier_version_loads_under_the_new_names(tmp_path):
    old = cfg.defaults().to_dict()
    old["train"] = {k: v for k, v in old["train"].items() if k not in ("save_every", "video_every")}
    old["train"].update(eval_every=1234, expl_until=0)
    old["encdec_kl"] = old.pop("goal_beta") | {"target": 7.0}
    old["encdec_opt"] = old.pop("goal_opt")
    old["decoder"] |= {"image_dist": "mse", "inputs": ["deter", "stoch"]}
    old["env"]["discretize"] = 0
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(old))
    with pytest.warns(FutureWarning) as caught:
        config = cfg.Config.load(path)
    assert {str(w.message).split("config key ")[1].split(" ")[0] for w in caught} == {
        "'train.eval_every'", "'encdec_kl'", "'encdec_opt'"}
    assert config.train.save_every == config.train.video_every == 1234
    assert config.goal_beta.target == 7.0 and "encdec_kl" not in config and "train.expl_until" not in config
    assert config == cfg.defaults().update({"train.save_every": 1234, "train.video_every": 1234,
                                            "goal_beta.target": 7.0})


@pytest.mark.parametrize("key, value, reason", [
    ("train.expl_until", 1000, "no separate exploration policy"),
    ("decoder.image_dist", "binary", "summed squared error"),
    ("actor.inputs", ["deter"], "inputs are fixed"),
    ("env.discretize", 5, "no env discretises"),
])
def test_a_removed_key_with_another_value_than_its_only_one_fails_saying_why(key, value, reason):
    with pytest.raises(cfg.ConfigError, match=f"'{key}' was removed .*{reason}"):
        cfg.build([], {key: value})


def test_a_replay_smaller_than_one_chunk_is_refused():
    # Every kept episode is at least a chunk long, so such a replay would only ever hold the newest one.
    with pytest.raises(cfg.ConfigError, match=r"replay.size=10 is not accepted; accepted: at least replay.chunk=12"):
        cfg.check_values(cfg.build(["pinpad", "debug"], {"replay.size": 10}))
    cfg.check_values(cfg.build(["pinpad", "debug"], {"replay.size": 12}))


def test_check_values_refuses_values_outside_their_set():
    cfg.check_values(cfg.build([], {"compile": True}))
    with pytest.raises(cfg.ConfigError, match="precision"):
        cfg.check_values(cfg.build([], {"precision": "fp16"}))
    cfg.check_values(cfg.build(["pinpad", "debug"]))
