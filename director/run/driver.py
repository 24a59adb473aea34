"""Vectorised acting: steps N environments and emits per-env transitions.

Transition layout (docs/algorithm.md §1.2): the transition stored for env i at a step holds
the observation x_t together with the action that produced it (a_{t-1}), plus
`reward`, `is_first`, `is_last`, `is_terminal` and the env's `log_*` values.
At start, and whenever an env's last observation was `is_last`, the env is
reset instead of stepped: its transition carries `is_first=True`, reward 0 and
an all-zero action.

Envs run in worker processes (`parallel=True`) or in this process. A worker
that crashes or does not answer within `timeout` seconds is restarted; the
episode it was in is dropped (the restart is emitted as a reset transition, so
the replay discards the unfinished episode) and counted in `stats()`. The k-th
consecutive failure of one env waits `backoff`·2^(k−2) seconds (at most
`max_backoff`; none for the first) before its restart, and its
`max_failures`-th failure in a row stops with `EnvFailed`, as does any crash of
an env in this process or with restarts off. Failures count as in a row until
the env finishes an episode or runs `HEALTHY_STEPS` steps without one.
An observation or reward with a NaN or inf is reported with its key and env;
that env's episode is dropped in the same way and the env reset (a failure too,
without a restart).

`state_dict()` holds the driver's counters and the policy's per-env state; after
`load_state_dict` (resuming a run) every env starts a new episode with a seed
mixed from the run's seed, its index and the restored counters, so a resumed
run does not replay the episodes of its start.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from director.console import say
from director.finite import nonfinite_keys
from director.run.env_worker import (
    MAIN_GUARD_HINT,
    EnvCrashed,
    EnvFailed,
    EnvRaised,
    LocalEnv,
    NonFiniteObservation,
    ProcessEnv,
    Transition,
)
from director.spaces import ActionSpace

__all__ = ["ActionSpace", "Driver", "EnvCrashed", "EnvFailed", "NonFiniteObservation", "Transition"]
HEALTHY_STEPS = 1000  # an env that ran this many steps, or finished an episode, has its failures forgiven
Policy = Callable[[dict[str, np.ndarray], Any], tuple[np.ndarray, Any]]


class Driver:
    """Steps `len(makers)` envs with a batched policy.

    `policy(obs, state) -> (actions [N, A], state)` receives the latest
    observations of all envs stacked ([N, ...], including `is_first`, so the
    agent resets its per-env state there). Callbacks registered with
    `on_step(fn)` get `fn(transition, worker_index)` for each env and step.
    """

    def __init__(self, makers: list[Callable[[], gym.Env]], parallel: bool = True,
                 restart: bool = True, timeout: float = 120.0, seed: int = 0,
                 context: str = "forkserver", max_failures: int = 5, backoff: float = 1.0,
                 max_backoff: float = 60.0):
        if not makers:
            raise ValueError("the driver needs at least one env")
        if max_failures < 1:
            raise ValueError(f"max_failures must be >= 1, got {max_failures}")
        self.makers = makers
        self.parallel = parallel
        self.restart = restart
        self.timeout = timeout
        self.context = context
        self.seed = seed
        self.max_failures, self.backoff, self.max_backoff = max_failures, backoff, max_backoff
        self.restarts = 0
        self.dropped_episodes = 0
        self.nonfinite = 0  # observations with a NaN or inf
        self._failures = [0] * len(makers)  # consecutive failures per env
        self._healthy = [0] * len(makers)   # steps per env since its last failure
        self.steps = 0  # vector steps taken
        self._reseed: dict[int, int] = {}  # env index -> seed for its next reset
        self.envs = []
        try:
            for index in range(len(makers)):
                self.envs.append(self._start(index))
        except BaseException as error:  # one env failed to start: stop the ones that did
            for env in self.envs:
                env.kill()
            # A worker that died or hung at its first start may lack the main guard; one whose env raised does not.
            if isinstance(error, EnvCrashed) and not isinstance(error, EnvRaised):
                raise EnvCrashed(f"{error} while starting. {MAIN_GUARD_HINT}") from None
            raise
        self.obs_space = self.envs[0].observation_space
        self.act_space = ActionSpace(self.envs[0].action_space)
        self._callbacks: list[Callable[[Transition, int], None]] = []
        self._obs: dict[str, np.ndarray] | None = None  # latest observations [N, ...]
        self.state = None

    def _env_seed(self, index: int) -> int:
        # Per-env seed: a fixed mix of the run's seed, the env's index and the restarts so far.
        return int(np.random.SeedSequence([self.seed, index, self.restarts]).generate_state(1)[0])

    def _start(self, index: int):
        seed = self._env_seed(index)
        if self.parallel:
            return ProcessEnv(self.makers[index], seed, self.timeout, self.context)
        return LocalEnv(self.makers[index], seed)

    def __len__(self) -> int:
        return len(self.envs)

    def on_step(self, callback: Callable[[Transition, int], None]) -> None:
        self._callbacks.append(callback)

    def reset(self) -> None:
        """Forgets the latest observations: the next step resets every env."""
        self._obs = None
        self.state = None

    def stats(self) -> dict[str, float]:
        return {"driver/env_restarts": float(self.restarts),
                "driver/dropped_episodes": float(self.dropped_episodes),
                "driver/nonfinite_obs": float(self.nonfinite)}

    def state_dict(self) -> dict[str, Any]:
        """Counters and the policy's per-env state (tensors, tuples, dicts: fits weights_only loading)."""
        return {"steps": self.steps, "restarts": self.restarts, "envs": len(self.envs),
                "dropped_episodes": self.dropped_episodes, "nonfinite": self.nonfinite,
                "policy_state": self.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores the counters and the policy state; every env then starts a freshly seeded episode.

        The policy state is dropped when the number of envs changed (it is per env).
        """
        self.steps, self.restarts = int(state["steps"]), int(state["restarts"])
        self.dropped_episodes = int(state["dropped_episodes"])
        self.nonfinite = int(state.get("nonfinite", 0))  # absent in checkpoints of earlier versions
        self.state = state["policy_state"] if int(state["envs"]) == len(self.envs) else None
        self._obs = None
        self.reseed(self.steps)

    def reseed(self, *tag: int) -> None:
        """Seeds the next reset of every env from the run's seed, the env's index, the restarts and `tag`."""
        self._reseed = {i: int(np.random.SeedSequence([self.seed, i, self.restarts, *tag]).generate_state(1)[0])
                        for i in range(len(self.envs))}

    def __call__(self, policy: Policy, steps: int = 0, episodes: int = 0) -> None:
        """Runs until `steps` vector steps (each steps every env once) or `episodes` finished."""
        step = episode = 0
        while (steps and step < steps) or (episodes and episode < episodes):
            episode += self.step(policy)
            step += 1

    def step(self, policy: Policy) -> int:
        """One step of every env; returns how many episodes ended."""
        return self.emit(self.collect(policy))

    def collect(self, policy: Policy) -> list[Transition]:
        """The first half of `step`: the policy's actions, each env's transition (restarting failed envs)."""
        n = len(self.envs)
        if self._obs is None:
            needs_reset = [True] * n
            actions = self.act_space.zeros(n)
        else:
            needs_reset = [bool(last) for last in self._obs["is_last"]]
            actions, self.state = policy(self._obs, self.state)
            actions = np.asarray(actions, np.float32)
        failed: dict[int, Exception] = {}
        for i, env in enumerate(self.envs):
            try:
                if needs_reset[i]:
                    env.send("reset", self._reseed.pop(i, None))
                else:
                    env.send("step", self.act_space.to_env(actions[i]))
            except EnvCrashed as error:
                failed[i] = error
        transitions = []
        for i in range(n):
            transition = None
            if i not in failed:
                try:
                    transition = self._checked(i, self.envs[i].receive())
                except (EnvCrashed, NonFiniteObservation) as error:
                    failed[i] = error
            if transition is None:  # a new episode after the failure
                needs_reset[i] = True
                transition = self._recover(i, failed[i])
            self._healthy[i] = 0 if i in failed else self._healthy[i] + 1
            if transition["is_last"] or self._healthy[i] >= HEALTHY_STEPS:
                self._failures[i] = 0
            transition["action"] = np.zeros(self.act_space.shape, np.float32) if needs_reset[i] \
                else actions[i]
            transitions.append(transition)
        return transitions

    def emit(self, transitions: list[Transition]) -> int:
        """The second half of `step`: the callbacks of each transition; returns how many episodes ended."""
        for i, transition in enumerate(transitions):
            for callback in self._callbacks:
                callback(transition, i)
        self._obs = {key: np.stack([t[key] for t in transitions]) for key in transitions[0]
                     if not key.startswith("log_")}
        self.steps += 1
        return int(sum(bool(t["is_last"]) for t in transitions))

    def _checked(self, index: int, transition: Transition) -> Transition:
        """The transition, or NonFiniteObservation naming its keys with a NaN or inf."""
        bad = nonfinite_keys(transition)
        if bad:
            self.nonfinite += 1
            raise NonFiniteObservation(f"returned non-finite values in {', '.join(map(repr, bad))}")
        return transition

    def _recover(self, index: int, error: Exception) -> Transition:
        """The first transition of a new episode of env `index` after `error`.

        A crashed worker is restarted (after the backoff), an env that returned a NaN or inf is
        reset; each failure counts, and one that may not be retried raises EnvFailed.
        """
        if self._obs is not None and not self._obs["is_last"][index]:
            self.dropped_episodes += 1
        while True:
            self._count_failure(index, error)
            try:
                if isinstance(error, EnvCrashed):
                    self._restart(index)
                self.envs[index].send("reset")
                return self._checked(index, self.envs[index].receive())
            except (EnvCrashed, NonFiniteObservation) as again:
                error = again

    def _count_failure(self, index: int, error: Exception) -> None:
        """Reports a failure of env `index`; raises EnvFailed when it may not be retried."""
        self._failures[index] += 1
        failures = self._failures[index]
        reason = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
        if isinstance(error, EnvCrashed) and not (self.parallel and self.restart):
            why = "env.parallel is none" if not self.parallel else "restarts are off (env.restart false)"
            raise EnvFailed(f"env {index} crashed and {why}, so it is not restarted: {reason}")
        if failures >= self.max_failures:
            raise EnvFailed(f"env {index} failed {failures} times in a row without finishing an episode "
                            f"(last: {reason}); check the env")
        count = f"failure {failures} in a row; stopping at {self.max_failures}"
        if isinstance(error, EnvCrashed):
            say(f"[driver] env {index} crashed ({reason}); restarting it ({count})")
        else:
            say(f"[driver] env {index} {reason}; dropping its episode and resetting it ({count})")

    def _restart(self, index: int) -> None:
        """Replaces the worker of env `index`, after the backoff of its consecutive failures."""
        delay = self.restart_delay(self._failures[index])
        if delay:
            time.sleep(delay)
        self.envs[index].kill()
        self.restarts += 1
        self._reseed.pop(index, None)  # the fresh worker has a seed of its own
        self.envs[index] = self._start(index)

    def restart_delay(self, failures: int) -> float:
        """Seconds before the restart after `failures` consecutive failures: 0, b, 2b, 4b, ... (capped)."""
        if failures < 2:
            return 0.0
        return min(self.backoff * 2.0 ** (failures - 2), self.max_backoff)

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
