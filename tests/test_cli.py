import pytest

from director import cli
from director import config as cfg
from director.envs import SUITES


def test_envs_lists_tasks_with_spaces(capsys):
    assert cli.main(["envs", "pinpad"]) == 0
    out = capsys.readouterr().out
    assert "pinpad (installed)" in out
    for n in ("three", "four", "five", "six", "seven", "eight"):
        line = next(row for row in out.splitlines() if f"pinpad_{n} " in row)
        assert "image uint8[64, 64, 3]" in line and "Discrete(5)" in line


def test_envs_names_the_missing_extra(capsys, monkeypatch):
    monkeypatch.setattr(type(SUITES["crafter"]), "missing", lambda self: ["crafter"])
    assert cli.main(["envs", "crafter"]) == 0
    out = capsys.readouterr().out
    assert "not installed: `pip install 'director-rl[crafter]'`" in out
    assert "crafter_reward" in out and "obs:" not in out


def test_envs_says_when_deepmind_lab_is_missing_and_how_to_build_it(capsys, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "deepmind_lab", None)  # as if it were not installed
    assert cli.main(["envs", "dmlab", "--no-spaces"]) == 0
    out = capsys.readouterr().out
    assert "dmlab (not installed: DeepMind Lab has no pip package" in out and "bazel" in out
    assert "director-rl[None]" not in out


def test_unknown_command_and_bad_config_fail_cleanly(capsys):
    assert cli.main(["trian"]) == 2
    assert "unknown command 'trian'" in capsys.readouterr().err
    assert cli.main(["train", "--rssm.detr", "3", "--logdir", "/nonexistent/x"]) == 2
    assert "did you mean rssm.deter" in capsys.readouterr().err


def test_help_lists_commands(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("train", "eval", "viz", "bench", "envs"):
        assert f"director {command}" in out


def test_a_value_the_agent_cannot_be_built_from_fails_cleanly_before_training(tmp_path, capsys):
    # Unknown names inside the agent's config are found when the networks are built: still exit 2, no traceback.
    common = ["--configs", "pinpad", "debug", "--env.parallel", "none", "--env.amount", "1", "--steps", "50"]
    assert cli.main(["train", *common, "--goal_reward", "cosine_maxx", "--logdir", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "unknown goal_reward 'cosine_maxx'; known: cosine_max" in err and "Traceback" not in err
    assert cli.main(["train", *common, "--expl_rew", "disag", "--logdir", str(tmp_path / "b")]) == 2
    assert "expl_rew: only 'adver' is implemented" in capsys.readouterr().err
    assert not (tmp_path / "a" / "replay").exists() or not any((tmp_path / "a" / "replay").iterdir())


def test_version_and_train_help(capsys):
    from director import __version__
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"director {__version__}"
    for flag in ("--help", "-h"):
        assert cli.main(["train", flag]) == 0
        out = capsys.readouterr().out
        assert out.startswith("usage: director train")
        for preset in cfg.presets():
            if preset not in ("defaults", "ranges"):
                line = next(row for row in out.splitlines() if row.strip().startswith(preset + " "))
                assert len(line.split()) > 2  # the preset's one line
        assert "--replay.chunk" in out and "(default: 64)" in out and "regex over dotted paths" in out
        assert "director keys" in out and "docs/config_keys.md" in out


@pytest.mark.parametrize("command", ["envs", "keys"])
def test_a_pattern_that_is_not_a_regex_is_one_line(command, capsys):
    assert cli.main([command, "["]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: the pattern '[' is not a regular expression") and "Traceback" not in err


def test_keys_lists_defaults_and_meanings(capsys):
    assert cli.main(["keys", r"^replay\.chunk$"]) == 0
    assert capsys.readouterr().out == ("replay.chunk = 64\n    length T of the sampled sequences; episodes shorter "
                                       "than a chunk are not kept\n")


def test_keys_says_when_no_key_matches_and_names_the_near_ones(capsys):
    assert cli.main(["keys", "detr"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("error: no config key matches 'detr'; did you mean rssm.deter")


def test_python_dash_m_director_is_the_command_line():
    import subprocess
    import sys
    result = subprocess.run([sys.executable, "-m", "director", "--version"], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0 and result.stdout.startswith("director ")
    result = subprocess.run([sys.executable, "-m", "director", "train", "--help"], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0 and "presets" in result.stdout
