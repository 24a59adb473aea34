"""The training loop of spec §6 and the function that builds its parts from a config.

`Trainer` receives built objects (agent, replay, driver, logger, checkpoints)
and a few numbers; `train(config)` builds them. Order: prefill the eval and
train replays with the random agent, `pretrain` updates, then act with the
agent, one update every `train_every` env steps (summed over envs), logging
every `log_every` and a checkpoint every `eval_every` env steps. Everything
needed to continue is in the checkpoint; the replay reloads from disk.

Checkpoint (`Trainer.state_dict`, spec §6 "a PyTorch port should save
everything"): step and update counters, the `Every` clocks, the agent
(`agent.state_dict()`: networks, optimiser moments and counters, normaliser
statistics, AutoAdapt scales, slow-critic counters), the random agent's and
both replays' numpy generators, torch's (and CUDA's) RNG state, the driver's
counters and per-env policy state, the episode statistics, the metrics
gathered since the last log line, and the config. Resuming drops the
metrics.jsonl records after the checkpoint's step, so the file has every step
once; the envs start new episodes (their internal state is not saved, and
unfinished episodes never enter the replay).
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import re
import signal
import threading
import time
from collections import defaultdict
from typing import Any

import numpy as np
import torch

from director import checkpoint as ckpt
from director.agent import RandomAgent, make_agent
from director.envs import make_env
from director.hardware import keep_freed_memory
from director.logger import Logger, to_scalar
from director.replay import Replay
from director.run.driver import Driver


class TrainingDiverged(RuntimeError):
    """Too many consecutive non-finite losses."""


class RunFailed(SystemExit):
    """A run stopped for a reason the user has to act on (diverged, disk full, bad checkpoint).

    A SystemExit whose code is the message: `director train` prints it to stderr and
    exits with status 1, without a traceback. The original error is its `__cause__`.
    """


class Interrupted(KeyboardInterrupt):
    """Training stopped on SIGINT or SIGTERM after a whole step (with a checkpoint once training began)."""


class StopSignals:
    """Within `with`, the first SIGINT/SIGTERM only sets `signal`; the loop stops at the next whole step.

    A second SIGINT interrupts at once. Handlers are installed only in the main thread.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous = {}

    def _handle(self, number: int, frame) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = number
        print(f"\n[train] {signal.Signals(number).name}: stopping after this step (Ctrl-C again: at once)",
              flush=True)


@dataclasses.dataclass
class Settings:
    steps: int
    train_every: int = 16
    train_steps: int = 1
    train_fill: int = 10000
    eval_fill: int = 0
    pretrain: int = 1
    log_every: int = 10000
    eval_every: int = 30000
    report_every: int = 0  # 0: with every log (the reference)
    batch_size: int = 16
    max_nonfinite: int = 10
    log_keys_video: tuple[str, ...] = ("image",)
    log_keys_sum: str = "^$"
    log_keys_mean: str = "^$"
    log_keys_max: str = "^$"

    @classmethod
    def from_config(cls, config) -> Settings:
        t = config.train
        return cls(steps=t.steps, train_every=t.train_every, train_steps=t.train_steps,
                   train_fill=t.train_fill, eval_fill=t.eval_fill, pretrain=t.pretrain,
                   log_every=t.log_every, eval_every=t.eval_every, report_every=t.report_every,
                   batch_size=config.batch_size,
                   max_nonfinite=t.max_nonfinite, log_keys_video=tuple(t.log_keys_video),
                   log_keys_sum=t.log_keys_sum, log_keys_mean=t.log_keys_mean,
                   log_keys_max=t.log_keys_max)


class Every:
    """Fires at the first call, then whenever step >= last + every (spec §6)."""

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


class EpisodeStats:
    """Per-env episode accumulators -> `episode/*` and `logs/*` metrics (spec §6)."""

    def __init__(self, sum_keys: str, mean_keys: str, max_keys: str):
        self.patterns = {"sum": re.compile(sum_keys), "mean": re.compile(mean_keys),
                         "max": re.compile(max_keys)}
        self.current: dict[int, dict[str, list]] = {}
        self.achievements: dict[str, int] = defaultdict(int)  # episodes with each achievement
        self.episodes_with_achievements = 0

    def add(self, transition: dict, worker: int) -> dict[str, float] | None:
        if transition["is_first"] or worker not in self.current:
            self.current[worker] = defaultdict(list)
        episode = self.current[worker]
        episode["reward"].append(float(transition["reward"]))
        for key, value in transition.items():
            if key.startswith("log_"):
                episode[key].append(float(value))
        if not transition["is_last"]:
            return None
        return self._finish(self.current.pop(worker))

    def _finish(self, episode: dict[str, list]) -> dict[str, float]:
        rewards = np.asarray(episode["reward"])
        metrics = {"episode/length": float(len(rewards) - 1),
                   "episode/score": float(rewards.sum()),
                   "episode/reward_rate": float((rewards >= rewards.min() + 0.1).mean())}
        achieved = []
        for key, values in episode.items():
            if not key.startswith("log_"):
                continue
            values = np.asarray(values)
            name = key[len("log_"):]
            for kind, pattern in self.patterns.items():
                if pattern.search(key) and values.any():
                    metrics[f"logs/{kind}_{name}"] = float(getattr(values, kind)())
            if name.startswith("achievement_"):
                achieved.append((name, bool(values.max() > 0)))
        if achieved:
            # Crafter score: geometric mean of success rates over logged episodes.
            from director.envs.crafter import crafter_score
            self.episodes_with_achievements += 1
            for name, success in achieved:
                self.achievements[name] += int(success)
            rates = {k: v / self.episodes_with_achievements for k, v in self.achievements.items()}
            metrics["episode/crafter_score"] = crafter_score(rates)
        return metrics


def frame_with_goal(frame: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Env frame [H, W, C] uint8 and decoded goal [H, W, C'] in [0, 1] side by side -> [H, 2W, C] uint8."""
    goal = (np.clip(goal, 0, 1) * 255).astype(np.uint8)
    if goal.shape[-1] != frame.shape[-1]:
        goal = np.broadcast_to(goal[..., :1], frame.shape)
    return np.concatenate([frame, goal], axis=1)


class VideoRecorder:
    """Keeps env 0's frames (and decoded goals) of one episode when a video is due."""

    def __init__(self, keys: tuple[str, ...]):
        self.keys = keys
        self.wanted = False
        self.frames: dict[str, list[np.ndarray]] | None = None

    def record(self, obs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]) -> dict | None:
        """Called with what the policy saw and produced; returns videos at an episode end."""
        if obs["is_first"][0]:
            self.frames = defaultdict(list) if self.wanted else None
            self.wanted = False
        if self.frames is None:
            return None
        for key in self.keys:
            if key in obs:
                self.frames[f"episode/policy_{key}"].append(obs[key][0])
                goal = outputs.get("log_goal")
                if goal is not None and key == "image":
                    self.frames["episode/policy_image_with_goal"].append(
                        frame_with_goal(obs[key][0], goal[0]))
        if obs["is_last"][0]:
            videos = {k: np.stack(v) for k, v in self.frames.items()}
            self.frames = None
            return videos
        return None


class Trainer:
    def __init__(self, agent, replay: Replay, driver: Driver, logger: Logger,
                 checkpoints: ckpt.CheckpointDir, settings: Settings, random_agent: RandomAgent,
                 eval_replay: Replay | None = None, extra_state: dict | None = None):
        self.agent = agent
        self.replay = replay
        self.eval_replay = eval_replay
        self.driver = driver
        self.logger = logger
        self.checkpoints = checkpoints
        self.settings = settings
        self.random_agent = random_agent
        self.extra_state = extra_state or {}
        self.step = 0
        self.updates = 0
        self.nonfinite_updates = 0  # updates in which some optimiser skipped a non-finite loss
        self.logged_step = -1       # step of the last metrics record
        self.should_train = Every(settings.train_every)
        self.should_log = Every(settings.log_every)
        self.should_save = Every(settings.eval_every)
        self.should_video = Every(settings.eval_every)
        self.should_report = Every(settings.report_every or settings.log_every)
        self.episodes = EpisodeStats(settings.log_keys_sum, settings.log_keys_mean, settings.log_keys_max)
        self.videos = VideoRecorder(settings.log_keys_video)
        self.pending: dict[str, list] = defaultdict(list)  # metrics since the last log
        self.last_batch = None
        self._mode = "prefill"
        self._timer = (time.time(), 0)
        self._stop = StopSignals()  # installed while `run` runs
        driver.on_step(self._on_step)

    # --- checkpoints ------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "step": self.step, "updates": self.updates, "nonfinite_updates": self.nonfinite_updates,
            "logged_step": self.logged_step,
            "every": {name: getattr(self, name).last for name in
                      ("should_train", "should_log", "should_save", "should_video", "should_report")},
            "agent": self.agent.state_dict(),
            "random_agent": self.random_agent.state_dict(),
            "replay": self.replay.state_dict(),
            "eval_replay": self.eval_replay.state_dict() if self.eval_replay is not None else None,
            "driver": self.driver.state_dict(),
            "episodes": {"achievements": dict(self.episodes.achievements),
                         "episodes_with_achievements": self.episodes.episodes_with_achievements},
            "pending": {key: [s for s in map(to_scalar, values) if s is not None]
                        for key, values in self.pending.items()},
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            **self.extra_state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.step, self.updates = int(state["step"]), int(state["updates"])
        for name, last in state["every"].items():
            getattr(self, name).last = last
        ckpt.load_into(self.agent, state["agent"], "agent")
        self.random_agent.load_state_dict(state["random_agent"])
        self.replay.load_state_dict(state["replay"])
        torch.set_rng_state(state["torch_rng"].cpu())
        # Entries added after the first release; a checkpoint without them resumes with defaults.
        self.nonfinite_updates = int(state.get("nonfinite_updates", 0))
        self.logged_step = int(state.get("logged_step", self.step))
        if self.eval_replay is not None and state.get("eval_replay") is not None:
            self.eval_replay.load_state_dict(state["eval_replay"])
        if "driver" in state:
            self.driver.load_state_dict(state["driver"])
        episodes = state.get("episodes", {})
        self.episodes.achievements.update(episodes.get("achievements", {}))
        self.episodes.episodes_with_achievements = int(episodes.get("episodes_with_achievements", 0))
        self.pending = defaultdict(list, {k: list(v) for k, v in state.get("pending", {}).items()})
        cuda_rng = state.get("cuda_rng")
        if cuda_rng is not None and torch.cuda.is_available() and len(cuda_rng) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([s.cpu() for s in cuda_rng])

    def save(self) -> pathlib.Path:
        return self.checkpoints.save(self.step, self.state_dict())

    def restore(self) -> bool:
        """Loads the newest readable checkpoint, if any, and drops the metric records after its step.

        Without a checkpoint every record is dropped: they belong to a run that died before
        its first checkpoint and whose steps are about to be taken again.
        """
        found = self.checkpoints.load_latest(map_location=getattr(self.agent, "device", "cpu"))
        if found is not None:
            path, state = found
            self.load_state_dict(state)
        dropped = self.logger.resume(self.step)
        if found is not None:
            print(f"[train] resumed from {path.name} at step {self.step:,}"
                  + (f" ({dropped} metric records after it dropped)" if dropped else ""))
        elif dropped:
            print(f"[train] no checkpoint; dropped {dropped} metric records of an earlier attempt")
        return found is not None

    # --- the loop ---------------------------------------------------------
    def run(self) -> None:
        """Prefills, trains to `settings.steps` and saves; on SIGINT/SIGTERM saves and raises Interrupted."""
        with StopSignals() as self._stop:
            self._run()

    def _stop_if_asked(self) -> None:
        """After a signal: saves (once training began), prints what happened and raises Interrupted."""
        if self._stop.signal is None:
            return
        name = signal.Signals(self._stop.signal).name
        if self._mode == "train":
            path = self.save()
            self.logger.flush()
            message = f"stopped by {name} at step {self.step:,}; saved {path}; the same command continues"
        else:  # a checkpoint now would make the resumed run skip the rest of the prefill
            message = (f"stopped by {name} at step {self.step:,} while prefilling, before the first "
                       f"checkpoint; the same command starts again")
        print(f"[train] {message}", flush=True)
        raise Interrupted(message)

    def _run(self) -> None:
        resumed = self.restore()
        print(f"[train] replay holds {self.replay.episodes} episodes, {self.replay.steps:,} steps")
        self._prefill_eval()
        if not resumed or self.replay.episodes == 0:
            self._prefill()
            for _ in range(self.settings.pretrain if self.replay.episodes else 0):
                self._train_once()
            self.driver.state = None  # envs continue their episodes under the agent
        self._mode = "train"
        policy = self._policy("train")
        while self.step < self.settings.steps:
            self._stop_if_asked()
            self.driver.step(policy)
            self._after_vector_step()
        if self.step > self.logged_step:  # a resumed run that was already done logs nothing twice
            self._log(report=True)
        self.save()
        self.logger.flush()

    def _policy(self, mode: str):
        agent = self.agent if mode == "train" else self.random_agent

        def act(obs, state):
            outputs, state = agent.policy(obs, state, "train")
            videos = self.videos.record(obs, outputs)
            if videos:
                for name, frames in videos.items():
                    self.logger.video(self.step, name, frames)
            return outputs["action"], state
        return act

    def _prefill(self) -> None:
        fill = self.settings.train_fill
        if self.step >= fill and self.replay.episodes:
            return
        print(f"[train] prefilling the replay with the random agent ({fill:,} steps)")
        self._mode = "prefill"
        policy = self._policy("prefill")
        while (self.step < fill or not self.replay.episodes) and self.step < self.settings.steps:
            self._stop_if_asked()
            self.driver.step(policy)
            self._after_vector_step()

    def _prefill_eval(self) -> None:
        if self.eval_replay is None or self.settings.eval_fill <= 0:
            return
        if self.eval_replay.steps >= self.settings.eval_fill and self.eval_replay.episodes:
            return
        print(f"[train] prefilling the eval replay ({self.settings.eval_fill:,} steps)")
        self._mode = "eval_prefill"
        policy = self._policy("prefill")
        self.driver.reset()
        steps = 0
        while steps < self.settings.eval_fill or not self.eval_replay.episodes:
            self._stop_if_asked()
            self.driver.step(policy)
            steps += len(self.driver)
            if steps > 100 * max(self.settings.eval_fill, 1000):
                raise RuntimeError("eval prefill produced no episode long enough for the replay chunk")
        self.driver.reset()  # the train replay starts from fresh episodes

    def _on_step(self, transition: dict, worker: int) -> None:
        if self._mode == "eval_prefill":
            self.eval_replay.add(transition, worker)
            return
        self.step += 1
        self.replay.add(transition, worker)
        episode = self.episodes.add(transition, worker)
        if episode:
            for key, value in episode.items():
                self.pending[key].append(value)
        if self._mode == "train" and self.should_train(self.step):
            for _ in range(self.settings.train_steps):
                self._train_once()

    def _train_once(self) -> None:
        if isinstance(self.agent, RandomAgent):  # nothing to learn: no batches, no update count
            return
        batch = self.replay.sample(self.settings.batch_size)
        before = optimizer_counters(self.agent)
        metrics = self.agent.train(batch)
        self.updates += 1
        after = optimizer_counters(self.agent)
        # An optimiser that skipped its step in this update has a changed counter pair with skipped > 0.
        if any(count != before.get(name) and count[1] > 0 for name, count in after.items()):
            self.nonfinite_updates += 1
        self.last_batch = batch
        for key, value in metrics.items():
            self.pending[f"train/{key}"].append(value)
        check = getattr(self.agent, "diverged", None)
        name = check(self.settings.max_nonfinite) if check else None
        if name:
            path = self.save()
            raise TrainingDiverged(
                f"the {name} loss was non-finite for {self.settings.max_nonfinite} consecutive updates; "
                f"stopped at step {self.step:,} with a checkpoint in {path}")

    def _after_vector_step(self) -> None:
        if self.should_video(self.step):
            self.videos.wanted = True
        if self.should_log(self.step):
            self._log()
        if self._mode == "train" and self.should_save(self.step):
            self.save()

    def _log(self, report: bool = False) -> None:
        """Logs the metrics since the last call; agent reports when due (or `report`)."""
        metrics: dict[str, Any] = {}
        for key, values in self.pending.items():
            scalars = [to_scalar(v) for v in values]
            scalars = [s for s in scalars if s is not None]
            if scalars:
                metrics[key] = float(np.nanmean(scalars)) if not all(np.isnan(scalars)) else float("nan")
        self.pending.clear()
        if self._mode == "train" and self.last_batch is not None and (self.should_report(self.step) or report):
            for key, value in self.agent.report(self.last_batch).items():
                metrics[f"report/{key}"] = value
            if self.eval_replay is not None and self.eval_replay.episodes:
                eval_batch = self.eval_replay.sample(self.settings.batch_size)
                for key, value in self.agent.report(eval_batch).items():
                    metrics[f"eval/{key}"] = value
        now = time.time()
        if self.step > self._timer[1] and now - self._timer[0] >= 1.0:  # a shorter span gives no useful rate
            metrics["fps"] = (self.step - self._timer[1]) / (now - self._timer[0])
        self._timer = (now, self.step)
        metrics.update({f"replay/{k}": v for k, v in self.replay.stats().items()})
        metrics.update(self.driver.stats())
        metrics["train/updates"] = self.updates
        metrics["train/nonfinite_updates"] = self.nonfinite_updates
        self.logger.log(self.step, metrics)
        self.logged_step = self.step


def optimizer_counters(agent) -> dict[str, tuple[int, int]]:
    """{module path: (applied steps, consecutive skipped steps)} of the agent's optimisers ({} if none)."""
    optimizers = getattr(agent, "optimizers", None)
    if optimizers is None:
        return {}
    return {name: (opt.steps, opt.skipped) for name, opt in optimizers().items()}


# ---------------------------------------------------------------------------
# Building the parts from a config.

def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; a CUDA request without CUDA fails."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device '{name}' requested but CUDA is not available")
    return torch.device(name)


def setup_torch(config) -> torch.device:
    """Seeds torch, sets its threads and the allocator (hardware.keep_freed_memory), resolves `config.device`."""
    torch.manual_seed(config.seed)
    keep_freed_memory()
    threads = config.threads or (1 if config.env.parallel == "process" else 0)
    if threads:
        torch.set_num_threads(threads)
    return resolve_device(config.device)


def env_options(config) -> dict[str, Any]:
    skip = {"amount", "parallel", "restart", "timeout"}
    return {k: v for k, v in config.env.to_dict().items() if k not in skip}


def make_driver(config, amount: int | None = None) -> Driver:
    options = env_options(config)
    make = functools.partial(make_env, config.task, **options)
    amount = amount or config.env.amount
    parallel = config.env.parallel == "process"
    return Driver([make] * amount, parallel=parallel, restart=config.env.restart,
                  timeout=config.env.timeout, seed=config.seed)


def train(config, logdir: pathlib.Path) -> None:
    """Trains (or resumes) the run in `logdir`.

    Raises RunFailed (message, exit status 1, no traceback) when training diverged,
    the logdir cannot be written (full disk, permissions) or a checkpoint does not fit.
    """
    try:
        _train(config, pathlib.Path(logdir))
    except (TrainingDiverged, ckpt.StorageError, ckpt.CheckpointError) as error:
        raise RunFailed(f"error: {error}") from error


def _train(config, logdir: pathlib.Path) -> None:
    setup_torch(config)
    settings = Settings.from_config(config)
    logger = Logger(logdir, total_steps=settings.steps)
    try:
        removed = ckpt.remove_partial_writes(logdir)
        if removed:
            print(f"[train] removed {len(removed)} partial file(s) that an interrupted write left behind")
        driver = make_driver(config)
        try:
            trainer = build_trainer(config, logdir, settings, logger, driver)
            trainer.run()
        finally:
            driver.close()
    finally:
        logger.close()


def build_trainer(config, logdir: pathlib.Path, settings: Settings, logger: Logger,
                  driver: Driver) -> Trainer:
    """The replays (reloaded from `logdir`), agents and checkpoint folder around a built driver."""
    replay = Replay(logdir / "replay", config.replay.size, config.replay.chunk, seed=config.seed,
                    prio_starts=config.replay.prio_starts, prio_ends=config.replay.prio_ends)
    replay.load()
    eval_replay = None
    if settings.eval_fill > 0:
        eval_replay = Replay(logdir / "eval_replay", max(settings.eval_fill * 10, 100000),
                             config.replay.chunk, seed=config.seed + 1)
        eval_replay.load()
    agent = make_agent(config, driver.obs_space, driver.act_space)
    random_agent = RandomAgent(driver.act_space, config.seed)
    checkpoints = ckpt.CheckpointDir(logdir / "checkpoints", config.train.keep_checkpoints)
    return Trainer(agent, replay, driver, logger, checkpoints, settings, random_agent,
                   eval_replay, extra_state={"config": config.to_dict()})
