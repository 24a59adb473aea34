"""Which parts of a training run its checkpoints hold, in which order; writing and restoring them, and what a
resumed run says.

The parts and their adapters are director/run/state.py's; the files are director/checkpoint.py's.
"""

from __future__ import annotations

import pathlib
from typing import Any

import torch

from director import distributed
from director.checkpoint import CheckpointDir
from director.console import say
from director.run.state import Attribute, CudaRNG, RunState, Saved, TorchRNG, checkpoint_state, keep, restore


class RunCheckpoints:
    """The checkpoints of `trainer` (director/run/train.py: its counters `step` and `logged_step`, learner, step
    clocks, agents, replays, driver, episode statistics, pending metrics and videos) in `checkpoints`, with the run's
    `config` saved alongside for its readers."""

    def __init__(self, trainer: Any, checkpoints: CheckpointDir, config: dict | None, device: str | torch.device):
        self.trainer, self.checkpoints, self.device = trainer, checkpoints, device
        self.restored: pathlib.Path | bool | None = None  # the checkpoint restored, False: none, None: not yet
        t, learner = trainer, trainer.learner
        self.state = RunState()
        # In the order of earlier versions' checkpoints; `local`: each rank's own.
        self.state.add(step=Attribute(t, "step"), updates=Attribute(learner, "updates"), every=t.clocks,
                       agent=t.agent)
        self.state.add(random_agent=t.random_agent, replay=t.replay, torch_rng=TorchRNG(), local=True)
        self.state.add(logged_step=Attribute(t, "logged_step"),  # older checkpoints: logged at their step
                       missing=lambda: setattr(t, "logged_step", t.step))
        self.state.add(nonfinite_updates=Attribute(learner, "nonfinite_updates"), missing=keep)
        self.state.add(driver=t.driver, episodes=t.episodes, pending=t.pending, cuda_rng=CudaRNG(device), missing=keep,
                       local=True)
        self.state.add(config=Saved(config), missing=keep)
        if t.eval_replay is not None:
            self.state.add(eval_replay=t.eval_replay, missing=keep, local=True)
        self.state.add(videos=t.videos, missing=keep, local=True)

    def state_dict(self) -> dict[str, Any] | None:
        """The checkpoint's contents (on several ranks: a collective, None on all ranks but the lead)."""
        return checkpoint_state(self.state)

    def save(self) -> pathlib.Path:
        """Writes a checkpoint (the lead, with every rank's own parts); returns its path on every rank.

        Each rank first writes its envs' unfinished episodes as they stand (Replay.save_unfinished), so that
        a resume after a kill without warning still has every step the checkpoint counts.
        """
        self.trainer.replay.save_unfinished()
        state = self.state_dict()

        def write() -> pathlib.Path:
            self.trainer.logger.sync()  # the records up to this step reach the disk before the checkpoint does
            return self.checkpoints.save(self.trainer.step, state)
        return distributed.from_lead(write)

    def save_and_flush(self) -> pathlib.Path:
        """Before the run stops: the envs' unfinished episodes into the replay (a resumed run's envs start new
        ones, Replay.end_unfinished), then `save`, and the metrics written so far flushed."""
        kept = sum(distributed.all_gather(self.trainer.replay.end_unfinished()))
        if kept and distributed.world().lead:
            say(f"[train] kept the envs' unfinished episodes in the replay ({kept:,} steps)")  # stdout may be closed
        path = self.save()
        self.trainer.logger.flush()
        return path

    def restore(self) -> pathlib.Path | None:
        """Loads the newest usable checkpoint, if any, and returns its path; writes nothing but the renaming
        aside of an unusable newer one (checkpoint.CheckpointDir.load_latest).

        The optimisers' counts of consecutive skipped updates start from zero: the run stops after
        `max_nonfinite` skips in a row in this process, not after a count an old checkpoint holds.
        """
        found = restore(self.state, self.checkpoints, self.device)
        nets = getattr(self.trainer.agent, "nets", None)
        if isinstance(nets, torch.nn.Module):  # the same weights on every rank, restored or fresh
            distributed.share_module(nets)
        self.trainer.learner.forget_skips()
        self.restored = found or False
        return found

    def resume(self) -> bool:
        """Restores the newest checkpoint unless `restore` ran already; drops the metric records after its step
        (the lead) and says so, and what the replays hold. Whether the run continues from a checkpoint.

        Without a checkpoint every record is dropped: they belong to a run that died before its first
        checkpoint and whose steps are about to be taken again.
        """
        resumed = self.restore() is not None if self.restored is None else bool(self.restored)
        t, world = self.trainer, distributed.world()
        if world.lead:
            dropped = t.logger.resume(t.step)
            if self.restored:
                print(f"[train] resumed from {self.restored.name} at step {t.step:,}"
                      + (f" ({dropped} metric records after it dropped)" if dropped else ""))
            elif dropped:
                print(f"[train] no checkpoint; dropped {dropped} metric records of an earlier attempt")
        counts = distributed.all_gather((t.replay.episodes, t.replay.steps, t.replay.recovered_steps))
        episodes, steps, recovered = map(sum, zip(*counts))
        print(f"[train] replay holds {episodes} episodes, {steps:,} steps"
              + (f" in {world.size} shards" if world.size > 1 else "")
              + (f" ({recovered:,} of them from the envs' unfinished episodes at the checkpoint, ended there)"
                 if recovered else ""))
        return resumed

    def continue_from(self) -> str:
        """How to go on after the run stopped."""
        latest = self.checkpoints.latest()
        if latest is None:
            return "no checkpoint was written yet: the same command starts the run again"
        return f"the newest checkpoint is {latest}: the same command continues from it"
