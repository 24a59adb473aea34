"""What the training loop records about the episodes the envs play: statistics and videos.

`EpisodeStats` turns each finished episode into `episode/*` and `logs/*` metrics, plus whatever
the task's episode metrics add (Crafter: its score over all episodes so far, see
`director.envs.episode_metrics`). `VideoRecorder` keeps env 0's frames of one episode when a video
is due, with the images the policy shows (`log_<name>` outputs, e.g. Director's decoded goal)
next to them. `EpisodeLengths` stops a run early whose episodes are too short for the replay.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from director.agent import Agent
from director.config import ConfigError


class EpisodeStats:
    """Per-env episode accumulators -> metrics of each finished episode.

    `episode/length` (steps − 1), `episode/score` (summed reward), `episode/reward_rate` (the
    fraction of steps whose reward is at least min + 0.1), and `logs/<sum|mean|max>_<name>` for
    the `log_<name>` values whose key matches the sum/mean/max pattern: from the first episode in
    which the value is not zero on, for every episode after it too (so that its mean over episodes
    is a rate, e.g. how often a Crafter achievement is unlocked, not 1 from the unlocking ones alone).
    `task_metrics` are callables `(logs: {name: values [T]}) -> metrics` with a state of their own.
    """

    def __init__(self, sum_keys: str, mean_keys: str, max_keys: str, task_metrics: Iterable = ()):
        self.patterns = {kind: _log_pattern(kind, pattern)
                         for kind, pattern in (("sum", sum_keys), ("mean", mean_keys), ("max", max_keys))}
        self.task_metrics = list(task_metrics)
        self.current: dict[int, dict[str, list]] = {}
        self.nonzero: set[str] = set()  # the log names that were not zero in some episode

    def add(self, transition: dict, worker: int) -> dict[str, float] | None:
        """Adds env `worker`'s transition; returns the episode's metrics when it was the last one."""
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
        logs = {key[len("log_"):]: np.asarray(values) for key, values in episode.items() if key.startswith("log_")}
        for name, values in logs.items():
            kinds = [kind for kind, pattern in self.patterns.items() if pattern.search(f"log_{name}")]
            if kinds and values.any():
                self.nonzero.add(name)
            for kind in kinds if name in self.nonzero else ():
                metrics[f"logs/{kind}_{name}"] = float(getattr(values, kind)())
        for task_metric in self.task_metrics:
            metrics.update(task_metric(logs))
        return metrics

    def state_dict(self) -> dict[str, Any]:
        """The task metrics' state and the log names seen not zero (the unfinished episodes are not kept:
        their statistics are never logged)."""
        state = {key: value for metric in self.task_metrics for key, value in metric.state_dict().items()}
        return {**state, "nonzero_logs": sorted(self.nonzero)} if self.nonzero else state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.nonzero = set(state.get("nonzero_logs", ()))  # older checkpoints: none seen yet
        for metric in self.task_metrics:
            metric.load_state_dict(state)


def _log_pattern(kind: str, pattern: str) -> re.Pattern:
    """The regex of `train.log_keys_<kind>`; a malformed one is a ConfigError naming the key."""
    try:
        return re.compile(pattern)
    except re.error as error:
        raise ConfigError(f"config value train.log_keys_{kind}={pattern!r} is not a regular expression: "
                          f"{error}") from None


def side_by_side(frame: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Env frame [H, W, C] uint8 and a policy image [H, W, C'] in [0, 1] -> [H, 2W, C] uint8."""
    image = (np.clip(image, 0, 1) * 255).astype(np.uint8)
    if image.shape[-1] != frame.shape[-1]:
        image = np.broadcast_to(image[..., :1], frame.shape)
    return np.concatenate([frame, image], axis=1)


def policy_images(outputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """{name: images [N, H, W, C]} of the policy's `log_<name>` image outputs."""
    return {key[len("log_"):]: value for key, value in outputs.items()
            if key.startswith("log_") and np.ndim(value) == 4}


class VideoRecorder:
    """Keeps env 0's frames of one episode, once `wanted` is set, from its next episode start.

    Per step, `recording(obs)` says whether this step's frames are kept (the policy then
    adds its images), and `add(obs, outputs)` keeps them; at the episode's end `add` returns
    {`episode/policy_<key>`: frames, `episode/policy_<key>_with_<name>`: frames | image}.
    """

    def __init__(self, keys: tuple[str, ...]):
        self.keys = keys
        self.wanted = False
        self.frames: dict[str, list[np.ndarray]] | None = None

    def new_agent(self) -> None:
        """Another agent acts from now on (a new phase of the loop): the episode being recorded is dropped and
        the next one recorded instead, so that a video shows every frame of one agent's episode (the frames
        beside Director's goals start with the episode, not at the agent's first step within it)."""
        if self.frames is not None:
            self.frames, self.wanted = None, True

    def policy(self, agent: Agent, write: Callable[[str, np.ndarray], None]) -> Callable:
        """`agent`'s train policy as the driver calls it, `(obs, state) -> (action, state)`, recording the
        videos that are due and handing each finished one to `write(name, frames)`; a new agent (`new_agent`)."""
        self.new_agent()

        def act(obs: dict[str, np.ndarray], state: Any) -> tuple[np.ndarray, Any]:
            outputs, state = agent.policy(obs, state, "train", video=self.recording(obs))
            for name, frames in self.add(obs, outputs).items():
                write(name, frames)
            return outputs["action"], state

        return act

    def recording(self, obs: dict[str, np.ndarray]) -> bool:
        if obs["is_first"][0]:
            # A start while recording: env 0's episode was dropped unfinished (a failed env, a non-finite
            # observation), so the next one is recorded in its place.
            self.frames = defaultdict(list) if self.wanted or self.frames is not None else None
            self.wanted = False
        return self.frames is not None

    def add(self, obs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.frames is None:
            return {}
        images = policy_images(outputs)
        for key in self.keys:
            if key not in obs:
                continue
            self.frames[f"episode/policy_{key}"].append(obs[key][0])
            if np.ndim(obs[key][0]) == 3:  # an image: the policy's images go next to it
                for name, image in images.items():
                    self.frames[f"episode/policy_{key}_with_{name}"].append(side_by_side(obs[key][0], image[0]))
        if not obs["is_last"][0]:
            return {}
        videos = {k: np.stack(v) for k, v in self.frames.items()}
        self.frames = None
        return videos

    def state_dict(self) -> dict[str, bool]:
        """A video due, or recorded in part, when the run stops is due again after it resumes (whose envs
        start new episodes)."""
        return {"wanted": self.wanted or self.frames is not None}

    def load_state_dict(self, state: dict[str, bool]) -> None:
        self.wanted, self.frames = bool(state["wanted"]), None


class EndlessEpisodes(ConfigError):
    """A prefill played far more steps than it needs and its replay still holds no finished episode."""


PATIENCE_FLOOR = 1000  # a prefill waits for a finished episode for 100 x max(its fill, this) env steps


def give_up_without_episodes(phase: str, steps: int, fill: int, chunk: int, task: str) -> None:
    """Raises EndlessEpisodes once a prefill took 100 times its `fill` steps (at least 100 x PATIENCE_FLOOR)
    and its replay holds no episode: the replay keeps finished episodes only, so a task whose episodes never
    end (no time limit) would keep the prefill waiting for good."""
    if steps > 100 * max(fill, PATIENCE_FLOOR):
        raise EndlessEpisodes(
            f"the {phase} took {steps:,} env steps and its replay still holds no finished episode of at least "
            f"replay.chunk={chunk} steps of {task}; the replay keeps finished episodes only: give the task's "
            f"episodes an end with --env.length N, or a smaller --replay.chunk")


class ShortEpisodes(ConfigError):
    """Most episodes are shorter than `replay.chunk`, so the replay would keep almost none of them."""


class EpisodeLengths:
    """Lengths (transitions, the reset included) of the episodes the prefill plays.

    The replay keeps only episodes of at least `chunk` transitions. Once `sample` episodes are
    judged, `check()` raises ShortEpisodes when more than half of them were shorter, naming a chunk
    that keeps at least 90% of them, instead of letting the prefill wait for the rare long episode.

    Episodes are judged in the order they started, each once its length is known (it ended, or it
    ran a chunk already) and every earlier one's is: with several envs the first episodes to end
    are the short ones, which judged in that order would stop a run whose episodes are mostly long
    enough. An episode that its env's reset cut short (a failed env, the end of the eval prefill)
    is left out.
    """

    def __init__(self, chunk: int, task: str, sample: int = 8):
        self.chunk, self.task, self.sample = chunk, task, sample
        self.current: dict[int, list[int]] = {}  # worker -> [start order of its episode, transitions so far]
        self.started = 0                         # episodes started
        self.next = 0                            # start order of the next episode to judge
        self.known: dict[int, int] = {}          # start order -> length, of the episodes not judged yet
        self.cut: set[int] = set()               # start orders of the episodes cut short
        self.lengths: list[int] = []             # the judged episodes' lengths, in the order they started

    def add(self, transition: dict, worker: int) -> None:
        if transition["is_first"] or worker not in self.current:
            if worker in self.current and self.current[worker][0] >= self.next:  # its episode did not end
                self.cut.add(self.current[worker][0])
            self.current[worker] = [self.started, 0]
            self.started += 1
        episode = self.current[worker]
        episode[1] += 1
        order, length = episode
        if transition["is_last"]:
            del self.current[worker]
        if order >= self.next and (transition["is_last"] or length == self.chunk):  # a chunk long: kept when it ends
            self.known[order] = length

    def check(self) -> None:
        while self.next < self.started and (self.next in self.known or self.next in self.cut):
            if self.next in self.known:
                self.lengths.append(self.known.pop(self.next))
            self.cut.discard(self.next)
            self.next += 1
        if len(self.lengths) < self.sample:
            return
        lengths = np.asarray(self.lengths)
        short = int((lengths < self.chunk).sum())
        if 2 * short <= len(lengths):
            return
        works = max(2, int(np.sort(lengths)[len(lengths) // 10]))  # at most a tenth of the episodes are shorter
        raise ShortEpisodes(
            f"{short} of the first {len(lengths)} episodes of {self.task} are shorter than replay.chunk={self.chunk} "
            f"steps (median {int(np.median(lengths))}), and the replay keeps only episodes of at least a chunk; "
            f"--replay.chunk {works} keeps at least 90% of them")
