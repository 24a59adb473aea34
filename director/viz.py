"""`director viz`: learning curves of one or more runs and the latest goal report as pictures.

    director viz --logdir X [Y ...] [--metric episode/score] [--out FILE] [--bins N]
                 [--normalize TASK=LOW:HIGH ... | FILE]

Curves: the metric's values from each run's `metrics.jsonl` against the env
step, written as PNG and SVG (`FILE` with both suffixes; default
`<first logdir>/viz/<metric>.png`). Runs whose configs are equal except for
`seed`, `logdir` and the keys that change how a run executes or records but not
what it learns (`threads`, `device`, `env.parallel`, `train.steps`, the log and
save periods, `logger.*`: GROUP_IGNORES) form one group, drawn as the interquartile mean over its
runs with a 95% percentile-bootstrap confidence band, after averaging each run
within the bins of a common step grid; a group of one run is drawn as its raw
values (with markers when it has one or two points). Legends name the config
values that differ between groups, task and agent first.

Runs of several tasks get a panel per task. `--normalize` maps each task's
values to (value - LOW) / (HIGH - LOW) and adds an aggregate panel: per method
(the values of the keys that differ between the runs of one task), the IQM over
the normalised values of every run of every task, with a stratified bootstrap
interval (director/aggregate.py).

Goal pictures: the acting strip and the goal strips of each run's latest videos
(director/goal_strips.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import pathlib
import re
import sys

import numpy as np

from director import checkpoint as ckpt
from director.aggregate import Curve, binned_iqm_ci
from director.config import ConfigError, load_yaml
from director.goal_strips import write_acting_strip, write_goal_strips
from director.logger import read_metrics

# Config keys in which runs of one group may differ: the seed, the logdir, and what changes how a run is
# executed or recorded but not what it learns (a run on two threads and its seed on one are one method).
GROUP_IGNORES = frozenset({
    "seed", "logdir", "device", "threads", "compile", "dist.backend", "dist.timeout", "env.parallel",
    "env.restart", "env.timeout", "env.max_failures", "env.backoff", "train.steps", "train.log_every",
    "train.log_seconds", "train.save_every", "train.save_seconds", "train.video_every", "train.report_every",
    "train.keep_checkpoints", "train.max_nonfinite", "train.log_keys_video", "train.log_keys_sum",
    "train.log_keys_mean", "train.log_keys_max", "logger.outputs", "logger.progress", "logger.wandb_project"})


@dataclasses.dataclass
class Run:
    logdir: pathlib.Path
    config: dict | None   # flat dotted config, None when the run has no config.yaml
    records: list[dict]

    @property
    def name(self) -> str:
        return self.logdir.name or str(self.logdir)

    def curve(self, metric: str) -> tuple[np.ndarray, np.ndarray]:
        """(steps [K], values [K]) of the records that hold a finite value of `metric`."""
        points = [(r["step"], r[metric]) for r in self.records if _is_number(r.get(metric))]
        steps, values = zip(*points) if points else ((), ())
        return np.asarray(steps, np.float64), np.asarray(values, np.float64)

    def metrics(self) -> list[str]:
        return sorted({k for r in self.records for k in r if k != "step"})


def _is_number(value) -> bool:
    """A finite int or float (not a bool, a string or null)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)


def load_run(logdir: str | pathlib.Path) -> Run:
    from director.config import flatten
    logdir = pathlib.Path(logdir)
    path = logdir / "metrics.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; is {logdir} a director logdir?")
    config_path = logdir / "config.yaml"
    config = flatten(load_yaml(config_path)) if config_path.exists() else None
    records, skipped = read_metrics(path)
    if skipped:
        print(f"[viz] {path}: skipped {skipped} line(s) that are not metric records")
    return Run(logdir, config, records)


def group_runs(runs: list[Run]) -> list[list[Run]]:
    """Runs grouped by their config without GROUP_IGNORES (`seed`, `logdir`, ...), in order of first appearance."""
    groups: list[tuple[dict | None, list[Run]]] = []
    for run in runs:
        key = None if run.config is None else {k: v for k, v in run.config.items() if k not in GROUP_IGNORES}
        for group_key, members in groups:
            if key is not None and group_key == key:
                members.append(run)
                break
        else:
            groups.append((key, [run]))
    return [members for _, members in groups]


def differing_keys(configs: list[dict]) -> list[str]:
    """The config keys (but GROUP_IGNORES) whose values differ between `configs`, task and agent first."""
    keys = sorted({k for c in configs for k in c if k not in GROUP_IGNORES},
                  key=lambda k: (k not in ("task", "agent"), k != "task", k))
    return [k for k in keys if len({repr(c.get(k)) for c in configs}) > 1]


def describe(config: dict, keys: list[str], named: int = 4) -> str:
    """'key=value, ...' of `keys` (at most `named` named)."""
    label = ", ".join(f"{k}={config.get(k)}" for k in keys[:named])
    return label + (f", +{len(keys) - named} more" if len(keys) > named else "")


def describe_apart(configs: list[dict], keys: list[str]) -> list[str]:
    """`describe` of each config; those whose short labels would be alike name every key instead."""
    short = [describe(config, keys) for config in configs]
    return [describe(config, keys, len(keys)) if short.count(label) > 1 else label
            for config, label in zip(configs, short)]


def group_labels(groups: list[list[Run]]) -> list[str]:
    """A legend label per group: the config values that tell the groups apart (task and agent first), else the
    run names (also for runs without a config.yaml)."""
    configs = [g[0].config or {} for g in groups]
    differing = differing_keys([c for c in configs if c])  # runs without a config.yaml are named, not compared
    described = describe_apart(configs, differing)
    labels = []
    for group, label in zip(groups, described):
        if not differing or group[0].config is None:
            label = group[0].name if len(group) == 1 else " + ".join(r.name for r in group[:2])
        if len(group) > 1:
            label += f" ({len(group)} seeds)"
        labels.append(label)
    return labels


def task_of(run: Run) -> str | None:
    return (run.config or {}).get("task")


def by_task(runs: list[Run]) -> dict[str | None, list[Run]]:
    """{task: its runs} in order of first appearance; None holds the runs without a config.yaml."""
    tasks: dict[str | None, list[Run]] = {}
    for run in runs:
        tasks.setdefault(task_of(run), []).append(run)
    return tasks


def method_keys(runs: list[Run]) -> list[str]:
    """The config keys that tell the compared methods apart: those that differ between the groups of one task.

    Keys that differ only from task to task (the task, a suite's settings) do not make another method.
    """
    keys: set[str] = set()
    for task, task_runs in by_task(runs).items():
        if task is not None:
            keys.update(differing_keys([g[0].config for g in group_runs(task_runs)]))
    return differing_keys([{k: (run.config or {}).get(k) for k in keys} for run in runs])


def methods(runs: list[Run]) -> list[tuple[str, list[Run]]]:
    """(label, runs) per method (the values of `method_keys`) over the runs with a config.yaml."""
    keys = method_keys(runs)
    found: dict[tuple[str, ...], list[Run]] = {}
    for run in runs:
        if run.config is not None:
            found.setdefault(tuple(repr(run.config.get(k)) for k in keys), []).append(run)
    groups = list(found.values())
    if not keys:
        return [(f"agent={group[0].config.get('agent')}", group) for group in groups]
    return list(zip(describe_apart([group[0].config for group in groups], keys), groups))


class NormalizeError(ValueError):
    """A --normalize item that is not TASK=LOW:HIGH or a YAML file of them, or a plotted task without one."""


def parse_normalize(specs: list[str]) -> dict[str, tuple[float, float]]:
    """{task: (low, high)} from `TASK=LOW:HIGH` items and YAML files mapping each task to [low, high]."""
    ranges: dict[str, tuple[float, float]] = {}
    for spec in specs:
        if "=" in spec:
            task, _, bounds = spec.partition("=")
            items = {task: bounds.split(":")}
        else:
            path = pathlib.Path(spec)
            if not path.is_file():
                raise NormalizeError(f"--normalize {spec}: neither TASK=LOW:HIGH nor a YAML file")
            try:
                items = load_yaml(path)
            except ConfigError as error:
                raise NormalizeError(f"--normalize {spec}: {error} (it maps each task to [LOW, HIGH])") from None
        for task, bounds in items.items():
            try:
                if not isinstance(bounds, (list, tuple)):  # a string "10" would give the numbers 1 and 0
                    raise TypeError
                low, high = (float(b) for b in bounds)
            except (TypeError, ValueError):
                raise NormalizeError(f"--normalize: {task} needs two numbers LOW:HIGH, not {bounds!r}") from None
            if not (np.isfinite(low) and np.isfinite(high)) or low == high:
                raise NormalizeError(f"--normalize: {task} needs finite LOW and HIGH that differ, not {low}:{high}")
            ranges[str(task)] = (low, high)
    return ranges


def normalized(runs: list[Run], metric: str, ranges: dict[str, tuple[float, float]]) -> dict[int, Curve]:
    """{id(run): its curve of `metric` mapped to (value - low) / (high - low) of its task}; NormalizeError
    naming a run whose task has no range."""
    curves = {}
    for run in runs:
        task = task_of(run)
        if task is None:
            raise NormalizeError(f"--normalize: {run.logdir} has no config.yaml, so its task is unknown")
        if task not in ranges:
            raise NormalizeError(f"--normalize gives no LOW:HIGH for {task}, the task of {run.logdir}")
        steps, values = run.curve(metric)
        low, high = ranges[task]
        curves[id(run)] = (steps, (values - low) / (high - low))
    return curves


def draw_band(axes, curves: list[Curve], bins: int, color: str, label: str, tasks: list | None = None):
    """The IQM line and its interval band; returns (centres, IQM, low, high) of the bins with a value."""
    centres, middle, low, high, _ = binned_iqm_ci(curves, bins, tasks)
    keep = ~np.isnan(middle)  # bins without a value are bridged, not drawn as gaps
    centres, middle = centres[keep], middle[keep]
    low, high = np.where(np.isnan(low[keep]), middle, low[keep]), np.where(np.isnan(high[keep]), middle, high[keep])
    axes.plot(centres, middle, color=color, label=label, linewidth=1.5, marker="o" if len(centres) < 3 else None)
    axes.fill_between(centres, low, high, color=color, alpha=0.25, linewidth=0)
    return centres, middle, low, high


def draw_groups(axes, runs: list[Run], curves: dict[int, Curve], bins: int, colors: dict[str, str],
                keys: list[str]) -> None:
    """One line per group of `runs`: the IQM over its seeds with a band, or a single run's raw values."""
    groups = group_runs(runs)
    for group, label in zip(groups, group_labels(groups)):
        color = colors.setdefault(color_key(group[0], keys), f"C{len(colors) % 10}")
        if len(group) == 1:
            steps, values = curves[id(group[0])]
            axes.plot(steps, values, color=color, label=label, linewidth=1.2,
                      marker="o" if len(steps) < 3 else None)  # a single point is a marker, not an invisible line
        else:
            draw_band(axes, [curves[id(run)] for run in group], bins, color, label)


def color_key(run: Run, keys: list[str]) -> str:
    """What keeps a method's colour in every panel: its values of the method `keys`, or the run's name
    without a config."""
    return run.name if run.config is None else repr([run.config.get(k) for k in keys])


def plot_curves(runs: list[Run], metric: str, out: pathlib.Path, bins: int = 50,
                normalize: dict[str, tuple[float, float]] | None = None) -> list[pathlib.Path]:
    """Writes `out` as .png and .svg; returns both paths.

    Runs of one task share one plot. Runs of several tasks get a panel per task, and with `normalize`
    ({task: (low, high)}) an aggregate panel: per method, the IQM over the normalised values of every run
    of every task, with a stratified bootstrap interval (director/aggregate.py).
    """
    from matplotlib.figure import Figure  # no pyplot: no global figure state, Agg canvas
    curves = normalized(runs, metric, normalize) if normalize else {id(run): run.curve(metric) for run in runs}
    ylabel = f"normalised {metric}" if normalize else metric
    tasks = by_task(runs)
    several = len([task for task in tasks if task is not None]) > 1
    keys = method_keys(runs)
    colors: dict[str, str] = {}
    panels = len(tasks) + bool(normalize) if several else 1
    cols = min(panels, 3)
    rows = -(-panels // cols)
    figure = Figure(figsize=(7, 4.2) if panels == 1 else (5 * cols, 3.6 * rows), layout="constrained")
    grid = [figure.add_subplot(rows, cols, i + 1) for i in range(panels)]
    if panels == 1:
        draw_groups(grid[0], runs, curves, bins, colors, keys)
    else:
        for axes, (task, task_runs) in zip(grid, tasks.items()):
            draw_groups(axes, task_runs, curves, bins, colors, keys)
            axes.set_title(f"task={task}" if task is not None else "runs without config.yaml", fontsize="small")
    if panels > len(tasks):
        axes = grid[-1]
        for label, members in methods(runs):
            color = colors.setdefault(color_key(members[0], keys), f"C{len(colors) % 10}")
            member_tasks = [task_of(run) for run in members]
            label += f" ({len(set(member_tasks))} tasks, {len(members)} runs)"
            centres, middle, low, high = draw_band(axes, [curves[id(run)] for run in members], bins, color, label,
                                                   member_tasks)
            if len(centres):
                print(f"[viz] aggregate {ylabel} of {label} near step {centres[-1]:,.0f}: IQM {middle[-1]:.3g}, "
                      f"95% interval [{low[-1]:.3g}, {high[-1]:.3g}]")
        axes.set_title("aggregate over tasks and seeds", fontsize="small")
    elif several:
        print(f"[viz] the runs span {len(tasks)} tasks: --normalize TASK=LOW:HIGH ... (or a YAML file) adds "
              f"their aggregate, the interquartile mean over tasks and seeds")
    for axes in grid:
        axes.set_xlabel("env step")
        axes.set_ylabel(ylabel)
        axes.grid(alpha=0.3)
        axes.legend(loc="best", fontsize="small")
    if panels > len(tasks) or any(len(g) > 1 for g in group_runs(runs)):  # not over single runs drawn raw
        figure.suptitle("interquartile mean over seeds" + (" (and tasks)" if panels > len(tasks) else "")
                        + ", 95% bootstrap confidence interval", fontsize="small")
    return save_figure(figure, out)


def save_figure(figure, out: pathlib.Path) -> list[pathlib.Path]:
    """`out` as .png and .svg (SVG text stays text); returns both paths."""
    import matplotlib
    paths = []
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        for suffix in (".png", ".svg"):
            buffer = io.BytesIO()
            figure.savefig(buffer, format=suffix[1:], dpi=150)
            path = out.with_suffix(suffix)
            ckpt.atomic_write_bytes(path, buffer.getvalue())
            paths.append(path)
    return paths


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="director viz", description="Learning curves and goal strips.",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog="""\
Runs whose configs differ only in seed and logdir form one line: the interquartile
mean (IQM, the mean of the middle half) over the seeds, with a 95% bootstrap
confidence band. Runs of several tasks get one panel per task; with --normalize,
also an aggregate panel: per method, the IQM over the normalised scores of every
run of every task, with a stratified bootstrap band (each task's runs resampled),
as rliable computes it. A method is a set of values of the keys that differ
between runs of the same task.

  director viz --logdir runs/* --normalize pinpad_three=0:30 pinpad_four=0:20
  director viz --logdir runs/* --normalize ranges.yaml   # {task: [low, high]}
""")
    parser.add_argument("--logdir", nargs="+", required=True, type=pathlib.Path, help="one or more runs")
    parser.add_argument("--metric", default="episode/score", help="metric to plot (default episode/score)")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="curve file; written as .png and .svg (default <first logdir>/viz/<metric>.png, "
                             "with / and other non-word characters as _, e.g. episode_score.png)")
    parser.add_argument("--bins", type=int, default=50, help="step bins for the mean over seeds (default 50)")
    parser.add_argument("--normalize", nargs="+", default=[], metavar="TASK=LOW:HIGH|FILE",
                        help="plot (value - LOW) / (HIGH - LOW) per task, and aggregate tasks; FILE: YAML "
                             "mapping each task to [LOW, HIGH] (e.g. random and human scores)")
    parser.add_argument("--rollout-frames", type=int, default=4, help="rollout frames per goal strip row")
    parser.add_argument("--segments", type=int, default=8, help="goal periods in the acting strip")
    args = parser.parse_args(argv)
    if args.bins < 1 or args.rollout_frames < 1 or args.segments < 1:
        parser.error("--bins, --rollout-frames and --segments must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        # A run named twice (`--logdir runs/* runs/a`) is one run, not two seeds of one method.
        runs = [load_run(logdir) for logdir in {logdir.resolve(): logdir for logdir in args.logdir}.values()]
    except FileNotFoundError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    with_metric = [run for run in runs if len(run.curve(args.metric)[0])]
    for run in runs:
        if run not in with_metric:
            print(f"[viz] {run.logdir} has no values of '{args.metric}'; "
                  f"its metrics include: {', '.join(run.metrics()[:12]) or 'none'}")
    try:
        if with_metric:
            out = args.out or args.logdir[0] / "viz" / (re.sub(r"[^\w-]+", "_", args.metric) + ".png")
            for path in plot_curves(with_metric, args.metric, out, args.bins, parse_normalize(args.normalize)):
                print(f"[viz] {path}")
        for run in runs:
            write_goal_strips(run.logdir, run.config, run.logdir / "viz", args.rollout_frames)
            write_acting_strip(run.logdir, run.config, run.logdir / "viz", args.segments)
    except NormalizeError as error:  # before any file is written
        print(f"error: {error}", file=sys.stderr)
        return 2
    except ckpt.StorageError as error:  # a full disk or an unwritable folder: one line, as every command
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0 if with_metric else 2
