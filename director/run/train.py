"""The training loop: Algorithm 1 of the paper, in three phases of acting (docs/algorithm.md §9).

The `Trainer` receives built objects (director/run/build.py makes them from a config) and runs

  eval prefill  random actions into the eval replay, whose data only feeds the `eval/` reports;
  prefill       random actions into the train replay, then `pretrain` updates;
  train         the agent acts; one update every `train_every` env steps (summed over envs),

each a driver loop with its own callbacks per env transition (count, replay, episode statistics,
"update if due") and per vector step (video, log line, checkpoint when due). Everything needed to
continue is in the checkpoint (`self.state`); the replays reload their episodes from disk.

On several ranks (docs/distributed.md) every rank runs this loop on its own envs and replay shard, in
step: `step` counts the env steps of all ranks, so the clocks fire at the same steps everywhere; the
decisions that lead to collectives (prefill done, stop, env failure) are taken by all ranks together
(director/distributed.py); the lead alone prefills the eval replay and writes metrics, videos and
checkpoints, with the metrics of every rank.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Callable
from typing import Any

import torch

from director import checkpoint as ckpt
from director import distributed
from director.agent import Agent
from director.logger import Logger, to_scalar
from director.replay import Replay
from director.run.control import Clocks, Rate, Settings, StopSignals, Timer
from director.run.driver import Driver, EnvFailed
from director.run.episodes import EpisodeLengths, EpisodeStats, VideoRecorder
from director.run.learner import Learner, TrainingDiverged
from director.run.progress import ProgressBar
from director.run.state import (
    Attribute,
    CudaRNG,
    PendingMetrics,
    RunState,
    Saved,
    TorchRNG,
    checkpoint_state,
    keep,
    restore,
    resume_logs,
)


@dataclasses.dataclass
class Phase:
    name: str
    agent: Agent
    on_transition: list[Callable[[dict, int], None]]  # per env transition
    after_step: list[Callable[[], None]]              # per vector step
    done: Callable[[], bool]
    training: bool = False  # reports are logged and a stop saves a checkpoint only while training
    together: bool = True   # all ranks run the phase in step; False: one rank alone, without collectives


class Trainer:
    def __init__(self, agent: Agent, random_agent: Agent, replay: Replay, driver: Driver, logger: Logger,
                 checkpoints: ckpt.CheckpointDir, settings: Settings, episodes: EpisodeStats,
                 eval_replay: Replay | None = None, device: str | torch.device = "cpu", config: dict | None = None,
                 task: str = "the task"):
        self.agent, self.random_agent, self.replay, self.eval_replay = agent, random_agent, replay, eval_replay
        self.driver, self.logger, self.checkpoints, self.settings = driver, logger, checkpoints, settings
        self.episodes, self.device = episodes, device
        self.world = distributed.world()
        s = settings
        self.learner = Learner(agent, replay, s.batch_size, s.max_nonfinite)
        self.step, self.logged_step = 0, -1  # env steps (summed over envs and ranks), the step of the last log line
        self.clocks = Clocks(train=s.train_every, log=s.log_every, save=s.save_every, video=s.video_every,
                             report=s.report_every or s.log_every)
        self.log_timer, self.save_timer = Timer(s.log_seconds), Timer(s.save_seconds)  # besides the step clocks
        self._fired: dict[str, bool] | None = None  # on several ranks: the lead's timers, as agreed at this step
        self.progress = ProgressBar(s.steps, enabled=False)
        self.videos = VideoRecorder(s.log_keys_video)
        self.pending = PendingMetrics()
        self.phase: Phase | None = None
        self.restored: pathlib.Path | bool | None = None  # the checkpoint restored, False: none, None: not yet
        self._rate = Rate()
        self._record = [self._count, replay.add, self._add_episode]  # per transition while the replay fills
        self._lengths = EpisodeLengths(replay.chunk, task)  # the prefills stop early when episodes are too short
        self._periodic = [self._video_if_due, self._log_if_due, self._show_progress]
        driver.on_step(lambda transition, worker: [f(transition, worker) for f in self.phase.on_transition])
        self.state = RunState()
        # In the order of earlier versions' checkpoints; `local`: each rank's own.
        self.state.add(step=Attribute(self, "step"), updates=Attribute(self.learner, "updates"), every=self.clocks,
                       agent=agent)
        self.state.add(random_agent=random_agent, replay=replay, torch_rng=TorchRNG(), local=True)
        self.state.add(logged_step=Attribute(self, "logged_step"),  # older checkpoints: logged at their step
                       missing=lambda: setattr(self, "logged_step", self.step))
        self.state.add(nonfinite_updates=Attribute(self.learner, "nonfinite_updates"), missing=keep)
        self.state.add(driver=driver, episodes=episodes, pending=self.pending, cuda_rng=CudaRNG(), missing=keep,
                       local=True)
        self.state.add(config=Saved(config), missing=keep)
        if eval_replay is not None:
            self.state.add(eval_replay=eval_replay, missing=keep, local=True)

    # --- the phases ---------------------------------------------------------
    def run(self) -> None:
        """Prefills, trains to `settings.steps` and saves; on SIGINT/SIGTERM saves and raises Interrupted.

        Restores the newest usable checkpoint first, unless `restore()` was called already.
        An env that fails for good (EnvFailed) stops the run with a checkpoint once training began.
        On several ranks, a rank that stops answering stops the others with PeerLost.
        """
        with StopSignals(repeated=not distributed.forwarded_signals()) as self._stop:
            try:
                self._phases()
            except distributed.PeerLost as error:
                raise distributed.PeerLost(f"{error}; stopped at step {self.step:,}; {self._continue_from()}") \
                    from error

    def _phases(self) -> None:
        resumed = self.restore() if self.restored is None else bool(self.restored)
        if self.world.lead:
            resume_logs(self.logger, self.step, self.restored or None)
        episodes, steps = map(sum, zip(*distributed.all_gather((self.replay.episodes, self.replay.steps))))
        print(f"[train] replay holds {episodes} episodes, {steps:,} steps"
              + (f" in {self.world.size} shards" if self.world.size > 1 else ""))
        show = self.settings.progress and self.world.lead
        with ProgressBar(self.settings.steps, self.step, show) as self.progress:
            self._eval_prefill()
            self._rate.restart(self.step)  # env steps per second of the counted steps from here on
            if not resumed or not self._replays_ready():
                self._prefill()
            self._train()
        if self.step > self.logged_step:  # a resumed run that was already done logs nothing twice
            self._log(report=True)
        self.save()
        self.logger.flush()

    def _replays_ready(self) -> bool:
        """Whether every rank's replay holds an episode to sample from."""
        return distributed.all_true(self.replay.episodes > 0)

    def _continue_from(self) -> str:
        latest = self.checkpoints.latest()
        if latest is None:
            return "no checkpoint was written yet: the same command starts the run again"
        return f"the newest checkpoint is {latest}: the same command continues from it"

    def _eval_prefill(self) -> None:
        """Random actions into the eval replay until this phase took `eval_fill` steps and an episode ended."""
        fill, replay = self.settings.eval_fill, self.eval_replay
        if replay is None or fill <= 0 or (replay.steps >= fill and replay.episodes):
            return
        print(f"[train] prefilling the eval replay ({fill:,} steps)")
        steps = []  # one entry per transition; these steps do not count as training steps

        def done() -> bool:
            if len(steps) > 100 * max(fill, 1000):
                raise RuntimeError("eval prefill produced no episode long enough for the replay chunk")
            return len(steps) >= fill and replay.episodes > 0

        self.driver.reset()
        self._run(Phase("eval prefill", self.random_agent,
                        [replay.add, self._lengths.add, lambda t, worker: steps.append(worker)],
                        [self._lengths.check], done, together=False))  # the lead's alone: no other rank has one
        self.driver.reset()  # the train replay starts from fresh episodes

    def _prefill(self) -> None:
        """Random actions into the train replay up to `train_fill` steps and an episode; then `pretrain` updates."""
        s = self.settings
        if self.step < s.train_fill or not self._replays_ready():
            print(f"[train] prefilling the replay with the random agent ({s.train_fill:,} steps)")
            self._run(Phase("prefill", self.random_agent, self._record + [self._lengths.add],
                            self._periodic + [self._lengths.check],
                            lambda: self.step >= s.steps or (self.step >= s.train_fill and self._replays_ready())))
        for _ in range(s.pretrain if self._replays_ready() else 0):
            self._update()
        self.driver.state = None  # the envs continue their episodes under the agent

    def _train(self) -> None:
        """The agent acts, with an update every `train_every` env steps and a checkpoint every `save_every`."""
        self._run(Phase("train", self.agent, self._record + [self._update_if_due],
                        self._periodic + [self._save_if_due], lambda: self.step >= self.settings.steps,
                        training=True))

    def _run(self, phase: Phase) -> None:
        self.phase = phase
        self.progress.phase(phase.name)
        self.videos.new_agent()

        def act(obs, state):
            outputs, state = phase.agent.policy(obs, state, "train", video=self.videos.recording(obs))
            for name, frames in self.videos.add(obs, outputs).items():
                self.logger.video(self.step, name, frames)
            return outputs["action"], state

        together = phase.together and distributed.active()
        self._fired = None
        while not phase.done():
            failure = None
            if not together:
                self._stop.raise_if_asked(self.step, self._save_and_flush if phase.training else None)
            try:
                transitions = self.driver.collect(act)
            except EnvFailed as error:
                if not together:
                    raise self._env_failed(error, phase) from error
                failure = error
            if together:  # before the callbacks: their updates are collectives
                self._fired = self._agree(phase, failure)
            self.driver.emit(transitions)
            for hook in phase.after_step:
                hook()

    def _agree(self, phase: Phase, failure: EnvFailed | None) -> dict[str, bool]:
        """All ranks stop together when one was sent a stop signal or lost an env for good, and log or save
        together when the lead's wall-clock timers fire; returns which timers fired."""
        lead = self.world.lead
        signal, failed, log, save = distributed.any_flags(
            self._stop.signal or 0, int(failure is not None), int(lead and self.log_timer()),
            int(lead and phase.training and self.save_timer()))
        if failed:
            messages = distributed.all_gather(None if failure is None else str(failure))
            error = EnvFailed("; ".join(f"rank {rank}: {text}" for rank, text in enumerate(messages) if text))
            raise self._env_failed(error, phase) from failure
        self._stop.raise_if_asked(self.step, self._save_and_flush if phase.training else None, agreed=signal)
        return {"log": bool(log), "save": bool(save)}

    def _env_failed(self, error: EnvFailed, phase: Phase) -> EnvFailed:
        """The error to stop with after an env failed for good: with a checkpoint once training began."""
        if phase.training:
            return EnvFailed(f"{error}; stopped at step {self.step:,} with a checkpoint in {self._save_and_flush()}; "
                             f"the same command continues")
        return EnvFailed(f"{error}; stopped at step {self.step:,} while prefilling, before the first checkpoint")

    # --- per env transition -------------------------------------------------
    def _count(self, transition: dict, worker: int) -> None:
        self.step += self.world.size  # every rank takes this step with its own envs

    def _add_episode(self, transition: dict, worker: int) -> None:
        metrics = self.episodes.add(transition, worker) or {}
        self.pending.add(metrics)
        self.progress.note(metrics)

    def _update_if_due(self, transition: dict, worker: int) -> None:
        if self.clocks["train"](self.step):
            for _ in range(self.settings.train_steps):
                self._update()

    def _update(self) -> None:
        metrics = {f"train/{k}": v for k, v in self.learner.update().items()}
        self.pending.add(metrics)
        self.progress.note({"train/updates": self.learner.updates,
                            "train/model_loss_mean": to_scalar(metrics.get("train/model_loss_mean"))})
        name = self.learner.diverged()
        if name:
            path = self.save()
            raise TrainingDiverged(f"the {name} loss was non-finite for {self.settings.max_nonfinite} consecutive "
                                   f"updates; stopped at step {self.step:,} with a checkpoint in {path}")

    # --- per vector step ------------------------------------------------------
    def _video_if_due(self) -> None:
        if self.clocks["video"](self.step) and self.world.lead:
            self.videos.wanted = True

    def _log_if_due(self) -> None:
        if self.clocks["log"](self.step) or self._timer_fired("log", self.log_timer):
            self.log_timer.restart()
            self._log()

    def _save_if_due(self) -> None:
        if self.clocks["save"](self.step) or self._timer_fired("save", self.save_timer):
            self.save_timer.restart()
            self.save()

    def _timer_fired(self, name: str, timer: Timer) -> bool:
        return timer() if self._fired is None else self._fired[name]

    def _show_progress(self) -> None:
        self.progress.update(self.step)

    def _log(self, report: bool = False) -> None:
        """Logs the metrics since the last call (of every rank); agent reports when due (or `report`)."""
        batch = self.learner.last_batch
        report = self.phase.training and batch is not None and (self.clocks["report"](self.step) or report)
        ranks = distributed.gather((self.pending.take(), self.replay.stats(), self.driver.stats()))
        if ranks is None:  # the lead logs (and reports: the clocks stay alike on every rank)
            self.logged_step = self.step
            return
        for scalars, _, _ in ranks:
            self.pending.extend(scalars)
        metrics: dict[str, Any] = self.pending.means()
        if report:
            metrics.update({f"report/{k}": v for k, v in self.agent.report(batch).items()})
            if self.eval_replay is not None and self.eval_replay.episodes:
                eval_batch = self.eval_replay.sample(self.settings.batch_size)
                metrics.update({f"eval/{k}": v for k, v in self.agent.report(eval_batch).items()})
        fps = self._rate(self.step)
        if fps is not None:
            metrics["fps"] = fps
        metrics.update({f"replay/{k}": v for k, v in distributed.summed(r[1] for r in ranks).items()})
        metrics.update(distributed.summed(r[2] for r in ranks))
        metrics.update({"train/updates": self.learner.updates,
                        "train/nonfinite_updates": self.learner.nonfinite_updates})
        self.logger.log(self.step, metrics)
        self.logged_step = self.step

    # --- checkpoints ----------------------------------------------------------
    def state_dict(self) -> dict[str, Any] | None:
        """The checkpoint's contents (on several ranks: a collective, None on all ranks but the lead)."""
        return checkpoint_state(self.state)

    def save(self) -> pathlib.Path:
        """Writes a checkpoint (the lead, with every rank's own parts); returns its path on every rank."""
        state = self.state_dict()
        return distributed.from_lead(lambda: self.checkpoints.save(self.step, state))

    def _save_and_flush(self) -> pathlib.Path:
        path = self.save()
        self.logger.flush()
        return path

    def restore(self) -> bool:
        """Loads the newest usable checkpoint, if any; writes nothing but the renaming aside of an
        unusable newer one (checkpoint.CheckpointDir.load_latest).

        The optimisers' counts of consecutive skipped updates start from zero: the run stops after
        `max_nonfinite` skips in a row in this process, not after a count an old checkpoint holds.
        """
        found = restore(self.state, self.checkpoints, self.device)
        nets = getattr(self.agent, "nets", None)
        if isinstance(nets, torch.nn.Module):  # the same weights on every rank, restored or fresh
            distributed.share_module(nets)
        self.learner.forget_skips()
        self.restored = found or False
        return found is not None
