"""What each config key and preset means, from `config_docs.yaml`, and the page generated from it.

`describe(key)` is a key's description (its own entry, else the first pattern that matches it);
`markdown()` is docs/config_keys.md: one table per section with every default key, its default
and its description. `python -m director.config_docs [PATH]` writes that page.
"""

from __future__ import annotations

import functools
import pathlib
import re
import sys

from director import config as cfg

DOCS_FILE = pathlib.Path(__file__).with_name("config_docs.yaml")
PAGE = "docs/config_keys.md"


@functools.cache
def _docs() -> dict:
    return cfg.load_yaml(DOCS_FILE)


def describe(key: str) -> str:
    """The description of a dotted key; ConfigError when neither it nor a pattern is described."""
    keys = _docs()["keys"]
    if key in keys:
        return keys[key]
    for pattern, text in keys.items():
        if re.fullmatch(pattern, key):
            return text
    raise cfg.ConfigError(f"config key '{key}' has no description in {DOCS_FILE.name}")


def summary(key: str) -> str:
    """`description (default: value)` on one line, for `director train --help`."""
    return f"{describe(key)} (default: {cfg.defaults().flat[key]!r})"


def preset_lines() -> dict[str, str]:
    """{preset: one line} for every preset of configs.yaml, in its order."""
    lines = _docs()["presets"]
    return {name: lines.get(name, "") for name in cfg.presets() if name not in cfg.NOT_PRESETS}


def undocumented() -> list[str]:
    """Default keys and presets that have no description (a test keeps this empty)."""
    missing = []
    for key in cfg.defaults().flat:
        try:
            describe(key)
        except cfg.ConfigError:
            missing.append(key)
    return missing + [f"preset {name}" for name, line in preset_lines().items() if not line]


def sections() -> dict[str, list[str]]:
    """{section: its default keys}, each key in the first section whose pattern matches it."""
    found: dict[str, list[str]] = {name: [] for name in _docs()["sections"]}
    for key in cfg.defaults().flat:
        name = next(n for n, s in _docs()["sections"].items() if re.fullmatch(s["keys"], key))
        found[name].append(key)
    return found


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|")


def markdown() -> str:
    """The text of docs/config_keys.md."""
    defaults = cfg.defaults().flat
    lines = ["# Config keys", "",
             "Generated from `director/config_docs.yaml` and the defaults in `director/configs.yaml` by "
             "`python -m director.config_docs`; `director keys [REGEX]` prints the same. docs/configs.md explains "
             "how values are set and where they differ from the reference.", "",
             "## Presets", "", "| preset | what it is for |", "|---|---|"]
    lines += [f"| `{name}` | {_cell(line)} |" for name, line in preset_lines().items()]
    for name, keys in sections().items():
        lines += ["", f"## {name[0].upper()}{name[1:]}", "", _docs()["sections"][name]["about"], "",
                  "| key | default | meaning |", "|---|---|---|"]
        lines += [f"| `{key}` | `{_cell(repr(defaults[key]))}` | {_cell(describe(key))} |" for key in keys]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    path = pathlib.Path(argv[0] if argv else PAGE)
    path.write_text(markdown())
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
