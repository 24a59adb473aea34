"""The training loop: Algorithm 1 of the paper, in three phases of acting (docs/algorithm.md §9).

The `Trainer` receives built objects (director/run/build.py makes them from a config) and runs

  eval prefill  random actions into the eval replay, whose data only feeds the `eval/` reports;
  prefill       random actions into the train replay, then `pretrain` updates;
  train         the agent acts; one update every `train_every` env steps (summed over envs),

each a driver loop with its own callbacks per env transition (count, replay, episode statistics,
"update if due") and per vector step (video, log line, checkpoint when due). Elsewhere: what the
checkpoint holds (director/run/checkpointing.py; the replays reload their episodes from disk), a log
line's metrics (director/run/metrics.py), the decisions to stop, and to log or save on a wall-clock
timer (director/run/lockstep.py).

On several ranks (docs/distributed.md) every rank runs this loop on its own envs and replay shard, in
step: `step` counts the env steps of all ranks, so the clocks fire at the same steps everywhere, and the
decisions that lead to collectives (prefill done, stop, env failure, timers) are taken by all ranks
together; the lead alone prefills the eval replay and writes metrics, videos and checkpoints.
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
from director.run.checkpointing import RunCheckpoints
from director.run.control import Clocks, Rate, Settings
from director.run.driver import Driver
from director.run.episodes import EpisodeLengths, EpisodeStats, VideoRecorder, give_up_without_episodes
from director.run.learner import Learner
from director.run.lockstep import Lockstep
from director.run.metrics import agent_reports, gather_metrics
from director.run.progress import ProgressBar
from director.run.state import PendingMetrics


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
        self.driver, self.logger, self.settings, self.episodes, self.task = driver, logger, settings, episodes, task
        self.world = distributed.world()
        s = settings
        self.learner = Learner(agent, replay, s.batch_size, s.max_nonfinite)
        self.step, self.logged_step = 0, -1  # env steps (summed over envs and ranks), the step of the last log line
        self.clocks = Clocks(train=s.train_every, log=s.log_every, save=s.save_every, video=s.video_every,
                             report=s.report_every or s.log_every)
        self.lockstep = Lockstep(s.log_seconds, s.save_seconds)  # stops, and wall-clock timers besides the clocks
        self.progress = ProgressBar(s.steps, enabled=False)
        self.videos = VideoRecorder(s.log_keys_video)
        self.pending = PendingMetrics()
        self.phase: Phase | None = None
        self._rate = Rate()
        self._record = [self._count, replay.add, self._add_episode]  # per transition while the replay fills
        self._lengths = EpisodeLengths(replay.chunk, task)  # the prefills stop early when episodes are too short
        self._periodic = [self._video_if_due, self._log_if_due, lambda: self.progress.update(self.step)]
        driver.on_step(lambda transition, worker: [f(transition, worker) for f in self.phase.on_transition])
        self.checkpoint = RunCheckpoints(self, checkpoints, config, device)

    # --- the phases ---------------------------------------------------------
    def run(self) -> None:
        """Prefills, trains to `settings.steps` and saves; on SIGINT/SIGTERM saves and raises Interrupted. Both
        saves first end the envs' unfinished episodes in the replay, as `--steps` more would start new ones.

        Restores the newest usable checkpoint first, unless `restore()` was called already.
        An env that fails for good (EnvFailed) stops the run with a checkpoint once training began.
        On several ranks, a rank that stops answering stops the others with PeerLost.
        """
        with self.lockstep.watch(lambda: f"stopped at step {self.step:,}; {self.checkpoint.continue_from()}"):
            resumed = self.checkpoint.resume()
            show = self.settings.progress and self.world.lead
            with ProgressBar(self.settings.steps, self.step, show) as self.progress:
                self._eval_prefill()
                self._rate.restart(self.step)  # env steps per second of the counted steps from here on
                if not (resumed and self._prefilled()):
                    self._prefill()
                self._train()
            if self.step > self.logged_step:  # a resumed run that was already done logs nothing twice
                self._log(report=True)
            self.checkpoint.save_and_flush()

    def _prefilled(self) -> bool:
        """Whether the train replay holds `train_fill` steps and every rank's replay an episode."""
        return self.step >= self.settings.train_fill and self._replays_ready()

    def _replays_ready(self) -> bool:
        """Whether every rank's replay holds an episode to sample from."""
        return distributed.all_true(self.replay.episodes > 0)

    def _eval_prefill(self) -> None:
        """Random actions into the eval replay until this phase took `eval_fill` steps and an episode ended."""
        fill, replay = self.settings.eval_fill, self.eval_replay
        if replay is None or fill <= 0 or (replay.steps >= fill and replay.episodes):
            return
        print(f"[train] prefilling the eval replay ({fill:,} steps)")
        steps = []  # one entry per transition; these steps do not count as training steps

        def done() -> bool:
            if replay.episodes > 0:
                return len(steps) >= fill
            give_up_without_episodes("eval prefill", len(steps), fill, replay.chunk, self.task)
            return False

        self.driver.reset()
        self._fresh_streams(0, replay)
        self._run(Phase("eval prefill", self.random_agent,
                        [replay.add, self._lengths.add, lambda t, worker: steps.append(worker)],
                        [self._lengths.check], done, together=False))  # the lead's alone: no other rank has one
        self.driver.reset()  # the train replay starts from fresh episodes

    def _prefill(self) -> None:
        """Random actions into the train replay up to `train_fill` steps and an episode; then `pretrain` updates."""
        s = self.settings
        if not self._prefilled():
            print(f"[train] prefilling the replay with the random agent ({s.train_fill:,} steps)")
            self._fresh_streams(1, self.replay)
            start = self.step

            def done() -> bool:
                if self._prefilled():
                    return True
                if self.step >= s.train_fill:  # so every rank's replay was asked, and all give up together
                    give_up_without_episodes("prefill", self.step - start, s.train_fill, self.replay.chunk, self.task)
                return self.step >= s.steps

            self._run(Phase("prefill", self.random_agent, self._record + [self._lengths.add],
                            self._periodic + [self._lengths.check], done))
        if self.step < s.train_fill:  # `--steps` ended the prefill; the same run with more steps goes on with it
            return
        for _ in range(s.pretrain if self._replays_ready() else 0):
            self._update()
        self.driver.state = None  # the envs continue their episodes under the agent

    def _fresh_streams(self, prefill: int, replay: Replay) -> None:
        # Each prefill takes its own streams of env seeds and random actions, apart from the other prefill's and
        # from those of the episodes its replay already holds: a run stopped while prefilling (no checkpoint)
        # starts with the same seeds again, and would otherwise write the same episodes once more.
        self.driver.reseed(prefill, replay.steps)
        self.random_agent.reseed(prefill, replay.steps)

    def _train(self) -> None:
        """The agent acts, with an update every `train_every` env steps and a checkpoint every `save_every`."""
        self._run(Phase("train", self.agent, self._record + [self._update_if_due],
                        self._periodic + [self._save_if_due], lambda: self.step >= self.settings.steps,
                        training=True))

    def _run(self, phase: Phase) -> None:
        self.phase = phase
        self.progress.phase(phase.name)
        act = self.videos.policy(phase.agent, lambda name, frames: self.logger.video(self.step, name, frames))
        self.lockstep.begin(phase.together, self.checkpoint.save_and_flush if phase.training else None)
        while not phase.done():
            transitions = self.lockstep.collect(self.step, lambda: self.driver.collect(act))  # may stop the run
            self.driver.emit(transitions)  # after the ranks agreed: the callbacks' updates are collectives
            for hook in phase.after_step:
                hook()

    # --- per env transition -------------------------------------------------
    def _count(self, transition: dict, worker: int) -> None:
        self.step += self.world.size  # every rank takes this step with its own envs

    def _add_episode(self, transition: dict, worker: int) -> None:
        metrics = self.episodes.add(transition, worker) or {}
        self.pending.add(metrics)
        self.progress.note(metrics)

    def _update_if_due(self, transition: dict, worker: int) -> None:
        # One transition here is one env step of every rank: the clock sees each of those steps, so that a run on
        # more ranks than `train_every` makes as many updates per env step as one process does.
        for step in range(self.step - self.world.size + 1, self.step + 1):
            if self.clocks["train"](step):
                for _ in range(self.settings.train_steps):
                    self._update()

    def _update(self) -> None:
        metrics = {f"train/{k}": v for k, v in self.learner.update().items()}
        self.pending.add(metrics)
        self.progress.note({"train/updates": self.learner.updates,
                            "train/model_loss_mean": to_scalar(metrics.get("train/model_loss_mean"))})
        self.learner.stop_if_diverged(self.step, self.save)

    # --- per vector step ------------------------------------------------------
    def _video_if_due(self) -> None:
        if self.clocks["video"](self.step) and self.world.lead:
            self.videos.wanted = True

    def _log_if_due(self) -> None:
        if self.lockstep.due("log", self.clocks["log"](self.step)):
            self._log()

    def _save_if_due(self) -> None:
        if self.lockstep.due("save", self.clocks["save"](self.step)):
            self.save()

    def _log(self, report: bool = False) -> None:
        """Logs the metrics since the last call (of every rank); agent reports when due (or `report`)."""
        batch, size = self.learner.last_batch, self.settings.batch_size
        report = self.phase.training and batch is not None and (self.clocks["report"](self.step) or report)
        metrics = gather_metrics(  # the lead logs (and reports: the clocks stay alike on every rank)
            self.pending, self.replay, self.driver, self.learner, fps=lambda: self._rate(self.step),
            reports=lambda: agent_reports(self.agent, batch, self.eval_replay, size) if report else {})
        if metrics is not None:
            self.logger.log(self.step, metrics)
        self.logged_step = self.step

    # --- checkpoints ----------------------------------------------------------
    def state_dict(self) -> dict[str, Any] | None:
        """The checkpoint's contents (on several ranks: a collective, None on all ranks but the lead)."""
        return self.checkpoint.state_dict()

    def save(self) -> pathlib.Path:
        """Writes a checkpoint (the lead, with every rank's own parts); returns its path on every rank."""
        return self.checkpoint.save()

    def restore(self) -> bool:
        """Loads the newest usable checkpoint, if any (RunCheckpoints.restore); whether there was one."""
        return self.checkpoint.restore() is not None
