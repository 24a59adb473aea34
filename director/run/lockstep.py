"""The training loop's decisions at each vector step: stop on a signal, stop on an env that failed for good, and
log or save when a wall-clock timer fired.

One process takes them alone. The ranks of a distributed run (docs/distributed.md) that run a phase in step take
them together, after the envs' step and before its callbacks (whose updates are collectives): all ranks stop when
one was sent a signal or lost an env, and the lead's timers decide when every rank logs and saves. A rank
that stops answering stops the others with PeerLost (director/distributed.py).
"""

from __future__ import annotations

import contextlib
import pathlib
from collections.abc import Callable, Iterator
from typing import TypeVar

from director import distributed
from director.run.control import StopSignals, Timer
from director.run.driver import EnvFailed

T = TypeVar("T")


class Lockstep:
    """The stop signals and the `log` and `save` timers of a run (`log_seconds`, `save_seconds`; 0: never)."""

    def __init__(self, log_seconds: float, save_seconds: float):
        self.timers = {"log": Timer(log_seconds), "save": Timer(save_seconds)}
        self.signals = StopSignals()
        self.together = False
        self.save: Callable[[], pathlib.Path] | None = None
        self._agreed: dict[str, bool] | None = None  # on several ranks: the lead's timers, as agreed at this step

    @contextlib.contextmanager
    def watch(self, where: Callable[[], str]) -> Iterator[None]:
        """Within `with` (a run): stop signals are caught (StopSignals); the PeerLost of a rank that stopped
        answering gets `where()` added (the step, and how to go on)."""
        self.signals = StopSignals(repeated=not distributed.forwarded_signals())
        with self.signals:
            try:
                yield
            except distributed.PeerLost as error:
                raise distributed.PeerLost(f"{error}; {where()}") from error

    def begin(self, together: bool, save: Callable[[], pathlib.Path] | None) -> None:
        """A phase starts: in step with the other ranks (`together`, when there are several) or alone. `save`
        writes a checkpoint before a stop and returns its path; None while prefilling (no checkpoint, and the
        save timer does not count)."""
        self.together, self.save = together and distributed.active(), save
        self._agreed = None

    def collect(self, step: int, envs_step: Callable[[], T]) -> T:
        """`envs_step()` (the envs' step at env step `step`) with the decisions around it: before it, alone, a
        stop on a signal (Interrupted); after it, a stop on an env that failed for good (EnvFailed) and, in step
        with other ranks, their agreement."""
        if not self.together:
            self.signals.raise_if_asked(step, self.save)
        failure = None
        try:
            transitions = envs_step()
        except EnvFailed as error:
            failure = error
        self._agree(step, failure)  # raises when `failure` is set
        return transitions

    def _agree(self, step: int, failure: EnvFailed | None) -> None:
        """After the envs' step (`failure`: the env error it raised, if any): stops (EnvFailed) when an env failed
        for good; in step with other ranks, also when any rank failed or was sent a signal, and agrees on the
        lead's timers."""
        if not self.together:
            if failure is not None:
                raise self._env_failed(failure, step) from failure
            return
        lead = distributed.world().lead
        signal, failed, log, save = distributed.any_flags(
            self.signals.signal or 0, int(failure is not None), int(lead and self.timers["log"]()),
            int(lead and self.save is not None and self.timers["save"]()))
        if failed:
            messages = distributed.all_gather(None if failure is None else str(failure))
            error = EnvFailed("; ".join(f"rank {rank}: {text}" for rank, text in enumerate(messages) if text))
            raise self._env_failed(error, step) from failure
        self.signals.raise_if_asked(step, self.save, agreed=signal)
        self._agreed = {"log": bool(log), "save": bool(save)}

    def due(self, name: str, clock_fired: bool) -> bool:
        """Whether to log (`name` 'log') or save ('save') now: when the step clock fired or else the timer (this
        process's own, or the agreed one); the timer restarts either way."""
        if clock_fired or (self.timers[name]() if self._agreed is None else self._agreed[name]):
            self.timers[name].restart()
            return True
        return False

    def _env_failed(self, error: EnvFailed, step: int) -> EnvFailed:
        """The error to stop with after an env failed for good: with a checkpoint once training began."""
        if self.save is not None:
            return EnvFailed(f"{error}; stopped at step {step:,} with a checkpoint in {self.save()}; "
                             f"the same command continues")
        return EnvFailed(f"{error}; stopped at step {step:,} while prefilling, which no checkpoint holds")
