"""The docs speak to users: every config key described, the generated key page current, no notes about the
development, no files outside the repository, and the Python API page's examples run."""

import pathlib
import re

import pytest

from director import api, config_docs

ROOT = pathlib.Path(__file__).resolve().parent.parent
TEXT = [*ROOT.glob("*.md"), *ROOT.glob("docs/*.md"), *ROOT.glob("examples/*.py"), *ROOT.glob("director/**/*.py"),
        *ROOT.glob("director/*.yaml"), ROOT / "pyproject.toml", *ROOT.glob("benchmarks/*")]
# Words of a development log or of files a user does not have. The spaces are written as [ ] so that
# a plain text search of the repository for these phrases finds only real offenders, not this list.
NOT_FOR_USERS = [r"\bspec[ ]§", r"DESIGN\.md", r"\.\./shared", r"\bshared/(spec|seed)", r"machine\.md",
                 r"\bthis[ ]session\b", r"\bsession (ended|end)s?\b", r"development machine",
                 r"\bquiet (window|moment)s?", r"became buildable", r"\bhelpers?\b.*\bbranch\b"]


def test_every_default_key_and_preset_has_a_description():
    assert config_docs.undocumented() == []


def test_a_key_without_description_is_found(monkeypatch):
    docs = dict(config_docs._docs())
    docs["keys"] = {k: v for k, v in docs["keys"].items() if k != "replay.chunk"}
    monkeypatch.setattr(config_docs, "_docs", lambda: docs)
    assert config_docs.undocumented() == ["replay.chunk"]


def test_the_config_keys_page_is_generated_from_the_descriptions():
    page = (ROOT / config_docs.PAGE).read_text()
    assert page == config_docs.markdown(), "run `python -m director.config_docs` to regenerate docs/config_keys.md"
    assert "| `replay.chunk` | `64` | length T of the sampled sequences" in page


@pytest.mark.parametrize("path", [p for p in TEXT if p.is_file()], ids=lambda p: str(p.relative_to(ROOT)))
def test_no_development_notes_or_files_outside_the_repository(path):
    text = path.read_text()
    found = [m.group(0) for pattern in NOT_FOR_USERS for m in re.finditer(pattern, text, re.IGNORECASE)]
    assert not found, f"{path.relative_to(ROOT)}: {found}"


def test_the_note_patterns_catch_what_they_are_for():
    samples = ["as machine.md says", "see spec" + " §3", "measured in a quiet window", "during this" + " session"]
    assert all(any(re.search(p, s, re.IGNORECASE) for p in NOT_FOR_USERS) for s in samples)


def python_blocks(path: pathlib.Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.DOTALL)


def test_the_api_page_examples_run(tmp_path, monkeypatch):
    # The page's code, block after block in one namespace, with every run at the debug size and a few hundred steps.
    train = api.train

    def small_train(*args, steps=None, configs=None, overrides=None, **kwargs):
        fast = {"env.amount": 1, "train.train_fill": 120, "train.eval_fill": 0, "train.train_every": 60,
                **(overrides or {})}
        return train(*args, steps=min(steps or 300, 300), configs=["debug"], overrides=fast, **kwargs)

    monkeypatch.setattr(api, "train", small_train)
    monkeypatch.chdir(tmp_path)
    blocks = python_blocks(ROOT / "docs" / "api.md")
    assert len(blocks) == 4
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "docs/api.md", "exec"), namespace)  # noqa: S102 - the page's own examples
    assert namespace["summary"]["mean"] == pytest.approx(sum(namespace["summary"]["returns"]) / 5)
    assert (tmp_path / "runs" / "corridor" / "config.yaml").exists()
    assert namespace["action"] in (0, 1)
