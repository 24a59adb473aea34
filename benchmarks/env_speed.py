"""Env throughput per suite: steps/s in one process and with 4 worker processes.

    python benchmarks/env_speed.py                         # every installed suite, 10 s per measurement
    python benchmarks/env_speed.py --suites dmc atari --seconds 5 --workers 4

One representative task per suite with its preset options (64×64 images).
Random actions; episodes are reset when they end; the figures include every
render and reset. "1 process" steps one env in this process; "N workers"
steps a gymnasium AsyncVectorEnv(context="forkserver") of N envs and counts
the env steps of all of them. LP_NUM_THREADS defaults to 1 (one software-GL
render thread per process).
"""

from __future__ import annotations

import argparse
import functools
import os
import time

# suite -> (task, options); options follow the presets of configs.yaml
SUITES = {
    "pinpad": ("pinpad_five", {}),
    "dmc": ("dmc_walker_walk", {"repeat": 1}),
    "atari": ("atari_pong", {"repeat": 4, "gray": True}),
    "crafter": ("crafter_reward", {"repeat": 1}),
    "loconav": ("loconav_ant_maze_m", {"repeat": 1}),
    "gym": ("gym:CartPole-v1", {"repeat": 1}),
}


def make(task: str, options: dict, seed: int):
    """The task's env at 64x64 with `seed`, each where its maker takes it (Pin Pad's takes no seed)."""
    from director.envs import make_env, maker_options

    takes = maker_options(task)
    common = {key: value for key, value in {"size": [64, 64], "seed": seed}.items() if key in takes}
    return make_env(task, **common, **options)


def measure_single(task: str, options: dict, seconds: float, seed: int = 0) -> float:
    """Steps/s of one env in this process over about `seconds`."""
    env = make(task, options, seed)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(50):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        steps += 50
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def measure_workers(task: str, options: dict, seconds: float, workers: int, seed: int = 0) -> float:
    """Env steps/s summed over `workers` envs in an AsyncVectorEnv (forkserver)."""
    import gymnasium as gym

    makers = [functools.partial(make, task, options, seed + i) for i in range(workers)]
    envs = gym.vector.AsyncVectorEnv(makers, context="forkserver")
    envs.reset(seed=seed)
    envs.action_space.seed(seed)
    envs.step(envs.action_space.sample())  # warm up the workers
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(20):
            envs.step(envs.action_space.sample())  # finished envs reset themselves
        steps += 20 * workers
    rate = steps / (time.perf_counter() - start)
    envs.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", nargs="+", default=list(SUITES), choices=list(SUITES))
    parser.add_argument("--seconds", type=float, default=10.0, help="stepping time per measurement")
    parser.add_argument("--workers", type=int, default=4)
    args = parser.parse_args()
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from director.envs import EnvError, find_suite

    print(f"| suite | task | 1 process (steps/s) | {args.workers} workers (steps/s) |")
    print("|---|---|---|---|")
    for suite in args.suites:
        task, options = SUITES[suite]
        if find_suite(task).missing():
            print(f"| {suite} | {task} | not installed | not installed |")
            continue
        try:
            single = measure_single(task, options, args.seconds)
            parallel = measure_workers(task, options, args.seconds, args.workers)
        except EnvError as error:
            print(f"| {suite} | {task} | {error} | |")
            continue
        print(f"| {suite} | {task} | {single:,.0f} | {parallel:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
