from director import cli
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
    assert "not installed: pip install 'director-rl[crafter]'" in out
    assert "crafter_reward" in out and "obs:" not in out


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
