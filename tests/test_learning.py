"""Fast learning checks: does each learner learn, not only run?

In the spirit of Stable-Baselines3's identity-env tests: tiny envs (tests/learning_envs.py), sizes below
`debug` (16×16 images, 2-layer CNNs, deter 64 or less), fixed seeds, one torch thread, and thresholds
with margin against the values measured when the tests were written (given in each docstring). Each test
uses the project's own training code for what it checks; where a whole-agent run would not fit in a
minute, the test drives one component (said so in its docstring). Learning rates are 1e-3 instead of the
reference's 1e-4 so that a few hundred updates suffice; `--slow` adds the bandit at the reference's rate.
"""

import contextlib
import pathlib

import gymnasium as gym
import numpy as np
import pytest
import torch
from learning_envs import SIZE, ColourBandit, GridModel

from director import config as cfg
from director.goal_autoencoder import GoalAutoencoder
from director.logger import Logger
from director.run.build import build_trainer, make_agent
from director.run.driver import Driver
from director.run.evaluate import run_episodes
from director.spaces import ActionSpace

LR = 1e-3


def small_config(agent: str, seed: int = 0, lr: float = LR, **overrides):
    """`debug` with 16×16 images and a 64-unit RSSM, every learning rate `lr`; `overrides` on top."""
    return cfg.build(["debug"], {
        "agent": agent, "seed": seed, "device": "cpu",
        "encoder.cnn_keys": "image", "encoder.mlp_keys": "$^", "decoder.cnn_keys": "image",
        "decoder.mlp_keys": "$^", "encoder.cnn_kernels": [4, 4], "decoder.cnn_kernels": [6, 6],
        "rssm": {"deter": 64, "units": 64, "stoch": 8, "classes": 8},
        "actor_opt.lr": lr, "critic_opt.lr": lr, "model_opt.lr": lr, "goal_opt.lr": lr, **overrides})


IMAGE_SPACE = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)})


# --------------------------------------------------------------------------- Dreamer, whole agent


def bandit_return(logdir: pathlib.Path, steps: int, lr: float) -> float:
    """Trains Dreamer through the training loop (prefill, replay, world model, actor-critic) for `steps`
    env steps of two 16-step `ColourBandit` envs, one update every 4 steps; returns the mean return of
    20 episodes with mode actions."""
    torch.manual_seed(0)
    config = small_config("dreamer", lr=lr, **{
        "train": {"steps": steps, "train_fill": 200, "train_every": 4, "eval_fill": 0, "log_every": 10**6,
                  "save_every": 10**6, "video_every": 10**6, "report_every": 10**6}})
    logger = Logger(logdir, terminal=False, tensorboard=False, videos=False)
    driver = Driver([ColourBandit] * 2, parallel=False, seed=0)
    try:
        trainer = build_trainer(config, logdir, logger, driver, torch.device("cpu"))
        trainer.run()
    finally:
        driver.close()
        logger.close()
    assert trainer.learner.updates == 1 + (steps - 200) // 4  # one after the prefill, then one per 4 steps
    evaluation = Driver([ColourBandit] * 4, parallel=False, seed=100)
    try:
        episodes = run_episodes(trainer.agent, evaluation, 20, None)
    finally:
        evaluation.close()
    return float(np.mean([e["return"] for e in episodes]))


BEST_BANDIT_RETURN = ColourBandit().length - 1  # a random policy gets half of it


def test_dreamer_learns_the_colour_bandit(tmp_path: pathlib.Path):
    """The whole agent: 2 000 env steps, 451 updates. Measured: return 15.0 of the best 15; seeds 1-4
    gave 14.95-15.0. About 30 s."""
    assert bandit_return(tmp_path, 2000, LR) >= 0.9 * BEST_BANDIT_RETURN


@pytest.mark.slow
def test_dreamer_learns_the_colour_bandit_at_the_reference_learning_rate(tmp_path: pathlib.Path):
    """As above with the reference's learning rates (1e-4): 6 000 env steps, 1 451 updates. Measured:
    14.9 (seed 1: 14.95); 2 000 steps gave 8.45. About 2 minutes."""
    assert bandit_return(tmp_path, 6000, 1e-4) >= 0.9 * BEST_BANDIT_RETURN


# --------------------------------------------------------------------------- the goal autoencoder


def test_goal_autoencoder_knows_the_states_it_was_trained_on():
    """Component level: `GoalAutoencoder.train_step` (the same update the agent makes on replay states)
    on 32 fixed states, 300 times. Measured: reconstruction error (through the encoder's mode) 0.47 -> 0.03
    on them and 0.51 on 32 states it never saw; exploration reward (eq. 6) 0.05 on the trained states,
    0.53 on the unseen ones (seeds 1-3 alike). About 1 s."""
    torch.manual_seed(0)
    deter = 64
    ae = GoalAutoencoder(small_config("director"), deter)
    gen = torch.Generator().manual_seed(0)
    seen, unseen = torch.tanh(torch.randn(2, 32, deter, generator=gen))

    @torch.no_grad()
    def reconstruction_error(states):
        return ((ae.decode(ae.encode(states).mode()) - states) ** 2).mean().item()

    before = reconstruction_error(seen)
    for _ in range(300):
        ae.train_step(seen, contextlib.nullcontext)
    after = reconstruction_error(seen)
    assert after < 0.25 * before
    assert after < 0.3 * reconstruction_error(unseen)
    with torch.no_grad():
        assert ae.expl_reward(unseen).mean() > 3 * ae.expl_reward(seen).mean()


# --------------------------------------------------------------------------- the worker and the manager


def grid_director(width: int, height: int, reward_cell=None, **overrides):
    """A Director whose world model is `GridModel`'s exact dynamics of a width × height grid."""
    torch.manual_seed(0)
    config = small_config("director", **{"rssm": {"deter": 2 * max(width, height), "units": 16, "stoch": 2,
                                                  "classes": max(width, height)}, **overrides})
    agent = make_agent(config, IMAGE_SPACE, ActionSpace(gym.spaces.Discrete(5)), torch.device("cpu"))
    agent.wm = GridModel(width, height, reward_cell)
    return agent


def test_worker_learns_to_reach_goals_it_is_given():
    """Component level: `Director.update_behavior` (imagination, goal rewards, split_traj, the worker's
    and the manager's updates) in the exact dynamics of a 5 × 5 grid, from 64 random cells, with the
    manager's proposals replaced by uniformly random cells, which it cannot change. The goal-reach rate
    is the agent's own metric (cosine_max > 0.7 at a segment's end, i.e. the goal cell itself). The
    worker's entropy target is 0.2: with the reference's 0.5 the growing entropy bonus pushed the rate
    back from 0.91 to 0.57 and up again within 400 updates. Measured: 0.03 over the first 10 updates, 0.95
    over the last 20 of 400 (seeds 1-4: 0.86-0.97). About 10 s."""
    grid = 5
    agent = grid_director(grid, grid, **{"actent.target": 0.2,
                                         "manager_rews": {"extr": 0.0, "expl": 0.1, "goal": 0.0}})

    def propose(latent, sample=True):
        n = latent["deter"].shape[0]
        goal = agent.wm.state(torch.randint(0, grid, (n, 2)))["deter"]
        return torch.zeros(n, *agent.skill_shape), goal

    agent._propose = propose
    rates = []
    for _ in range(400):
        starts = agent.wm.state(torch.randint(0, grid, (4, 16, 2)))  # [B, T] like a replay batch
        metrics = agent.update_behavior(starts, {"is_terminal": torch.zeros(4, 16)})
        rates.append(float(metrics["goal_reach_rate"]))
    assert np.mean(rates[:10]) < 0.2
    assert np.mean(rates[-20:]) > 0.8


def rewarding_code_probability(reward_x: int, updates: int = 100) -> tuple[float, float]:
    """`Director.update_behavior` in the exact dynamics of a 5-cell corridor with reward in the end cell x =
    `reward_x`, from the centre cell. Codes have one 2-way latent, and the goal autoencoder is first trained
    (its own `train_step`) on the two end cells and then held fixed, so the manager chooses between two goals
    two steps away; the worker learns alongside. Returns the manager's probability of the code that decodes
    to the rewarding end, before and after `updates` updates. The networks' initialisation does not depend
    on `reward_x`."""
    width = 5
    agent = grid_director(width, 1, reward_cell=(reward_x, 0), skill_shape=[1, 2], manager_actent=0.1,
                          manager_rews={"extr": 1.0, "expl": 0.0, "goal": 0.0}, **{"actent.target": 0.2})
    ends = agent.wm.state(torch.tensor([[0, 0], [width - 1, 0]]))["deter"]
    for _ in range(200):
        agent.goal_ae.train_step(ends.repeat(8, 1), contextlib.nullcontext)
    agent.goal_ae.opt.opt.param_groups[0]["lr"] = 0.0
    with torch.no_grad():
        goals = agent.goal_ae.decode(torch.eye(2)[:, None])  # the two codes [2, 1, 2] -> goals
    right = int(((goals - ends[1]) ** 2).sum(-1).argmin())
    torch.testing.assert_close(goals[[1 - right, right]], ends, atol=0.1, rtol=0)  # one code per end
    rewarding = right if reward_x == width - 1 else 1 - right
    centre = agent.wm.state(torch.tensor([width // 2, 0]).expand(4, 16, 2))

    def probability():
        with torch.no_grad():
            return agent.manager.policy({k: v[0, 0] for k, v in centre.items()}).probs[0, rewarding].item()

    before = probability()
    for _ in range(updates):
        agent.update_behavior(centre, {"is_terminal": torch.zeros(4, 16)})
    return before, probability()


def test_manager_learns_to_choose_the_rewarding_goal():
    """Component level: `rewarding_code_probability` with the reward at the right end, then, from the same
    initialisation, at the left end. Both are needed: without any reward the manager still settles on one
    code within 100 updates, for this seed the right one (0.57 -> 0.96), so the right end alone would pass
    with no reward learned. The manager's
    entropy target is 0.1: the reference's 0.5 holds a 2-way choice near p = 0.89, and the manager
    oscillated around it. Measured: the rewarding code's probability 0.57 -> 0.985 with the reward on the
    right, 0.43 -> 0.992 with it on the left (seeds 1-3, right: 0.17-0.38 before, 0.98-0.99 after). About
    6 s."""
    for reward_x in (4, 0):
        before, after = rewarding_code_probability(reward_x)
        assert before < 0.75, reward_x
        assert after > 0.9, reward_x
