"""One environment behind one interface, in a worker process (`ProcessEnv`) or in this process (`LocalEnv`).

Both take `send(command, payload)` with the commands 'reset' (payload: a seed or None) and 'step' (payload: an
action), then `receive()` -> the transition (docs/algorithm.md §1.2 layout, built by `observation`). A worker
that raises sends its traceback back; one that does not answer within its timeout is `EnvCrashed`. The
`Driver` (driver.py) restarts crashed workers and decides when failures are final (`EnvFailed`).
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import traceback
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from director.envs import EnvError

Transition = dict[str, Any]


def observation(obs: dict, reward: float, first: bool, last: bool, terminal: bool,
                info: dict | None = None) -> Transition:
    """A Gymnasium step result as a transition dict (without the action)."""
    out = {key: np.asarray(value) for key, value in obs.items()}
    out["reward"] = np.float32(reward)
    out["is_first"] = np.bool_(first)
    out["is_last"] = np.bool_(last)
    out["is_terminal"] = np.bool_(terminal)
    for key, value in (info or {}).items():
        if key.startswith("log_"):
            out[key] = log_value(key, value)
    return out


def log_value(key: str, value: Any) -> np.float32:
    """An info `log_*` value as the one float32 number it must be; EnvError naming the key otherwise."""
    try:
        array = None if value is None else np.asarray(value, np.float32)
    except (TypeError, ValueError):
        array = None
    if array is None or array.size != 1:
        raise EnvError(f"info[{key!r}] is {value!r:.60}: a `log_*` info value must be one number "
                       "(it is logged per episode; rename the key if it is not meant for the log)")
    return array.reshape(())[()]


class EnvRunner:
    """One env in this process, speaking in transitions."""

    def __init__(self, make: Callable[[], gym.Env], seed: int | None):
        self.env = make()
        self.seed = seed

    def reset(self, seed: int | None = None) -> Transition:
        """Starts an episode; `seed` (or the seed given at construction, once) reseeds the env."""
        obs, info = self.env.reset(seed=self.seed if seed is None else seed)
        self.seed = None  # later resets continue the env's own RNG stream
        return observation(obs, 0.0, True, False, False, info)

    def step(self, action: Any) -> Transition:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return observation(obs, reward, False, terminated or truncated, terminated, info)

    def close(self) -> None:
        self.env.close()


def _worker(conn, make, seed):
    # Ctrl-C, and a SIGTERM sent to the process group (a scheduler's or a service manager's stop), reach every
    # worker as well; the parent saves first and then ends its workers itself (`close`, then SIGKILL).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        try:
            runner = EnvRunner(make, seed)
        except EnvError as error:  # a bad task or a missing package: the parent re-raises it as it is
            conn.send(("env_error", str(error)))
            return
        conn.send(("ready", (runner.env.observation_space, runner.env.action_space)))
        while True:
            command, payload = conn.recv()
            if command == "close":
                runner.close()
                break
            result = runner.reset(payload) if command == "reset" else runner.step(payload)
            conn.send(("ok", result))
    except (KeyboardInterrupt, EOFError):
        pass
    except Exception:  # the parent restarts us and reports this text
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        conn.close()


class EnvCrashed(RuntimeError):
    """One env worker crashed, hung or broke its pipe (the driver restarts it)."""


class EnvRaised(EnvCrashed):
    """The env in a worker raised an exception; its traceback is the message (the worker itself started)."""


class EnvFailed(RuntimeError):
    """An env crashed and cannot be restarted, or failed `max_failures` times in a row."""


class NonFiniteObservation(RuntimeError):
    """An env returned a NaN or inf (the driver drops the episode and resets the env)."""


# A worker process starts by importing the script that started training (multiprocessing's forkserver and
# spawn do so), and a script that trains at import time then trains again inside the worker.
MAIN_GUARD_HINT = ("If training was started from a script, the call must be under `if __name__ == \"__main__\":`, "
                   "because env workers (env.parallel: process) start by importing the script.")


def importing_main_in_a_worker() -> bool:
    """Whether this process is a multiprocessing worker that is still importing the main script."""
    return bool(getattr(mp.current_process(), "_inheriting", False))


class ProcessEnv:
    """One env in a worker process; `send` then `receive` for overlap across envs."""

    def __init__(self, make: Callable[[], gym.Env], seed: int | None, timeout: float, context: str):
        ctx = mp.get_context(context)
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker, args=(child, make, seed), daemon=True)
        self.process.start()
        child.close()
        self.timeout = timeout
        try:
            _, spaces = self._receive(timeout=max(timeout, 120.0))
        except BaseException:
            self.kill()  # a worker that did not start is not left running
            raise
        self.observation_space, self.action_space = spaces

    def send(self, command: str, payload: Any = None) -> None:
        try:
            self.conn.send((command, payload))
        except (BrokenPipeError, OSError) as error:
            raise EnvCrashed(f"env worker pipe broke: {error}") from None

    def receive(self) -> Transition:
        return self._receive(self.timeout)[1]

    def _receive(self, timeout: float):
        try:
            if not self.conn.poll(timeout):
                raise EnvCrashed(f"env worker did not answer within {timeout:.0f} s")
            status, payload = self.conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            raise EnvCrashed(f"env worker died (exit code {self.process.exitcode})") from None
        if status == "error":
            raise EnvRaised(f"env worker raised:\n{payload}")
        if status == "env_error":
            self.process.join(timeout=5)
            raise EnvError(payload)
        return status, payload

    def close(self) -> None:
        try:
            self.conn.send(("close", None))
        except (BrokenPipeError, OSError):
            pass
        self.process.join(timeout=5)
        self.kill()

    def kill(self) -> None:
        """Ends the worker at once (a crashed or hung one will not answer `close`)."""
        if self.process.is_alive():
            self.process.kill()
        self.process.join(timeout=5)
        self.conn.close()


class LocalEnv:
    """EnvRunner with the ProcessEnv send/receive interface."""

    def __init__(self, make: Callable[[], gym.Env], seed: int | None):
        self.runner = EnvRunner(make, seed)
        self.observation_space = self.runner.env.observation_space
        self.action_space = self.runner.env.action_space
        self._result: Transition | None = None

    def send(self, command: str, payload: Any = None) -> None:
        try:
            self._result = self.runner.reset(payload) if command == "reset" else self.runner.step(payload)
        except Exception as error:  # the env's own failure; the driver decides what happens next
            raise EnvCrashed(f"env raised {type(error).__name__}: {error}") from error

    def receive(self) -> Transition:
        result, self._result = self._result, None
        return result

    def close(self) -> None:
        self.runner.close()

    kill = close
