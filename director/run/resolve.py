"""Which config and logdir a run gets, for `director train` and `director.train(...)` alike.

Order: the defaults, the presets (`--configs`; without any, the presets that suit the device:
`small` on a CPU, none on a GPU), the user's config files (`--config my.yaml`, applied like a
preset), then the single overrides. On an existing logdir its saved `config.yaml` is the base
instead of the defaults and every value this command line changes is printed.
"""

from __future__ import annotations

import pathlib
import re
from collections.abc import Iterable, Mapping
from typing import Any

from director import config as cfg

CPU_PRESETS = ("small",)  # without --configs on a CPU: sized for a few cores
GPU_PRESETS = ()          # without --configs on a GPU: the paper's sizes


def device_presets(device: str) -> tuple[str, ...]:
    """The presets used when none are named: `small` unless the run gets a CUDA device."""
    if device == "auto":
        import torch
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return GPU_PRESETS if device.startswith("cuda") else CPU_PRESETS


def safe_name(text: str) -> str:
    """A file-system-safe folder name: runs of characters other than letters, digits, `.`, `_`, `-` become `_`."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "run"


def default_logdir(config: cfg.Config) -> pathlib.Path:
    return pathlib.Path("logdir") / safe_name(f"{config.agent}_{config.task}")


def config_files(sources: Iterable[str | pathlib.Path | Mapping[str, Any]]) -> list[tuple[str, dict]]:
    """(source name, mapping) of each user config, applied like a preset block: a YAML file, or a mapping
    given from Python (`director.train(config={...})`)."""
    return [("the config mapping", dict(source)) if isinstance(source, Mapping)
            else (f"config file {source}", cfg.load_yaml(source)) for source in sources]


def resolve_run(names: str | Iterable[str] = (), overrides: Mapping[str, Any] | None = None,
                files: Iterable[str | pathlib.Path | Mapping[str, Any]] = (),
                quiet: bool = False) -> tuple[cfg.Config, pathlib.Path]:
    """The config of a run and its logdir; an existing logdir's saved config wins.

    On an existing logdir the saved config is the base; presets, config files and overrides
    given now are applied on top and each change is reported.
    """
    named = [names] if isinstance(names, str) else list(names)  # configs="debug" is one preset, not five
    overrides = dict(overrides or {})
    names = named
    user = config_files(files)
    if not names:
        probe = cfg.defaults()
        for source, block in user:
            probe = probe.update(block, source=source)
        names = list(device_presets(str(probe.update(overrides).device)))
    requested = cfg.build(names)
    for source, block in user:
        requested = requested.update(block, source=source)
    requested = requested.update(overrides)
    logdir = pathlib.Path(requested.logdir or default_logdir(requested))
    saved_path = logdir / "config.yaml"
    try:
        resuming = saved_path.exists()
    except OSError as error:  # e.g. a name too long for the file system
        from director.checkpoint import storage_error
        raise storage_error(error, f"the logdir {logdir} cannot be used") from None
    if resuming:
        saved = cfg.Config.load(saved_path)
        config = saved
        blocks = cfg.presets()
        for name in named:  # presets named now; the device's own were applied when the run began
            config = config.update(blocks[name], source=f"preset '{name}'")
        for source, block in user:
            config = config.update(block, source=source)
        config = config.update(overrides).update({"logdir": str(logdir)})
        if not quiet:
            print(f"[config] continuing the run in {logdir} with its saved config")
            for key, (old, new) in saved.diff(config).items():
                print(f"[config] {key}: {old!r} -> {new!r} (changed by this command line)")
    else:
        if not named and not quiet:
            print(f"[config] presets: {', '.join(names) or 'none (the paper sizes)'} "
                  f"(no --configs given; {'small' if names else 'full'} sizes suit this device)")
        config = requested.update({"logdir": str(logdir)})
    cfg.check_values(config)
    return config, logdir
