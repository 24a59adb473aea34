"""Configuration: presets from `configs.yaml`, dotted overrides, validation.

A config is a tree of plain values (bool, int, float, str, list). It is read
with attribute access (`config.rssm.deter`) and is immutable; `update` returns
a new config. Every key and every value's type is fixed by the `defaults`
block, so a typo or a wrong type fails before any work starts.

Override keys are dotted paths (`rssm.deter`) or regular expressions over
dotted paths that must match a whole path (`.*\\.units`). Keys of earlier
versions that a saved config may hold are renamed (with a warning) or, when
removed, dropped if they hold the only value they could have.

`config.tracked()` is a copy that records which values are read (`.reads`),
so a test can tell which keys a code path uses.

(Longer than most files: reading, merging, upgrading, typing and range-checking a config are one
promise, that a config which reaches the agent is valid, and they share the key paths and the errors.)
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import pathlib
import re
import warnings
from collections.abc import Iterable, Mapping
from typing import Any

import yaml

PRESETS_FILE = pathlib.Path(__file__).with_name("configs.yaml")

# Accepted values that the defaults' types cannot express (checked by `check_values`).
AGENTS = ("director", "dreamer", "random")
PRECISIONS = ("auto", "32", "bf16")  # director.hardware resolves auto
REWARD_TRANSFORMS = ("off", "sign", "tanh", "symlog")
DIST_BACKENDS = ("auto", "gloo", "nccl")  # director.distributed picks auto's

# Keys of earlier versions: old key (or group) -> the keys (or groups) it became.
RENAMED = {
    "train.eval_every": ("train.save_every", "train.video_every"),
    "encdec_kl": ("goal_beta",),
    "encdec_opt": ("goal_opt",),
}
# Removed keys -> (the only value they could have, why they are gone).
_HEAD_INPUTS = (["deter", "stoch"], "the networks' inputs are fixed by the model (docs/configs.md)")
REMOVED = {
    "train.expl_until": (0, "there is no separate exploration policy: the agent always acts with its own"),
    "env.discretize": (0, "no env discretises its actions"),
    "decoder.image_dist": ("mse", "the image decoder's loss is always the summed squared error"),
    "decoder.inputs": _HEAD_INPUTS, "reward_head.inputs": _HEAD_INPUTS, "cont_head.inputs": _HEAD_INPUTS,
    "actor.inputs": _HEAD_INPUTS, "critic.inputs": _HEAD_INPUTS,
    "goal_encoder.inputs": (["goal"], _HEAD_INPUTS[1]), "goal_decoder.inputs": (["skill"], _HEAD_INPUTS[1]),
}


class ConfigError(ValueError):
    """A preset, key or value that the defaults do not accept."""


def load_yaml(path: str | pathlib.Path) -> dict:
    """Reads a YAML mapping with the safe loader; a file that is not one raises ConfigError."""
    try:
        with open(path, encoding="utf-8") as file:
            data = yaml.safe_load(file)
    except yaml.YAMLError as error:
        where = getattr(error, "problem_mark", None)
        at = f" at line {where.line + 1}, column {where.column + 1}" if where is not None else ""
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise ConfigError(f"{path} is not valid YAML{at}: {problem}") from None
    except UnicodeDecodeError as error:
        raise ConfigError(f"{path} is not UTF-8 text ({error.reason} at byte {error.start})") from None
    except OSError as error:
        raise ConfigError(f"cannot read {path}: {error.strerror or error}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} does not hold a mapping of config values")
    return data


def presets(path: str | pathlib.Path = PRESETS_FILE) -> dict[str, dict]:
    """All blocks of the presets file, `defaults` and `ranges` included."""
    return load_yaml(path)


NOT_PRESETS = ("defaults", "ranges")  # blocks of configs.yaml that `--configs` cannot name


def flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'a.b': 1}. Keys containing dots stay as written."""
    flat = {}
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, path + "."))
        else:
            flat[path] = value
    return flat


def unflatten(flat: Mapping[str, Any]) -> dict:
    tree: dict = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def _type_name(value: Any) -> str:
    return type(value).__name__


def coerce(key: str, value: Any, default: Any) -> Any:
    """Converts `value` to the type of `default`, or raises ConfigError."""
    def fail():
        raise ConfigError(
            f"config key '{key}' expects {_type_name(default)} like {default!r}, "
            f"got {_type_name(value)} {value!r}")

    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in _BOOL_WORDS:
            return _BOOL_WORDS[value.lower()]
        fail()
    if isinstance(default, int):
        if isinstance(value, bool):
            fail()
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)  # 1e6 written as a float
        if isinstance(value, str):
            try:
                return int(value)  # decimal, also with a leading 0 ('010' is 10)
            except ValueError:
                pass
            number = _number(value)
            if number is None:
                fail()
            if float(number).is_integer():
                return int(number)
        fail()
    if isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            number = _number(value)  # YAML 1.1 reads '1e-4' as a string
            if number is None:
                fail()
            return float(number)
        fail()
    if isinstance(default, str):
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)  # e.g. `--precision 32` where the default is str
        if isinstance(value, bool):  # YAML reads a bare off, on, yes, no, true, false as a bool
            raise ConfigError(f"config key '{key}' expects str like {default!r}, got bool {value!r}: YAML reads "
                              "a bare off, on, yes, no, true or false as a bool; quote the word ('off')")
        fail()
    if isinstance(default, list):
        if isinstance(value, str) and value.startswith("[") and value.endswith("]"):
            value = _flow_list(value)  # one command-line token such as '[64, 64]'
        if not isinstance(value, (list, tuple)):
            value = [value]
        if default:
            return [coerce(f"{key}[{i}]", item, default[0]) for i, item in enumerate(value)]
        return list(value)
    raise ConfigError(f"config key '{key}' has an unsupported default {default!r}")


def _number(text: str) -> int | float | None:
    """A number written as Python or YAML writes it ('3e-4', 'inf', '.nan', '0x10'), else None."""
    try:
        return float(text)
    except ValueError:
        pass
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return None
    return value if isinstance(value, (int, float)) and not isinstance(value, bool) else None


# How a command-line word reads for a bool key (YAML 1.1's words).
_BOOL_WORDS = {"true": True, "false": False, "yes": True, "no": False, "on": True, "off": False}


def _flow_list(text: str) -> Any:
    """'[64, 64]' -> [64, 64]; text that is no YAML list stays as it is."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    return value if isinstance(value, list) else text


def _is_value(key: str, value: Any, expected: Any) -> bool:
    """Whether `value` (perhaps a command-line word) is `expected` once read as `expected`'s type."""
    try:
        return coerce(key, value, expected) == expected
    except ConfigError:
        return False


def upgrade(key: str, value: Any, renamed: set[str], source: str) -> list[str]:
    """The current keys for a key of a (possibly older) config; [] for a removed key at its only value.

    The old names of renamed keys are added to `renamed`.
    """
    for old, new in RENAMED.items():
        if key == old or key.startswith(old + "."):
            renamed.add(old)
            return [name + key[len(old):] for name in new]
    if key in REMOVED:
        only, why = REMOVED[key]
        if not _is_value(key, value, only):
            raise ConfigError(f"{source}: config key '{key}' was removed ({why}); got {value!r}")
        return []
    return [key]


class Config:
    """An immutable tree of config values with attribute and item access."""

    def __init__(self, tree: Mapping | None = None, **values):
        flat = flatten(dict(tree or {}, **values))
        object.__setattr__(self, "_flat", flat)
        object.__setattr__(self, "_prefix", "")     # the path of this subtree, for `reads`
        object.__setattr__(self, "_reads", None)    # set of read paths, when tracked

    def _derived(self, flat: dict[str, Any], prefix: str) -> Config:
        new = Config()
        object.__setattr__(new, "_flat", flat)
        object.__setattr__(new, "_prefix", prefix)
        object.__setattr__(new, "_reads", self._reads)
        return new

    # --- access -----------------------------------------------------------
    def tracked(self) -> Config:
        """A copy that records the paths of the values read from it and its subtrees in `reads`."""
        new = self._derived(dict(self._flat), self._prefix)
        object.__setattr__(new, "_reads", set())
        return new

    @property
    def reads(self) -> set[str]:
        return set(self._reads or ())

    def _read(self, paths) -> None:
        if self._reads is not None:
            self._reads.update(self._prefix + path for path in paths)

    @property
    def flat(self) -> dict[str, Any]:
        return dict(self._flat)

    def to_dict(self) -> dict:
        """The tree as nested dicts; for a subtree (`config.retnorm.to_dict()`) this reads every value."""
        if self._prefix:
            self._read(self._flat)
        return unflatten(self._flat)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return self[name]

    def __getitem__(self, name: str) -> Any:
        if name in self._flat:
            self._read([name])
            value = self._flat[name]
            return list(value) if isinstance(value, list) else value
        prefix = name + "."
        sub = {k[len(prefix):]: v for k, v in self._flat.items() if k.startswith(prefix)}
        if not sub:
            raise KeyError(f"no config key '{name}'")
        return self._derived(sub, self._prefix + prefix)

    def get(self, name: str, default: Any = None) -> Any:
        try:
            return self[name]
        except KeyError:
            return default

    def __contains__(self, name: str) -> bool:
        return name in self._flat or any(k.startswith(name + ".") for k in self._flat)

    def keys(self) -> list[str]:
        return list(dict.fromkeys(k.split(".")[0] for k in self._flat))

    def items(self):
        return [(k, self[k]) for k in self.keys()]

    def __iter__(self):
        return iter(self.keys())

    def __setattr__(self, name, value):
        raise AttributeError("Config is immutable; use config.update({...})")

    def __eq__(self, other) -> bool:
        return isinstance(other, Config) and self._flat == other._flat

    def __repr__(self) -> str:
        return f"Config({self.to_dict()!r})"

    # --- changes ----------------------------------------------------------
    def update(self, updates: Mapping, source: str = "override") -> Config:
        """Returns a copy with `updates` applied (nested, dotted or regex keys)."""
        flat, renamed = dict(self._flat), set()
        for old_key, value in flatten(updates).items():
            for key in upgrade(old_key, value, renamed, source):
                for path in self._resolve(key, source):
                    flat[path] = coerce(path, value, self._flat[path])
        for old in sorted(renamed):
            warnings.warn(f"{source}: config key '{old}' is now {' and '.join(map(repr, RENAMED[old]))}",
                          FutureWarning, stacklevel=2)
        return self._derived(flat, self._prefix)

    def _resolve(self, key: str, source: str) -> list[str]:
        if key in self._flat:
            return [key]
        try:
            pattern = re.compile(key)
        except re.error:
            pattern = None
        matches = [p for p in self._flat if pattern and pattern.fullmatch(p)]
        if matches:
            return matches
        if any(p.startswith(key + ".") for p in self._flat):
            raise ConfigError(f"{source}: '{key}' is a group of keys, not a value")
        raise ConfigError(f"{source}: unknown config key '{key}'{near_hint(key, list(self._flat))}")

    def diff(self, other: Config) -> dict[str, tuple[Any, Any]]:
        """{path: (mine, theirs)} for every value that differs."""
        return {k: (v, other._flat.get(k)) for k, v in self._flat.items()
                if other._flat.get(k) != v}

    # --- files ------------------------------------------------------------
    def save(self, path: str | pathlib.Path) -> None:
        from director.checkpoint import atomic_write_bytes
        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)
        atomic_write_bytes(path, text.encode())

    @classmethod
    def load(cls, path: str | pathlib.Path) -> Config:
        """Reads a saved config and validates it against the current defaults."""
        data = load_yaml(path)
        return defaults().update(data, source=str(path))


def near_hint(name: str, known: list[str]) -> str:
    """'; did you mean a, b?' naming the known keys or presets nearest to `name` ('' when none is near).

    A key whose last part is `name` (`lr` -> `model_opt.lr`) comes first, then the closest spellings.
    """
    tails = [k for k in known if k.rsplit(".", 1)[-1] == name and k != name]
    near = list(dict.fromkeys(tails + difflib.get_close_matches(name, known, n=5, cutoff=0.5)))[:5]
    return f"; did you mean {', '.join(near)}?" if near else ""


def defaults() -> Config:
    return Config(presets()["defaults"])


def build(names: Iterable[str] = (), overrides: Mapping | None = None) -> Config:
    """Defaults, then each named preset in order, then the overrides."""
    blocks = presets()
    config = Config(blocks["defaults"])
    for name in names:
        if name not in blocks or name in NOT_PRESETS:
            known = [k for k in blocks if k not in NOT_PRESETS]
            raise ConfigError(f"unknown preset '{name}'{near_hint(name, known) or ';'} known: {', '.join(known)}")
        config = config.update(blocks[name], source=f"preset '{name}'")
    if overrides:
        config = config.update(overrides)
    return config


def check_values(config: Config) -> None:
    """Checks values whose accepted set the defaults' types cannot express."""
    from director.envs import find_suite

    def need(ok: bool, key: str, accepted: str):
        if not ok:
            raise ConfigError(f"config value {key}={config[key]!r} is not accepted; accepted: {accepted}")

    need(config.agent in AGENTS, "agent", ", ".join(AGENTS))
    need(config.precision in PRECISIONS, "precision", ", ".join(PRECISIONS))
    need(re.fullmatch(r"auto|cpu|cuda(:\d+)?", config.device) is not None, "device", "auto, cpu, cuda, cuda:N")
    need(config.env.parallel in ("auto", "process", "none"), "env.parallel", "auto, process, none")
    need(config.env.amount >= 1, "env.amount", "an integer >= 1")
    need(len(config.env.size) == 2, "env.size", "two integers, the image's height and width (--env.size 64 64)")
    need(config.batch_size >= 1, "batch_size", "an integer >= 1")
    need(config.replay.chunk >= 2, "replay.chunk", "an integer >= 2")
    need(config.transform_rewards in REWARD_TRANSFORMS, "transform_rewards", ", ".join(REWARD_TRANSFORMS))
    need(config.dist.backend in DIST_BACKENDS, "dist.backend", ", ".join(DIST_BACKENDS))
    check_ranges(config)
    need(config.replay.size >= config.replay.chunk, "replay.size",
         f"at least replay.chunk={config.replay.chunk} steps (a smaller replay holds one episode only)")
    find_suite(config.task)  # raises with the known tasks


@dataclasses.dataclass(frozen=True)
class Interval:
    """An interval as written in the `ranges` block: '[1, inf)', '(0, 1]', '(-inf, inf)'."""

    low: float
    high: float
    closed_low: bool
    closed_high: bool
    text: str

    SYNTAX = re.compile(r"([\[(])\s*([^,\s]+)\s*,\s*([^,\s]+)\s*([\])])")

    @classmethod
    def parse(cls, text: str) -> Interval:
        match = cls.SYNTAX.fullmatch(text.strip())
        try:
            low, high = float(match.group(2)), float(match.group(3))
        except (AttributeError, ValueError):
            raise ConfigError(f"range {text!r} is not written like '[1, inf)' or '(0, 1]'") from None
        return cls(low, high, match.group(1) == "[", match.group(4) == "]", text.strip())

    def __contains__(self, value: float) -> bool:
        """Whether `value` lies in the interval; inf and NaN never do."""
        if not math.isfinite(value):
            return False
        above = value >= self.low if self.closed_low else value > self.low
        below = value <= self.high if self.closed_high else value < self.high
        return above and below


@functools.cache
def ranges() -> dict[str, Interval]:
    """{key or pattern: Interval} from the `ranges` block of configs.yaml, in its order."""
    return {key: Interval.parse(str(text)) for key, text in presets()["ranges"].items()}


def range_of(key: str) -> Interval | None:
    """The declared range of a dotted key: its own entry, else the first pattern that matches it."""
    declared = ranges()
    if key in declared:
        return declared[key]
    return next((interval for pattern, interval in declared.items() if re.fullmatch(pattern, key)), None)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def numeric_keys(config: Config) -> list[str]:
    """The keys whose values are numbers or non-empty lists of numbers."""
    return [key for key, value in config.flat.items()
            if _is_number(value) or (isinstance(value, list) and value and all(map(_is_number, value)))]


def check_ranges(config: Config) -> None:
    """Raises ConfigError naming the first numeric value outside its declared range (or not finite)."""
    for key in numeric_keys(config):
        value = config.flat[key]
        interval = range_of(key) or Interval.parse("(-inf, inf)")  # undeclared: at least finite
        items = value if isinstance(value, list) else [value]
        if all(item in interval for item in items):
            continue
        integer = isinstance(items[0], int)  # values have their default's type
        kind = ("integers" if integer else "numbers") if isinstance(value, list) else \
            ("an integer" if integer else "a number")
        raise ConfigError(f"config value {key}={value!r} is out of range; accepted: {kind} in {interval.text}")


def parse_overrides(argv: list[str], aliases: Mapping[str, str] | None = None
                    ) -> tuple[list[str], dict[str, Any]]:
    """`--configs a b --rssm.deter 512 --.*\\.units 64` -> (['a', 'b'], {...}).

    Each `--key` takes the tokens up to the next `--key`; several tokens form a
    list. The tokens stay text: the key's default type reads them (`coerce`), so
    a string value is kept exactly as typed (`--logdir 12:30`, `--encoder.mlp_keys
    '[xy]'`) and a number is read as a number. `aliases` maps short flags to config
    keys (e.g. steps -> train.steps). A key given twice (also as an alias and as
    itself) is an error.
    """
    aliases = aliases or {}
    names: list[str] = []
    overrides: dict[str, Any] = {}
    key = None
    values: dict[str, list[str]] = {}
    for token in argv:
        if token.startswith("--") and len(token) > 2:
            key, equals, value = token[2:].partition("=")
            same = [k for k in values if aliases.get(k, k) == aliases.get(key, key)]
            if same:
                twice = f"--{key} is given twice" if same[0] == key else f"--{same[0]} and --{key} name one key"
                raise ConfigError(f"{twice}; give each key once")
            values[key] = [value] if equals else []
            continue
        if key is None:
            raise ConfigError(f"unexpected argument '{token}'; expected --key value")
        values[key].append(token)
    for key, tokens in values.items():
        if key == "configs" and tokens:
            names.extend(tokens)
            continue
        if key == "configs":
            raise ConfigError("--configs needs one or more preset names (`director train --help` lists them)")
        if not tokens:
            raise ConfigError(f"--{key} needs a value")
        overrides[aliases.get(key, key)] = tokens[0] if len(tokens) == 1 else tokens
    return names, overrides
