"""Which Pin Pad pads the agent stood on, per replay episode (an exploration measure for docs/results.md).

    python docs/results/pinpad_visits.py LOGDIR [LOGDIR ...] [--task pinpad_three]

A pad is drawn in full colour while the player stands on it and tinted otherwise, so the frames in
`LOGDIR/replay/*.npz` tell which pad the player was on at every step. Episodes are listed in the order
they finished (file names start with a timestamp) and numbered from 1, as in docs/results.md's tables.
Prints, per episode: its length (a shorter one was ended by a stop of the run, docs/troubleshooting.md), the
pads visited, the steps spent on each, how often the env registered each prefix of the target sequence
(1 → 2, 1 → 2 → 3, ...; the last one is a reward; read from the history in the status bar), and the reward;
then where the player stayed (its most frequent cell, the shares of steps in the left half x < 8 and the top
half y < 7) and the share of each action. Last, the distinct pads per full-length episode (the mean over all
of them and over the last 10) and the mean score of the last 20 full-length episodes, with its standard error.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from director.envs.pinpad import CELL, HEIGHT, LAYOUTS, MOVES, PAD_COLORS, STATUS_Y, WIDTH

ACTIONS = ("no-op", "down", "up", "right", "left")  # the order of pinpad.MOVES


def pad_under_player(images: np.ndarray, pads) -> np.ndarray:
    """Label of the pad drawn in full colour at each frame, 0 for none: int [T]."""
    labels = np.zeros(len(images), np.int64)
    for label, boxes in enumerate(pads, start=1):
        x0, _, y0, _ = boxes[0]
        # The top-left pixel of the pad's first box: full colour only while the player is on the pad
        # (a pixel the player covers is black, so look at a corner and its right neighbour cell).
        probe = images[:, [y0 * CELL, y0 * CELL], [x0 * CELL, (x0 + 1) * CELL]]
        lit = (probe == PAD_COLORS[label]).all(-1).any(-1)
        labels[lit] = label
    return labels


def player_cells(images: np.ndarray) -> np.ndarray:
    """[N] flat index (y · WIDTH + x) of the darkest world cell of each image [N, 64, 64, 3] (the status bar
    below the world left out): in an env frame (uint8) the player's cell, the only black one; in a decoded
    frame (floats in [0, 1]) where the model draws the player."""
    world = images[:, :HEIGHT * CELL].astype(np.float32)
    brightness = world.reshape(len(images), HEIGHT, CELL, WIDTH, CELL, 3).sum(axis=(2, 4, 5))
    return brightness.reshape(len(images), -1).argmin(axis=1)


def player_xy(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The player's cell (x [T], y [T]) in each frame."""
    cell = player_cells(images)
    return cell % WIDTH, cell // WIDTH


def where_and_how(images: np.ndarray, actions: np.ndarray) -> str:
    """The player's most frequent cell with its share of the steps, the shares in the left and top halves,
    and each action's share (actions one-hot [T, 5])."""
    x, y = player_xy(images)
    cells, counts = np.unique(y * WIDTH + x, return_counts=True)
    top = cells[counts.argmax()]
    shares = np.bincount(actions.argmax(-1), minlength=len(MOVES)) / len(actions)
    moves = ", ".join(f"{name} {share:.0%}" for name, share in zip(ACTIONS, shares))
    return (f"most often at x = {top % WIDTH}, y = {top // WIDTH} ({counts.max() / len(x):.0%}), "
            f"x < 8 {np.mean(x < 8):.0%}, y < 7 {np.mean(y < 7):.0%}; actions {moves}")


def history_in_status_bar(images: np.ndarray, num_pads: int) -> list[list[int]]:
    """The env's history at each frame, read from the status bar (entry i is cell x = 2i + 1, y = 14)."""
    histories = []
    for image in images:
        entries = []
        for i in range(num_pads):
            color = image[STATUS_Y * CELL, (2 * i + 1) * CELL]
            label = [k for k in range(1, num_pads + 1) if (color == PAD_COLORS[k]).all()]
            if not label:  # entries fill from the left; a gray cell ends the history
                break
            entries.append(label[0])
        histories.append(entries)
    return histories


def sequence_progress(images: np.ndarray, num_pads: int) -> np.ndarray:
    """How many pads of the target sequence the history ends with, at each frame: int [T] in 0..n.

    k means the history's last k entries are pads 1..k, so entering pads k + 1..n in order gives the
    reward (k = n from the rewarded step until the countdown clears the history)."""
    progress = np.zeros(len(images), np.int64)
    for t, history in enumerate(history_in_status_bar(images, num_pads)):
        for k in range(len(history), 0, -1):
            if history[-k:] == list(range(1, k + 1)):
                progress[t] = k
                break
    return progress


def registered_pads(histories: list[list[int]], num_pads: int) -> list[int]:
    """The pads in the order the env registered them, read from its history at each frame (as
    `history_in_status_bar` gives it), with a 0 where the env cleared the history (the teleport after a reward).

    The frames' pad colours alone do not tell this: a pad the player spawns on at reset and leaves with its
    first move (or after moving only into walls) is never registered, and the clear forgets the pads entered
    during the countdown."""
    entries = []
    for before, after in zip(histories[:-1], histories[1:]):
        if after == before:
            continue
        appended = bool(after) and (after[:-1] == before or (len(before) == num_pads and after[:-1] == before[1:]))
        if not appended:  # cleared, and at most one pad registered after the clear in the same step
            entries.append(0)
        if after:
            entries.append(after[-1])
    return entries


def prefix_counts(entered: list[int], n: int) -> list[int]:
    """For k = 2..n: how often the pads 1..k were registered in a row (k = n: the sequence completed); a 0 entry,
    a cleared history, ends the run."""
    counts = [0] * (n - 1)
    run = 0  # length of the target prefix that ends at the current entry
    for pad in entered:
        run = run + 1 if pad == run + 1 else (1 if pad == 1 else 0)
        if run >= 2:
            counts[run - 2] += 1
        if run == n:
            run = 0
    return counts


def prefill_episodes(lengths: list[int], fill: int, envs: int) -> int:
    """How many of the first episodes (`lengths` in the order they finished) the random prefill began: the
    `envs` envs step together from step 0, every transition one env step, and the prefill acts while fewer than
    `fill` steps (all envs together) were taken. Exact where the episodes have one length, as Pin Pad's."""
    clocks = [0] * max(envs, 1)  # each env's transitions so far: the step its current episode began at
    count = 0
    for length in lengths:
        env = clocks.index(min(clocks))  # with one length, the env whose episode ends next
        if clocks[env] * len(clocks) >= fill:
            break
        clocks[env] += length
        count += 1
    return count


def full_length_pads(lengths: list[int], visited: list[int], n: int = 10) -> tuple[float, float, int]:
    """The mean number of distinct pads stood on per full-length episode, over all of them and over the last n
    (a shorter episode, cut by a stop of the run, had fewer steps to wander), and how many there were."""
    counts = np.array([v for length, v in zip(lengths, visited) if length == max(lengths)])
    return float(counts.mean()), float(counts[-n:].mean()), len(counts)


def last_full_episodes(lengths: list[int], rewards: list[float], n: int = 20) -> tuple[float, float, int]:
    """Mean and standard error of the score over the last n episodes of full length (the longest; a shorter
    one was cut by a stop of the run), and how many there were (fewer than n in a short run)."""
    longest = max(lengths)
    full = [r for length, r in zip(lengths, rewards) if length == longest][-n:]
    spread = np.std(full, ddof=1) / np.sqrt(len(full)) if len(full) > 1 else float("nan")
    return float(np.mean(full)), float(spread), len(full)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logdirs", nargs="+", type=pathlib.Path)
    parser.add_argument("--task", default="pinpad_three")
    args = parser.parse_args(argv)
    pads = LAYOUTS[args.task.removeprefix("pinpad_")]
    for logdir in args.logdirs:
        print(f"== {logdir}")
        visited_counts, lengths, rewards = [], [], []
        for number, path in enumerate(sorted((logdir / "replay").glob("*.npz")), start=1):
            with np.load(path) as episode:
                episode_images = episode["image"]
                labels = pad_under_player(episode_images, pads)
                where = where_and_how(episode_images, episode["action"])
                reward = float(episode["reward"].sum())
                length = len(episode["reward"])  # shorter than the env's episodes: ended by a stop of the run
            steps = {k: int((labels == k).sum()) for k in range(1, len(pads) + 1)}
            visited = sorted(k for k, n in steps.items() if n)
            visited_counts.append(len(visited))
            lengths.append(length)
            rewards.append(reward)
            histories = history_in_status_bar(episode_images, len(pads))
            prefixes = prefix_counts(registered_pads(histories, len(pads)), len(pads))
            shown = ", ".join(f"1-{k + 2}: {c}" for k, c in enumerate(prefixes))
            print(f"episode {number:3d} ({length} steps): pads {visited or '-'} steps on pads {steps} "
                  f"prefixes {shown} reward {reward:g}\n    {where}")
        mean, last, count = full_length_pads(lengths, visited_counts)
        print(f"episodes {len(lengths)} ({count} of full length); distinct pads per full-length episode: "
              f"mean {mean:.2f}, last 10 mean {last:.2f}")
        mean, spread, count = last_full_episodes(lengths, rewards)
        print(f"score over the last {count} full-length episodes: {mean:.1f} ± {spread:.1f} (mean ± s.e.)")


if __name__ == "__main__":
    main()
