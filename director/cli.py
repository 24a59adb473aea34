"""Command line of director.

    director train [--configs a b] [--key.sub value ...]   train (or resume) a run
    director eval  --logdir X [--episodes N] [--video]     evaluate a trained agent
    director viz   --logdir X [Y ...] [--out FILE]         learning curves and goal strips
    director bench [--configs ...] [--agent A]             throughput of the train and policy steps
    director envs  [REGEX]                                 list tasks and their spaces

Every `--key value` of `train` is a config override (see director/configs.yaml);
`--steps N` is short for `--train.steps N`; a key may be given once.

An error the user can act on (a config value, a file, the device, a full disk, a
logdir in use, an env that keeps failing) ends in one line `error: ...` on stderr
and exit status 2; `--debug`, anywhere on the command line, shows its traceback.
"""

from __future__ import annotations

import argparse
import pathlib
import re
import sys
import traceback

from director import config as cfg
from director.checkpoint import CheckpointError, StorageError, storage_error
from director.console import pipe_safe_streams, say

DEFAULT_PRESETS = ("pinpad", "small")
ALIASES = {"steps": "train.steps"}


def resolve_run(argv: list[str]) -> tuple[cfg.Config, pathlib.Path]:
    """The config of a run and its logdir; an existing logdir's saved config wins.

    On an existing logdir the saved config is the base; presets and overrides
    given on this command line are applied on top and each change is reported.
    """
    names, overrides = cfg.parse_overrides(argv, ALIASES)
    requested = cfg.build(names or DEFAULT_PRESETS, overrides)
    logdir = pathlib.Path(requested.logdir or f"logdir/{requested.agent}_{requested.task}")
    saved_path = logdir / "config.yaml"
    try:
        resuming = saved_path.exists()
    except OSError as error:  # e.g. a name too long for the file system
        raise storage_error(error, f"the logdir {logdir} cannot be used") from None
    if resuming:
        saved = cfg.Config.load(saved_path)
        config = saved
        blocks = cfg.presets()
        for name in names:
            config = config.update(blocks[name], source=f"preset '{name}'")
        config = config.update(overrides)
        config = config.update({"logdir": str(logdir)})
        changes = saved.diff(config)
        print(f"[config] continuing the run in {logdir} with its saved config")
        for key, (old, new) in changes.items():
            print(f"[config] {key}: {old!r} -> {new!r} (changed by this command line)")
    else:
        config = requested.update({"logdir": str(logdir)})
    cfg.check_values(config)
    return config, logdir


def cmd_train(argv: list[str]) -> int:
    from director.distributed import quiet_unless_lead
    quiet_unless_lead()  # under torchrun, rank 0 alone prints its progress
    config, logdir = resolve_run(argv)
    from director.run.build import resolve_device, train
    resolve_device(config.device)  # before any work
    print(f"[train] agent {config.agent}, task {config.task}, logdir {logdir}")
    train(config)  # saves config.yaml once the run is built and its checkpoint loaded
    return 0


def cmd_envs(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="director envs", description="List tasks and their spaces.")
    parser.add_argument("pattern", nargs="?", default=".*", help="regex over task names")
    parser.add_argument("--no-spaces", action="store_true", help="only list names (no env is built)")
    args = parser.parse_args(argv)
    from director.envs import SUITES, make_env
    pattern = re.compile(args.pattern)
    for suite in SUITES.values():
        tasks = [t for t in suite.tasks if pattern.search(t)]
        if not tasks:
            continue
        missing = suite.missing()
        status = "installed" if not missing else (
            f"not installed: pip install 'director-rl[{suite.extra}]'"
            + (f" (system packages: {suite.system})" if suite.system else ""))
        print(f"{suite.name} ({status})")
        for task in tasks:
            if missing or args.no_spaces:
                print(f"  {task}")
                continue
            try:
                env = make_env(task)
                obs = ", ".join(f"{k} {v.dtype}{list(v.shape)}" for k, v in env.observation_space.items())
                print(f"  {task:32s} obs: {obs} | action: {env.action_space}")
                env.close()
            except Exception as error:  # a broken install should not hide the other tasks
                print(f"  {task:32s} cannot be built: {type(error).__name__}: {error}")
    return 0


def cmd_eval(argv: list[str]) -> int:
    from director.run.evaluate import main as evaluate_main
    return evaluate_main(argv)


def cmd_viz(argv: list[str]) -> int:
    from director.viz import main as viz_main
    return viz_main(argv)


def cmd_bench(argv: list[str]) -> int:
    from director.bench import main as bench_main
    return bench_main(argv)


COMMANDS = {"train": cmd_train, "eval": cmd_eval, "viz": cmd_viz, "bench": cmd_bench, "envs": cmd_envs}


def user_errors() -> tuple[type[Exception], ...]:
    """The errors that end a command with one line and exit status 2."""
    from director.envs import EnvError
    from director.lock import LogdirLocked
    from director.run.driver import EnvFailed
    return cfg.ConfigError, EnvError, StorageError, CheckpointError, LogdirLocked, EnvFailed


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [arg for arg in argv if arg != "--debug"]
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            print(f"unknown command '{argv[0]}'; known: {', '.join(COMMANDS)}", file=sys.stderr)
        print(__doc__.strip())
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    with pipe_safe_streams():  # `director ... | head`: a reader that has gone stops nothing
        try:
            return COMMANDS[argv[0]](argv[1:])
        except KeyboardInterrupt:
            say("interrupted", file=sys.stderr)
            return 130
        except SystemExit as stop:  # RunFailed (its message and status), argparse's exits
            from director.run.build import RunFailed
            if not isinstance(stop, RunFailed):
                raise
            if debug and stop.__cause__ is not None:
                traceback.print_exception(stop.__cause__)
            say(stop.code, file=sys.stderr)
            return stop.status
        except user_errors() as error:
            if debug:
                traceback.print_exc()
            say(f"error: {error}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
