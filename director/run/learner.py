"""The learning half of the training loop: agent updates on replay batches (Algorithm 1, lines 10-19).

Also counts the updates in which some optimiser skipped its step on a non-finite loss, and names
the module whose loss stayed non-finite for `max_nonfinite` updates in a row.
"""

from __future__ import annotations

import pathlib
from collections.abc import Callable
from typing import Any

from director.agent import Agent
from director.replay import Replay


class TrainingDiverged(RuntimeError):
    """Too many consecutive non-finite losses."""


class Learner:
    def __init__(self, agent: Agent, replay: Replay, batch_size: int, max_nonfinite: int):
        self.agent, self.replay = agent, replay
        self.batch_size, self.max_nonfinite = batch_size, max_nonfinite
        self.optimizers = agent.optimizers()  # none: nothing to learn, no batches, no update counts
        self.updates = 0
        self.nonfinite_updates = 0  # updates in which some optimiser skipped a non-finite loss
        self.last_batch: dict | None = None

    def update(self) -> dict[str, Any]:
        """One update on a fresh batch; returns its metrics ({} for an agent with nothing to learn)."""
        if not self.optimizers:
            return {}
        batch = self.replay.sample(self.batch_size)
        before = self._counters()
        metrics = self.agent.update(batch)
        self.updates += 1
        self.last_batch = batch
        # An optimiser that skipped its step in this update has a changed counter pair with skipped > 0.
        if any(count != before[name] and count[1] > 0 for name, count in self._counters().items()):
            self.nonfinite_updates += 1
        return metrics

    def forget_skips(self) -> None:
        """Starts every optimiser's count of consecutive skipped updates afresh (after a restore)."""
        for opt in self.optimizers.values():
            opt.skipped = 0

    def diverged(self) -> str | None:
        """The module whose loss was non-finite `max_nonfinite` times in a row, if any."""
        return next((name for name, opt in self.optimizers.items() if opt.skipped >= self.max_nonfinite), None)

    def stop_if_diverged(self, step: int, save: Callable[[], pathlib.Path]) -> None:
        """After an update: TrainingDiverged, with a checkpoint written by `save`, when `diverged()`."""
        name = self.diverged()
        if name:
            path = save()
            raise TrainingDiverged(f"the {name} loss was non-finite for {self.max_nonfinite} consecutive "
                                   f"updates; stopped at step {step:,} with a checkpoint in {path}")

    def _counters(self) -> dict[str, tuple[int, int]]:
        return {name: (opt.steps, opt.skipped) for name, opt in self.optimizers.items()}
