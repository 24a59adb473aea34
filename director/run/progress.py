"""The live progress bar of `director train`: env steps of the budget, rate, ETA, updates, latest score and losses.

A tqdm bar on stderr, shown only when stderr is a terminal (a log file gets the metric lines alone).
The training loop calls `update(step)` after every vector step; the bar redraws at most a few
times a second, so this costs nothing next to an env step. Within `with ProgressBar(...)`, what is printed
to sys.stdout (the metric lines, the loop's messages) appears above the bar, line by line, instead of
being appended to the bar's line.
"""

from __future__ import annotations

import math
import os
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
            columns = terminal_columns(stream)  # 0 where the terminal does not say (some ptys), to tqdm no bar
            self.bar = tqdm(total=total, initial=initial, file=stream, unit="step", unit_scale=True,
                            dynamic_ncols=columns > 0, ncols=None if columns > 0 else 100, desc=description,
                            smoothing=0.05, mininterval=0.5)
        self.step = initial
        self.latest: dict[str, float] = {}
        self._stdout = None

    def __enter__(self) -> ProgressBar:
        if self.bar is not None:
            self._stdout, sys.stdout = sys.stdout, LinesAbove(sys.stdout, self.bar)
        return self

    def __exit__(self, *exc) -> None:
        if self._stdout is not None:
            sys.stdout.flush()
            sys.stdout, self._stdout = self._stdout, None
        self.close()

    def phase(self, description: str) -> None:
        """Names the phase of the loop on the bar (shown at once: the eval prefill does not move the bar)."""
        if self.bar is not None:
            self.bar.set_description(description)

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


class LinesAbove:
    """A text stream that writes whole lines above a tqdm bar: it clears the bar, writes them and draws it again."""

    def __init__(self, stream, bar):
        self.stream, self.bar = stream, bar
        self.pending = ""

    def write(self, text: str) -> int:
        self.pending += text
        if "\n" in self.pending:
            lines, _, self.pending = self.pending.rpartition("\n")
            self.bar.clear()
            self.stream.write(lines + "\n")
            self.stream.flush()
            self.bar.refresh()
        return len(text)

    def flush(self) -> None:
        if self.pending:  # a line without its end yet: written as it is
            self.stream.write(self.pending)
            self.pending = ""
        self.stream.flush()

    def __getattr__(self, name: str):
        return getattr(self.stream, name)


def terminal_columns(stream) -> int:
    """The width of the terminal `stream` writes to; 0 when it reports none."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return 0
