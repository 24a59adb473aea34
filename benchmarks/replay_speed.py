"""Throughput of `Replay.sample`: batches of [16, 64, ...] per second.

Fills an in-memory replay with 200 episodes of 500 steps (random uint8 images 64x64x3,
action [5], reward and flags) and samples for about 10 s. Each batch copies
16 x 64 x 12,288 bytes = 12.6 MB of images, so the figure is bounded by the memory-copy
speed of one core.

    python benchmarks/replay_speed.py [--seconds 10] [--episodes 200] [--length 500]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from director.replay import Replay


def fill(replay: Replay, episodes: int, length: int, actions: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        is_last = np.arange(length) == length - 1
        replay.add_episode({
            "image": rng.integers(0, 256, (length, 64, 64, 3), dtype=np.uint8),
            "action": np.eye(actions, dtype=np.float32)[rng.integers(0, actions, length)],
            "reward": rng.standard_normal(length).astype(np.float32),
            "is_first": np.arange(length) == 0,
            "is_last": is_last,
            "is_terminal": is_last.copy(),
        })


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--length", type=int, default=500)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--chunk", type=int, default=64)
    args = parser.parse_args()

    replay = Replay(None, capacity=args.episodes * args.length, chunk=args.chunk, seed=0)
    fill(replay, args.episodes, args.length, actions=5)
    for _ in range(20):  # warm up the allocator and caches
        replay.sample(args.batch)
    batches, begin = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - begin) < args.seconds:
        replay.sample(args.batch)
        batches += 1
    rate = batches / elapsed
    image_gb = rate * args.batch * args.chunk * 64 * 64 * 3 / 1e9
    print(f"replay.sample({args.batch}), chunk {args.chunk}, {replay.episodes} episodes x {args.length} "
          f"steps: {rate:,.0f} batches/s ({image_gb:.1f} GB/s of images copied)")

if __name__ == "__main__":
    main()
