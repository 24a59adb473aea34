"""The training loop: Algorithm 1 of the paper, in three phases of acting (docs/algorithm.md §9).

The `Trainer` receives built objects (director/run/build.py makes them from a config) and runs

  eval prefill  random actions into the eval replay, whose data only feeds the `eval/` reports;
  prefill       random actions into the train replay, then `pretrain` updates;
  train         the agent acts; one update every `train_every` env steps (summed over envs),

each a driver loop with its own callbacks per env transition (count, replay, episode statistics,
"update if due") and per vector step (video, log line, checkpoint when due). Everything needed to
continue is in the checkpoint (`self.state`); the replays reload their episodes from disk.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Callable
from typing import Any

import torch

from director import checkpoint as ckpt
from director.agent import Agent
from director.logger import Logger, to_scalar
from director.replay import Replay
from director.run.control import Clocks, Rate, Settings, StopSignals, Timer
from director.run.driver import Driver, EnvFailed
from director.run.episodes import EpisodeLengths, EpisodeStats, VideoRecorder
from director.run.learner import Learner, TrainingDiverged
from director.run.progress import ProgressBar
from director.run.state import Attribute, CudaRNG, PendingMetrics, RunState, Saved, TorchRNG, keep, restore, resume_logs


@dataclasses.dataclass
class Phase:
    name: str
    agent: Agent
    on_transition: list[Callable[[dict, int], None]]  # per env transition
    after_step: list[Callable[[], None]]              # per vector step
    done: Callable[[], bool]
    training: bool = False  # reports are logged and a stop saves a checkpoint only while training


class Trainer:
    def __init__(self, agent: Agent, random_agent: Agent, replay: Replay, driver: Driver, logger: Logger,
                 checkpoints: ckpt.CheckpointDir, settings: Settings, episodes: EpisodeStats,
                 eval_replay: Replay | None = None, device: str | torch.device = "cpu", config: dict | None = None,
                 task: str = "the task"):
        self.agent, self.random_agent, self.replay, self.eval_replay = agent, random_agent, replay, eval_replay
        self.driver, self.logger, self.checkpoints, self.settings = driver, logger, checkpoints, settings
        self.episodes, self.device = episodes, device
        s = settings
        self.learner = Learner(agent, replay, s.batch_size, s.max_nonfinite)
        self.step, self.logged_step = 0, -1  # env steps (summed over envs), the step of the last log line
        self.clocks = Clocks(train=s.train_every, log=s.log_every, save=s.save_every, video=s.video_every,
                             report=s.report_every or s.log_every)
        self.log_timer, self.save_timer = Timer(s.log_seconds), Timer(s.save_seconds)  # besides the step clocks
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
        self.state.add(step=Attribute(self, "step"), updates=Attribute(self.learner, "updates"), every=self.clocks,
                       agent=agent, random_agent=random_agent, replay=replay, torch_rng=TorchRNG())
        self.state.add(logged_step=Attribute(self, "logged_step"),  # older checkpoints: logged at their step
                       missing=lambda: setattr(self, "logged_step", self.step))
        self.state.add(nonfinite_updates=Attribute(self.learner, "nonfinite_updates"), driver=driver, episodes=episodes,
                       pending=self.pending, cuda_rng=CudaRNG(), config=Saved(config), missing=keep)
        if eval_replay is not None:
            self.state.add(eval_replay=eval_replay, missing=keep)

    # --- the phases ---------------------------------------------------------
    def run(self) -> None:
        """Prefills, trains to `settings.steps` and saves; on SIGINT/SIGTERM saves and raises Interrupted.

        Restores the newest usable checkpoint first, unless `restore()` was called already.
        An env that fails for good (EnvFailed) stops the run with a checkpoint once training began.
        """
        with StopSignals() as self._stop:
            resumed = self.restore() if self.restored is None else bool(self.restored)
            resume_logs(self.logger, self.step, self.restored or None)
            print(f"[train] replay holds {self.replay.episodes} episodes, {self.replay.steps:,} steps")
            with ProgressBar(self.settings.steps, self.step, self.settings.progress) as self.progress:
                self._eval_prefill()
                self._rate.restart(self.step)  # env steps per second of the counted steps from here on
                if not resumed or self.replay.episodes == 0:
                    self._prefill()
                self._train()
            if self.step > self.logged_step:  # a resumed run that was already done logs nothing twice
                self._log(report=True)
            self.save()
            self.logger.flush()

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
                        [self._lengths.check], done))
        self.driver.reset()  # the train replay starts from fresh episodes

    def _prefill(self) -> None:
        """Random actions into the train replay up to `train_fill` steps and an episode; then `pretrain` updates."""
        s = self.settings
        if self.step < s.train_fill or not self.replay.episodes:
            print(f"[train] prefilling the replay with the random agent ({s.train_fill:,} steps)")
            self._run(Phase("prefill", self.random_agent, self._record + [self._lengths.add],
                            self._periodic + [self._lengths.check],
                            lambda: self.step >= s.steps or (self.step >= s.train_fill and self.replay.episodes > 0)))
        for _ in range(s.pretrain if self.replay.episodes else 0):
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

        while not phase.done():
            self._stop.raise_if_asked(self.step, self._save_and_flush if phase.training else None)
            try:
                self.driver.step(act)
            except EnvFailed as error:
                raise self._env_failed(error, phase) from error
            for hook in phase.after_step:
                hook()

    def _env_failed(self, error: EnvFailed, phase: Phase) -> EnvFailed:
        """The error to stop with after an env failed for good: with a checkpoint once training began."""
        if phase.training:
            return EnvFailed(f"{error}; stopped at step {self.step:,} with a checkpoint in {self._save_and_flush()}; "
                             f"the same command continues")
        return EnvFailed(f"{error}; stopped at step {self.step:,} while prefilling, before the first checkpoint")

    # --- per env transition -------------------------------------------------
    def _count(self, transition: dict, worker: int) -> None:
        self.step += 1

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
        if self.clocks["video"](self.step):
            self.videos.wanted = True

    def _log_if_due(self) -> None:
        if self.clocks["log"](self.step) or self.log_timer():
            self.log_timer.restart()
            self._log()

    def _save_if_due(self) -> None:
        if self.clocks["save"](self.step) or self.save_timer():
            self.save_timer.restart()
            self.save()

    def _show_progress(self) -> None:
        self.progress.update(self.step)

    def _log(self, report: bool = False) -> None:
        """Logs the metrics since the last call; agent reports when due (or `report`)."""
        metrics: dict[str, Any] = self.pending.means()
        batch = self.learner.last_batch
        if self.phase.training and batch is not None and (self.clocks["report"](self.step) or report):
            metrics.update({f"report/{k}": v for k, v in self.agent.report(batch).items()})
            if self.eval_replay is not None and self.eval_replay.episodes:
                eval_batch = self.eval_replay.sample(self.settings.batch_size)
                metrics.update({f"eval/{k}": v for k, v in self.agent.report(eval_batch).items()})
        fps = self._rate(self.step)
        if fps is not None:
            metrics["fps"] = fps
        metrics.update({f"replay/{k}": v for k, v in self.replay.stats().items()})
        metrics.update(self.driver.stats())
        metrics.update({"train/updates": self.learner.updates,
                        "train/nonfinite_updates": self.learner.nonfinite_updates})
        self.logger.log(self.step, metrics)
        self.logged_step = self.step

    # --- checkpoints ----------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return self.state.state_dict()

    def save(self) -> pathlib.Path:
        return self.checkpoints.save(self.step, self.state_dict())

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
        self.learner.forget_skips()
        self.restored = found or False
        return found is not None
