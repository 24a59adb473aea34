"""Trains Dreamer on the corridor of corridor.py through the Python API, then acts with it.

    python examples/train_corridor.py [STEPS]

A few minutes on a CPU with the default 3000 steps; the logdir is runs/corridor.
"""

import sys

import corridor

import director


def make_env():
    return corridor.Corridor(length=8, max_steps=32)


def main(steps: int = 3000, logdir: str = "runs/corridor", configs=("small",)) -> float:
    director.train(env_fn=make_env, agent="dreamer", steps=steps, logdir=logdir, configs=configs,
                   overrides={"replay.chunk": 16, "train.train_fill": 500, "train.eval_fill": 0})
    agent = director.load(logdir, env_fn=make_env)
    env = make_env()
    obs, _ = env.reset(seed=1)
    state, total, done = None, 0.0, False
    while not done:
        action, state = agent.act(obs, state)
        obs, reward, terminated, truncated, _ = env.step(action)
        total, done = total + reward, terminated or truncated
    print(f"one episode: return {total:.2f}; evaluation: {agent.evaluate(episodes=4)}")
    return total


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3000)
