"""Pictures of Director's goals from a run's videos, for `director viz`.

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

`config` below is a run's flat dotted config (None when the run has no config.yaml).
"""

from __future__ import annotations

import pathlib
import re

import numpy as np

from director import checkpoint as ckpt
from director.logger import encode_png

GOAL_VIDEO = re.compile(r"^(?P<name>(?:report|eval)_.*task_impl.*)_(?P<step>\d+)\.mp4$")
EPISODE_GOAL_VIDEO = re.compile(r"^episode_policy_image_with_goal_(?P<step>\d+)\.mp4$")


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
    # Videos are written with even sides (write_mp4 pads an odd one by a pixel): that pixel is cut off again.
    if rows == 3 * height + 1 and rows % 2 == 0:
        frames, rows = frames[:, :-1], rows - 1
    if cols % width == 1 and cols % 2 == 0:
        frames, cols = frames[:, :, :-1], cols - 1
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


def write_goal_strips(logdir: pathlib.Path, config: dict | None, out_dir: pathlib.Path,
                      rollout_frames: int = 4) -> list[pathlib.Path]:
    import imageio.v3 as iio
    videos = latest_goal_videos(logdir)
    if not videos:
        print(f"[viz] {logdir} has no goal report videos (videos/report_task_impl_*.mp4, written by "
              f"the director agent); no goal strip")
        return []
    size = (config or {}).get("env.size")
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


def write_acting_strip(logdir: pathlib.Path, config: dict | None, out_dir: pathlib.Path,
                       segments: int = 8) -> pathlib.Path | None:
    import imageio.v3 as iio
    videos = sorted((int(match.group("step")), path) for match, path in matching_videos(logdir, EPISODE_GOAL_VIDEO))
    if not videos:
        return None
    frames = iio.imread(videos[-1][1])
    every = int((config or {}).get("env_skill_duration", 8))
    path = out_dir / "acting_goals.png"
    ckpt.atomic_write_bytes(path, encode_png(episode_goal_strip(frames, every, segments)))
    print(f"[viz] {path}: frame | goal at the end of each goal period, from {videos[-1][1].name}")
    return path
