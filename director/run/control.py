"""When the training loop acts: its settings, periodic triggers (`Every` on the step clock, `Timer` on the wall
clock) and stop requests (`StopSignals`)."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

from director.console import say


@dataclasses.dataclass
class Settings:
    """The numbers the training loop runs by (director/run/build.py reads them from the config)."""

    steps: int
    train_every: int = 16
    train_steps: int = 1
    train_fill: int = 10000
    eval_fill: int = 0
    pretrain: int = 1
    log_every: int = 10000
    save_every: int = 30000
    log_seconds: float = 0.0   # also log after this many seconds; 0: only on the step clock
    save_seconds: float = 0.0  # also save after this many seconds; 0: only on the step clock
    video_every: int = 30000
    report_every: int = 0  # 0: with every log (the reference)
    batch_size: int = 16
    max_nonfinite: int = 10
    log_keys_video: tuple[str, ...] = ("image",)
    progress: bool = False  # a live progress bar on stderr (when it is a terminal)


class Every:
    """Fires at the first call, then whenever step >= last + every, advancing `last` by whole periods."""

    def __init__(self, every: int):
        self.every = every
        self.last: int | None = None

    def __call__(self, step: int) -> bool:
        if self.every <= 0:
            return False
        if self.last is None:
            self.last = step
            return True
        if step >= self.last + self.every:
            self.last += self.every * ((step - self.last) // self.every)
            return True
        return False


class Timer:
    """Fires once `seconds` passed since it started or last fired (or was `restart`ed); never when seconds <= 0."""

    def __init__(self, seconds: float, clock: Callable[[], float] = time.monotonic):
        self.seconds, self.clock = seconds, clock
        self.start = clock()

    def restart(self) -> None:
        self.start = self.clock()

    def __call__(self) -> bool:
        if self.seconds <= 0 or self.clock() - self.start < self.seconds:
            return False
        self.restart()
        return True


class Clocks:
    """Named `Every` triggers; their state is each one's `last` step."""

    def __init__(self, **periods: int):
        self.clocks = {name: Every(every) for name, every in periods.items()}

    def __getitem__(self, name: str) -> Every:
        return self.clocks[name]

    def state_dict(self) -> dict[str, int | None]:
        return {name: clock.last for name, clock in self.clocks.items()}

    def load_state_dict(self, state: dict[str, int | None]) -> None:
        for name, last in state.items():
            self.clocks[name.removeprefix("should_")].last = last  # earlier versions: `should_train`, ...


class Rate:
    """Steps per second between calls; None when no step was taken or less than a second passed."""

    def __init__(self):
        self.restart(0)

    def restart(self, step: int) -> None:
        """Measures from now and `step` on (e.g. a resumed run's step, after the uncounted eval prefill)."""
        self.last = (time.time(), step)

    def __call__(self, step: int) -> float | None:
        now, (then, last_step) = time.time(), self.last
        self.last = (now, step)
        if step > last_step and now - then >= 1.0:  # a shorter span gives no useful rate
            return (step - last_step) / (now - then)
        return None


class Interrupted(KeyboardInterrupt):
    """Training stopped on SIGINT or SIGTERM after a whole step (with a checkpoint once training began)."""


class StopSignals:
    """Within `with`, the first SIGINT/SIGTERM only sets `signal`; the loop stops at the next whole step.

    A second signal interrupts at once, unless `repeated` is False: under torchrun, which passes the
    signals it receives on to its ranks (so Ctrl-C reaches each rank twice) and kills them itself when
    they take too long. Handlers are installed only in the main thread.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, repeated: bool = True):
        self.signal: int | None = None
        self.repeated = repeated
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous = {}

    @property
    def name(self) -> str:
        return signal.Signals(self.signal).name if self.signal is not None else ""

    def raise_if_asked(self, step: int, save: Callable[[], pathlib.Path] | None, agreed: int | None = None) -> None:
        """After a signal: saves (with `save`, once training began), says what happened, raises Interrupted.

        `agreed` is the signal that the ranks of a distributed run agreed on (0: none; docs/distributed.md),
        which then decides instead of this process's own: a signal that arrives after the ranks agreed
        waits for the next agreement.
        """
        number = self.signal if agreed is None else agreed or None
        if number is None:
            return
        name = signal.Signals(number).name + ("" if number == self.signal else " (sent to another rank)")
        if save is not None:
            message = f"stopped by {name} at step {step:,}; saved {save()}; the same command continues"
        else:  # a checkpoint now would make the resumed run skip the rest of the prefill
            message = (f"stopped by {name} at step {step:,} while prefilling, which no checkpoint "
                       f"holds; the same command prefills again")
        say(f"[train] {message}")  # also when stdout is a closed pipe: the checkpoint is saved
        raise Interrupted(message)

    def _handle(self, number: int, frame) -> None:
        if self.signal is not None:
            if self.repeated:
                raise KeyboardInterrupt
            return
        self.signal = number
        hint = " (Ctrl-C again: at once)" if self.repeated else ""
        message = f"\n[train] {signal.Signals(number).name}: stopping after this step{hint}"
        try:
            say(message)
        except RuntimeError:  # the signal came in the middle of a write to stdout, which may not be re-entered
            try:
                os.write(2, (message + "\n").encode())
            except OSError:  # stderr is gone as well; the stop itself still happens
                pass
