"""The live progress bar of `director train`: env steps of the budget, rate, ETA, updates, latest score and losses.

A tqdm bar on stderr, shown only when stderr is a terminal (a log file gets the metric lines alone).
The training loop calls `update(step, values)` after every vector step; the bar redraws at most a few
times a second, so this costs nothing next to an env step.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping

SHOWN = {"updates": "train/updates", "score": "episode/score", "model_loss": "train/model_loss_mean"}
# postfix name -> the metric shown there, once the run has a value of it


class ProgressBar:
    def __init__(self, total: int, initial: int = 0, enabled: bool = True, stream=None, description: str = "train"):
        stream = stream or sys.stderr
        self.bar = None
        if enabled and getattr(stream, "isatty", lambda: False)():
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=initial, file=stream, unit="step", unit_scale=True,
                            dynamic_ncols=True, desc=description, smoothing=0.05, mininterval=0.5)
        self.step = initial
        self.latest: dict[str, float] = {}

    def phase(self, description: str) -> None:
        if self.bar is not None:
            self.bar.set_description(description, refresh=False)

    def note(self, values: Mapping[str, float]) -> None:
        """Keeps the latest value of each shown metric that `values` holds."""
        for name, key in SHOWN.items():
            value = values.get(key)
            if isinstance(value, (int, float)) and math.isfinite(value):
                self.latest[name] = float(value)

    def update(self, step: int) -> None:
        if self.bar is None:
            self.step = step
            return
        self.bar.set_postfix({name: f"{value:.4g}" for name, value in self.latest.items()}, refresh=False)
        self.bar.update(step - self.step)
        self.step = step

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
