"""Learning curves of several runs as one: the interquartile mean with a bootstrap confidence interval.

This is the aggregate Agarwal et al. recommend ("Deep Reinforcement Learning at the Edge of the Statistical
Precipice", NeurIPS 2021, the rliable library): the IQM is the mean of the middle half of the scores, robust to
an outlying run yet less noisy than the median; over several tasks it pools the (normalised) scores of every
run of every task, and its interval comes from a stratified bootstrap, which resamples the runs of each task
with replacement so that every replicate keeps every task. Each run is first averaged within the bins of a
common step grid, so runs logged at different steps line up.
"""

from __future__ import annotations

import numpy as np

Curve = tuple[np.ndarray, np.ndarray]  # (steps [K], values [K])


def iqm(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: the mean after cutting floor(n/4) of the smallest and of the largest values."""
    values = np.sort(values, axis=axis)
    n = values.shape[axis]
    cut = n // 4
    return np.take(values, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def bin_runs(curves: list[Curve], bins: int) -> tuple[np.ndarray, np.ndarray]:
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


def iqm_interval(per_task: list[np.ndarray], rng: np.random.Generator, level: float = 0.95,
                 reps: int = 2000) -> tuple[float, float, float]:
    """(IQM, low, high) of the pooled values of all tasks (`per_task`: one array of run values per task).

    The percentile interval comes from `reps` stratified bootstrap replicates: each task's runs resampled
    with replacement, as many as it has. Where every task has a single run there is nothing to resample:
    the interval is NaN.
    """
    middle = float(iqm(np.concatenate(per_task)))
    if all(len(values) < 2 for values in per_task):
        return middle, np.nan, np.nan
    replicates = [values[rng.integers(0, len(values), (reps, len(values)))] if len(values) > 1
                  else np.broadcast_to(values, (reps, 1)) for values in per_task]
    low, high = np.quantile(iqm(np.concatenate(replicates, axis=1)), [(1 - level) / 2, (1 + level) / 2])
    return middle, float(low), float(high)


def binned_iqm_ci(curves: list[Curve], bins: int, tasks: list | None = None, level: float = 0.95,
                  reps: int = 2000, seed: int = 0):
    """The IQM over runs per bin, with its bootstrap confidence interval (`iqm_interval`).

    `tasks` names the task of each curve (default: all of one task). Returns (centres [bins], IQM [bins],
    low [bins], high [bins], n [bins]: the runs with a value); the IQM is NaN in a bin where a task has no
    run with a value, the interval where no task has two. `seed` fixes the bootstrap.
    """
    centres, per_run = bin_runs(curves, bins)
    tasks = np.asarray([0] * len(curves) if tasks is None else tasks, dtype=object)
    names = list(dict.fromkeys(tasks))
    rng = np.random.default_rng(seed)
    middle, low, high = (np.full(bins, np.nan) for _ in range(3))
    has_value = ~np.isnan(per_run)
    for j in range(bins):
        per_task = [per_run[(tasks == name) & has_value[:, j], j] for name in names]
        if all(len(values) for values in per_task):
            middle[j], low[j], high[j] = iqm_interval(per_task, rng, level, reps)
    return centres, middle, low, high, has_value.sum(axis=0)
