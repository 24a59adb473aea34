"""`director viz`: learning curves of one or more runs and the latest goal report as pictures.

    director viz --logdir X [Y ...] [--metric episode/score] [--out FILE] [--bins N]

Curves: the metric's values from each run's `metrics.jsonl` against the env
step, written as PNG and SVG (`FILE` with both suffixes; default
`<first logdir>/viz/<metric>.png`). Runs whose configs are equal except for
`seed` and `logdir` form one group, drawn as the interquartile mean over its
runs with a 95% percentile-bootstrap confidence band, after averaging each run
within the bins of a common step grid; a group of one run is drawn as its raw
values (with markers when it has one or two points). Legends name the config
values that differ between groups, task and agent first.

Acting strip: the latest episode video with goals (`episode_policy_image_with_goal`,
frames [T, H, 2W, C] = env frame | decoded goal) becomes `X/viz/acting_goals.png`:
the frame and the goal at the last step of the first `--segments` goal periods
(every `env_skill_duration` steps), side by side, so one sees whether the
worker got where the manager asked.

Goal strips: Director's report videos (`report/task_impl_<proposal>_image`
and `eval/...`, written as `X/videos/<name>_<step>.mp4`) hold frames
[T, 3H, S·W, C] whose rows are the decoded start state, the goal and the
worker's imagined rollout for S samples side by side (docs/algorithm.md §3). The latest
video of each name becomes `X/viz/goals_<name>.png`: one row per sample,
columns start | goal | rollout at a few evenly spaced times ending at the last.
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
from director.config import load_yaml
from director.logger import encode_png, read_metrics

GROUP_IGNORES = ("seed", "logdir")  # config keys in which runs of one group may differ
GOAL_VIDEO = re.compile(r"^(?P<name>(?:report|eval)_.*task_impl.*)_(?P<step>\d+)\.mp4$")
EPISODE_GOAL_VIDEO = re.compile(r"^episode_policy_image_with_goal_(?P<step>\d+)\.mp4$")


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
    """Runs grouped by their config without `seed` and `logdir`, in order of first appearance."""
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


def bin_runs(curves: list[tuple[np.ndarray, np.ndarray]], bins: int) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres [bins], each run's mean within each bin [runs, bins], NaN where it has no value).

    The bins split [0, largest step of all runs] evenly; a bin includes its left edge, the last one
    also its right edge.
    """
    top = max((steps.max() for steps, _ in curves if len(steps)), default=0.0)
    edges = np.linspace(0.0, max(top, 1.0), bins + 1)
    per_run = np.full((len(curves), bins), np.nan)
    for row, (steps, values) in enumerate(curves):
        index = np.clip(np.searchsorted(edges, steps, side="right") - 1, 0, bins - 1)
        sums = np.bincount(index, values, minlength=bins)
        counts = np.bincount(index, minlength=bins)
        per_run[row, counts > 0] = sums[counts > 0] / counts[counts > 0]
    return (edges[:-1] + edges[1:]) / 2, per_run


def iqm(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: the mean after cutting floor(n/4) of the smallest and of the largest values."""
    values = np.sort(values, axis=axis)
    n = values.shape[axis]
    cut = n // 4
    return np.take(values, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def binned_iqm_ci(curves: list[tuple[np.ndarray, np.ndarray]], bins: int, level: float = 0.95,
                  reps: int = 2000, seed: int = 0):
    """Interquartile mean over runs per bin, with a percentile bootstrap confidence interval over runs.

    Returns (centres [bins], IQM [bins], low [bins], high [bins], n [bins]); the IQM is NaN where no
    run has a value, the interval where fewer than 2 do. The bootstrap resamples the runs with a value
    in the bin `reps` times with replacement (`seed` fixes it), as rliable does for seeds.
    """
    centres, per_run = bin_runs(curves, bins)
    rng = np.random.default_rng(seed)
    middle, low, high = (np.full(bins, np.nan) for _ in range(3))
    n = np.sum(~np.isnan(per_run), axis=0)
    for j in np.flatnonzero(n):
        values = per_run[~np.isnan(per_run[:, j]), j]
        middle[j] = iqm(values)
        if len(values) > 1:
            resampled = iqm(values[rng.integers(0, len(values), (reps, len(values)))])
            low[j], high[j] = np.quantile(resampled, [(1 - level) / 2, (1 + level) / 2])
    return centres, middle, low, high, n


def group_labels(groups: list[list[Run]]) -> list[str]:
    """A legend label per group: the config values that tell the groups apart (task and agent first), else the
    run names (also for runs without a config.yaml)."""
    configs = [g[0].config or {} for g in groups]
    known = [c for c in configs if c]  # runs without a config.yaml are named, not compared
    keys = sorted({k for c in known for k in c if k not in GROUP_IGNORES},
                  key=lambda k: (k not in ("task", "agent"), k != "task", k))
    differing = [k for k in keys if len({repr(c.get(k)) for c in known}) > 1]
    labels = []
    for group, config in zip(groups, configs):
        if differing and group[0].config is not None:
            label = ", ".join(f"{k}={config.get(k)}" for k in differing[:4])
            label += f", +{len(differing) - 4} more" if len(differing) > 4 else ""
        else:
            label = group[0].name if len(group) == 1 else " + ".join(r.name for r in group[:2])
        if len(group) > 1:
            label += f" ({len(group)} seeds)"
        labels.append(label)
    return labels


def plot_curves(runs: list[Run], metric: str, out: pathlib.Path, bins: int = 50) -> list[pathlib.Path]:
    """Writes `out` as .png and .svg; returns both paths."""
    import matplotlib
    from matplotlib.figure import Figure  # no pyplot: no global figure state, Agg canvas
    groups = group_runs(runs)
    figure = Figure(figsize=(7, 4.2), layout="constrained")
    axes = figure.add_subplot()
    for index, (group, label) in enumerate(zip(groups, group_labels(groups))):
        color = f"C{index % 10}"
        curves = [run.curve(metric) for run in group]
        if len(group) == 1:
            steps, values = curves[0]
            axes.plot(steps, values, color=color, label=label, linewidth=1.2,
                      marker="o" if len(steps) < 3 else None)  # a single point is a marker, not an invisible line
            continue
        centres, middle, low, high, n = binned_iqm_ci(curves, bins)
        keep = n > 0  # bins without a value are bridged, not drawn as gaps
        centres, middle = centres[keep], middle[keep]
        low, high = np.where(np.isnan(low[keep]), middle, low[keep]), np.where(np.isnan(high[keep]), middle, high[keep])
        axes.plot(centres, middle, color=color, label=label, linewidth=1.5, marker="o" if len(centres) < 3 else None)
        axes.fill_between(centres, low, high, color=color, alpha=0.25, linewidth=0)
    axes.set_xlabel("env step")
    axes.set_ylabel(metric)
    axes.grid(alpha=0.3)
    axes.legend(loc="best", fontsize="small")
    if any(len(g) > 1 for g in groups):
        axes.set_title("interquartile mean over seeds, 95% bootstrap confidence interval", fontsize="small")
    paths = []
    with matplotlib.rc_context({"svg.fonttype": "none"}):  # SVG keeps its text as text
        for suffix in (".png", ".svg"):
            buffer = io.BytesIO()
            figure.savefig(buffer, format=suffix[1:], dpi=150)
            path = out.with_suffix(suffix)
            ckpt.atomic_write_bytes(path, buffer.getvalue())
            paths.append(path)
    return paths


def matching_videos(logdir: pathlib.Path, pattern: re.Pattern):
    """(match, path) of each MP4 under `logdir/videos/` whose name matches `pattern`, in name order."""
    folder = logdir / "videos"
    for path in sorted(folder.glob("*.mp4")) if folder.is_dir() else []:
        if match := pattern.match(path.name):
            yield match, path


def latest_goal_videos(logdir: pathlib.Path) -> dict[str, pathlib.Path]:
    """{video name: newest file} of the goal report videos under `logdir/videos/`."""
    latest: dict[str, tuple[int, pathlib.Path]] = {}
    for match, path in matching_videos(logdir, GOAL_VIDEO):
        name, step = match.group("name"), int(match.group("step"))
        if name not in latest or step > latest[name][0]:
            latest[name] = (step, path)
    return {name: path for name, (_, path) in sorted(latest.items())}


def goal_strip(frames: np.ndarray, height: int, width: int, rollout_frames: int = 4) -> np.ndarray:
    """Goal report video [T, 3·height, S·width, C] -> strip [S·height, (2 + k)·width, C].

    Row j is sample j: its start | goal | rollout at k = min(rollout_frames, T) evenly spaced
    times, the last one at T − 1. The start and goal rows are taken from frame 0.
    """
    steps, rows, cols, _ = frames.shape
    if rows != 3 * height or cols % width:
        raise ValueError(f"goal video frames are {rows}x{cols}; expected 3 rows of {height} pixels "
                         f"(start, goal, rollout) and a width that is a multiple of {width}")
    if rollout_frames >= steps:
        times = np.arange(steps)
    else:  # k evenly spaced times in (0, T − 1], the last one T − 1
        times = np.unique(np.linspace(0, steps - 1, rollout_frames + 1)[1:].round().astype(int))
    samples = []
    for j in range(cols // width):
        column = slice(j * width, (j + 1) * width)
        tiles = [frames[0, :height, column], frames[0, height:2 * height, column]]
        tiles += [frames[t, 2 * height:, column] for t in times]
        samples.append(np.concatenate(tiles, axis=1))
    return np.concatenate(samples, axis=0)


def write_goal_strips(run: Run, out_dir: pathlib.Path, rollout_frames: int = 4) -> list[pathlib.Path]:
    import imageio.v3 as iio
    videos = latest_goal_videos(run.logdir)
    if not videos:
        print(f"[viz] {run.logdir} has no goal report videos (videos/report_task_impl_*.mp4, written by "
              f"the director agent); no goal strip")
        return []
    size = (run.config or {}).get("env.size")
    paths = []
    for name, video in videos.items():
        frames = iio.imread(video)  # [T, 3H, S·W, C]
        height = frames.shape[1] // 3
        width = int(size[1] * height / size[0]) if size else height
        strip = goal_strip(frames, height, width, rollout_frames)
        path = out_dir / f"goals_{name}.png"
        ckpt.atomic_write_bytes(path, encode_png(strip))
        print(f"[viz] {path}: start | goal | rollout (rows: samples) from {video.name}")
        paths.append(path)
    return paths


def episode_goal_strip(frames: np.ndarray, every: int, segments: int = 8) -> np.ndarray:
    """Episode video [T, H, 2W, C] (frame | goal) -> [H, k·(2W + 2), C] at t = every·j + every − 1.

    Each tile is the frame and the goal in use at the last step of goal period j (k periods, as
    many as the video holds up to `segments`), followed by a 2-pixel white separator.
    """
    times = [every * j + every - 1 for j in range(segments) if every * j + every - 1 < len(frames)]
    if not times:
        times = [len(frames) - 1]
    gap = np.full((frames.shape[1], 2, frames.shape[3]), 255, frames.dtype)
    return np.concatenate([part for t in times for part in (frames[t], gap)], axis=1)


def write_acting_strip(run: Run, out_dir: pathlib.Path, segments: int = 8) -> pathlib.Path | None:
    import imageio.v3 as iio
    videos = sorted((int(match.group("step")), path) for match, path in matching_videos(run.logdir, EPISODE_GOAL_VIDEO))
    if not videos:
        return None
    frames = iio.imread(videos[-1][1])
    every = int((run.config or {}).get("env_skill_duration", 8))
    path = out_dir / "acting_goals.png"
    ckpt.atomic_write_bytes(path, encode_png(episode_goal_strip(frames, every, segments)))
    print(f"[viz] {path}: frame | goal at the end of each goal period, from {videos[-1][1].name}")
    return path


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="director viz", description="Learning curves and goal strips.")
    parser.add_argument("--logdir", nargs="+", required=True, type=pathlib.Path, help="one or more runs")
    parser.add_argument("--metric", default="episode/score", help="metric to plot (default episode/score)")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="curve file; written as .png and .svg (default <first logdir>/viz/<metric>.png)")
    parser.add_argument("--bins", type=int, default=50, help="step bins for the mean over seeds (default 50)")
    parser.add_argument("--rollout-frames", type=int, default=4, help="rollout frames per goal strip row")
    parser.add_argument("--segments", type=int, default=8, help="goal periods in the acting strip")
    args = parser.parse_args(argv)
    if args.bins < 1 or args.rollout_frames < 1 or args.segments < 1:
        parser.error("--bins, --rollout-frames and --segments must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        runs = [load_run(logdir) for logdir in args.logdir]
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
            for path in plot_curves(with_metric, args.metric, out, args.bins):
                print(f"[viz] {path}")
        for run in runs:
            write_goal_strips(run, run.logdir / "viz", args.rollout_frames)
            write_acting_strip(run, run.logdir / "viz", args.segments)
    except ckpt.StorageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0 if with_metric else 2
