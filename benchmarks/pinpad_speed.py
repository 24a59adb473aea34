"""Pin Pad env throughput: steps/s with random actions in one process (numpy only).

    python benchmarks/pinpad_speed.py                  # pinpad_three and pinpad_five, 10 s each
    python benchmarks/pinpad_speed.py --seconds 2 --tasks pinpad_eight

Each task is stepped with uniformly random actions for about `--seconds` of
wall time, resetting when an episode is truncated; the figure includes the
rendering of every observation and the resets.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from director.envs import make_env


def measure(task: str, seconds: float, seed: int = 0) -> float:
    """Returns steps/s of `task` over about `seconds` of stepping."""
    env = make_env(task, size=[64, 64], repeat=1)
    env.reset(seed=seed)
    chunks = np.random.default_rng(seed).integers(env.action_space.n, size=(100, 1000)).tolist()
    steps, start = 0, time.perf_counter()
    while True:
        for action in chunks[(steps // 1000) % len(chunks)]:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        steps += 1000
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["pinpad_three", "pinpad_five"])
    parser.add_argument("--seconds", type=float, default=10.0, help="stepping time per task")
    args = parser.parse_args()
    for task in args.tasks:
        rate = measure(task, args.seconds)
        print(f"{task}: {rate:,.0f} steps/s ({args.seconds:.0f} s, random actions, one process)")


if __name__ == "__main__":
    main()
