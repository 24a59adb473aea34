import math

import numpy as np
import pytest
import torch

from director import config as cfg
from director import goal_rewards as gr
from director.envs import make_env
from director.goal_autoencoder import GoalAutoencoder
from director.hierarchy import skill_usage
from director.run.build import make_agent
from director.spaces import ActionSpace
from director.trajectory import abstract_traj, split_traj

H, N, K = 16, 3, 8


def hand_traj():
    """A 17-step trajectory whose entries encode their own indices."""
    t = torch.arange(H + 1, dtype=torch.float32)
    n = torch.arange(N, dtype=torch.float32)
    value = t[:, None] * 10 + n[None]  # [17, N]: 10·t + n
    cont = torch.full((H + 1, N), 0.9)
    cont[0] = 1.0
    cont[5, 1] = 0.5
    return {
        "deter": value[..., None].repeat(1, 1, 2),
        "goal": 1000 + value[..., None].repeat(1, 1, 2),
        "skill": value[..., None, None].repeat(1, 1, 2, 2),
        "action": value[..., None],
        "cont": cont,
        "weight": torch.ones(H + 1, N),
        "reward_goal": value[1:] / 10,  # reward for arriving at s_t is t (+ n/10)
    }


def test_split_traj_segments_and_ordering():
    traj = hand_traj()
    out = split_traj(traj, K, 0.99)
    assert out["deter"].shape == (K + 1, 2 * N, 2)
    assert out["reward_goal"].shape == (K, 2 * N)
    # Segment-major: columns 0..N-1 are segment 0, N..2N-1 segment 1.
    for j in range(2):
        for b in range(N):
            col = j * N + b
            assert out["deter"][:, col, 0].tolist() == [10 * (8 * j + i) + b for i in range(K + 1)]
            # 8 rewards for arriving at 8j+1 .. 8j+8.
            expected = [(8 * j + i) + b / 10 for i in range(1, K + 1)]
            assert out["reward_goal"][:, col].tolist() == pytest.approx(expected)
    # Index 8 is shared: the last state of segment 0 is the first of segment 1.
    assert torch.equal(out["deter"][-1, :N], out["deter"][0, N:])
    # Goal bootstrap: the last goal of each segment is its first goal.
    assert torch.equal(out["goal"][-1], out["goal"][0])
    assert out["goal"][-1, N, 0].item() == 1000 + 80  # segment 1 starts at t = 8
    assert out["goal"][-2, 0, 0].item() == 1000 + 70  # the others untouched
    # Weight restarts at each segment's first cont (quirk): segment 1 starts at cont_8.
    cont = traj["cont"]
    seg1 = torch.cumprod(0.99 * cont[8:17, 1], 0) / 0.99
    assert torch.allclose(out["weight"][:, N + 1], seg1)
    assert out["weight"][0, N + 1].item() == pytest.approx(cont[8, 1].item())


def test_split_traj_needs_whole_segments():
    traj = {k: v[:-1] for k, v in hand_traj().items()}
    with pytest.raises(ValueError, match="segments of 8"):
        split_traj(traj, K, 0.99)


def test_abstract_traj_rewards_cont_and_discount():
    traj = hand_traj()
    out = abstract_traj(traj, K, 0.99)
    assert out["deter"][:, :, 0].tolist() == [[10 * t + b for b in range(N)] for t in (0, 8, 16)]
    assert torch.equal(out["action"], traj["skill"][[0, 8, 16]])
    cont = traj["cont"]
    r = traj["reward_goal"]
    for j in range(2):
        for b in range(N):
            w = torch.cumprod(cont[8 * j: 8 * j + 8, b], 0)  # cont of the departing states
            expected = (w * r[8 * j: 8 * j + 8, b]).sum() / 8  # an average, not a sum
            assert out["reward_goal"][j, b].item() == pytest.approx(expected.item(), rel=1e-6)
    assert out["cont"][0].tolist() == pytest.approx(cont[0].tolist())
    assert out["cont"][1].tolist() == pytest.approx(cont[1:9].prod(0).tolist())
    assert out["cont"][2].tolist() == pytest.approx(cont[9:17].prod(0).tolist())
    # One manager step is discounted once by γ.
    expected_w = torch.cumprod(0.99 * out["cont"], 0) / 0.99
    assert torch.allclose(out["weight"], expected_w)


@pytest.mark.parametrize("name", sorted(gr.STEPWISE))
def test_stepwise_goal_rewards_closed_forms(name):
    g = torch.tensor([[3.0, 4.0, 0.0]])
    f = torch.tensor([[1.0, 2.0, 2.0]])
    gn, fn = 5.0, 3.0
    dot = 11.0
    expected = {
        "cosine_max": dot / max(gn, fn) ** 2,
        "cosine_max_pos": dot / 25,
        "dot": dot,
        "normed_inner": dot / gn**2,
        "normed_inner_clip": min(dot / gn**2, 1.0),
        "normed_inner_clip_pos": min(max(dot / gn**2, 0.0), 1.0),
        "norm": -math.sqrt(4 + 4 + 4),
        "squared": -12.0,
        "normed_squared": -(12.0 / 25) / 3,
        "dir": dot / gn,
        "cosine_lower": dot / gn / max(gn, fn),
        "cosine_lower_pos": dot / gn / 5,
        "cosine_frac": dot / (gn * fn) * (fn / gn),
        "cosine_frac_pos": dot / (gn * fn) * (fn / gn),
        "epsilon": float(np.mean([2.0, 2.0, -2.0]) < 1e-3),
    }[name]
    assert gr.STEPWISE[name](g, f).item() == pytest.approx(expected, rel=1e-5)


def test_cosine_max_is_one_only_at_the_goal():
    g = torch.tensor([0.6, -0.3, 0.5])
    assert gr.cosine_max(g, g).item() == pytest.approx(1.0)
    for scale in (0.5, 0.9, 1.1, 2.0):  # under- and overshooting the goal's magnitude
        assert gr.cosine_max(g, scale * g).item() < 1.0 - 1e-3
    assert gr.cosine_max(g, torch.tensor([0.5, -0.3, 0.6])).item() < 1.0
    # Inner products reward overshooting; cosine-max does not.
    assert gr.dot(g, 2 * g) > gr.dot(g, g)
    assert gr.cosine_max(g, 2 * g) < gr.cosine_max(g, g)


def test_trajectory_goal_rewards_and_aliases():
    goal = torch.randn(H + 1, N, 4)
    deter = torch.randn(H + 1, N, 4)
    out = gr.goal_reward("cosine_max", goal, deter)
    assert out.shape == (H, N)
    assert torch.allclose(out[3], gr.cosine_max(goal[4], deter[4]))  # index t-1 = arrival at s_t
    diff = gr.goal_reward("diff", goal, deter)
    unit = goal[2] / goal[2].norm(dim=-1, keepdim=True)
    assert torch.allclose(diff[2], (unit * (deter[3] - deter[2])).sum(-1), atol=1e-6)
    assert torch.equal(gr.goal_reward("inner", goal, deter), gr.goal_reward("dot", goal, deter))
    assert torch.equal(gr.goal_reward("l2", goal, deter), gr.goal_reward("norm", goal, deter))
    assert gr.resolve("inner_normed") == "normed_inner"
    with pytest.raises(ValueError, match="unknown goal_reward 'cosin'; known: cosine_max"):
        gr.goal_reward("cosin", goal, deter)
    with pytest.raises(ValueError, match="needs the goal autoencoder"):
        gr.goal_reward("enclogprob", goal, deter)


def test_goal_reward_does_not_reach_the_goal():
    goal = torch.randn(H + 1, N, 4, requires_grad=True)
    deter = torch.randn(H + 1, N, 4, requires_grad=True)
    gr.goal_reward("cosine_max", goal, deter).sum().backward()
    assert goal.grad is None and deter.grad is not None


def debug_config(**overrides):
    return cfg.build(["pinpad", "debug"], {"agent": "director", "task": "pinpad_three", **overrides})


def test_kl_to_uniform_prior():
    from director.dists import OneHotDist
    ae = GoalAutoencoder(debug_config(), deter=16)
    assert ae.kl(OneHotDist(torch.zeros(1, 8, 8), event_dims=2)).item() == pytest.approx(0.0, abs=1e-6)
    onehot = torch.full((1, 8, 8), -1e4)
    onehot[..., 0] = 1e4
    assert ae.kl(OneHotDist(onehot, event_dims=2)).item() == pytest.approx(8 * math.log(8), rel=1e-5)
    assert ae.kl(ae.prior((3,))).tolist() == pytest.approx([0.0] * 3, abs=1e-6)


def test_skill_usage_entropy():
    codes = torch.eye(8)[torch.arange(8)][:, None].repeat(1, 8, 1)  # each latent uses all 8 classes once
    assert skill_usage(codes).item() == pytest.approx(math.log(8), rel=1e-5)
    same = torch.eye(8)[torch.zeros(8, dtype=torch.long)][:, None].repeat(1, 8, 1)
    assert skill_usage(same).item() == pytest.approx(0.0, abs=1e-6)


def make_director(**overrides):
    config = debug_config(**overrides)
    env = make_env(config.task)
    agent = make_agent(config, env.observation_space, ActionSpace(env.action_space), torch.device("cpu"))
    return agent, env


def pinpad_batch(b=4, t=12, seed=0):
    rng = np.random.default_rng(seed)
    env = make_env("pinpad_three")
    obs, _ = env.reset(seed=seed)
    keys = {"image": [], "reward": [], "is_first": [], "is_last": [], "is_terminal": [], "action": []}
    for i in range(b * t):
        a = 0 if i % t == 0 else int(rng.integers(5))
        if i % t:
            obs, reward, *_ = env.step(a)
        else:
            reward = 0.0
        keys["image"].append(obs["image"])
        keys["reward"].append(reward)
        keys["is_first"].append(i % t == 0)
        keys["is_last"].append(False)
        keys["is_terminal"].append(False)
        keys["action"].append(np.eye(5, dtype=np.float32)[a] * (i % t != 0))
    return {k: np.asarray(v).reshape(b, t, *np.asarray(v).shape[1:]) for k, v in keys.items()}


def obs_at(batch, t, first):
    obs = {k: v[:, t] for k, v in batch.items() if k != "action"}
    obs["is_first"] = np.asarray(first)
    return obs


def test_goals_switch_every_k_steps_per_env():
    torch.manual_seed(0)
    agent, _ = make_director(**{"env_skill_duration": 4})
    batch = pinpad_batch(b=2)
    state, goals = None, []
    # Env 1 starts its episode 2 steps after env 0: different phases.
    for t in range(12):
        first = [t == 0, t == 2]
        out, state = agent.policy(obs_at(batch, t, first), state)
        goals.append(state["carry"]["goal"].clone())
        steps = state["carry"]["step"]
        assert steps.tolist() == [t + 1, (t - 2 + 1) if t >= 2 else t + 1]
    changed = [[not torch.equal(goals[t][i], goals[t - 1][i]) for i in range(2)] for t in range(1, 12)]
    env0 = [t for t in range(1, 12) if changed[t - 1][0]]
    env1 = [t for t in range(1, 12) if changed[t - 1][1]]
    assert env0 == [4, 8]  # every K = 4 steps from its episode start
    assert env1 == [2, 6, 10]  # re-chosen at its episode start, then every 4 steps


def test_reference_clock_is_not_reset_at_episode_start():
    torch.manual_seed(0)
    agent, _ = make_director(**{"env_skill_duration": 4, "reset_goal_clock": False})
    batch = pinpad_batch(b=2)
    state = None
    for t in range(6):
        _, state = agent.policy(obs_at(batch, t, [t == 0, t in (0, 2)]), state)
    assert state["carry"]["step"].tolist() == [6, 6]  # one global clock


def touched_modules(loss, modules: dict) -> set:
    """Names of the modules whose trainable parameters get a non-zero gradient from `loss`."""
    params = {name: [p for p in module.parameters() if p.requires_grad] for name, module in modules.items()}
    grads = iter(torch.autograd.grad(loss, [p for ps in params.values() for p in ps], allow_unused=True))
    touched = set()
    for name, ps in params.items():
        if any(g is not None and g.abs().sum() > 0 for g in [next(grads) for _ in ps]):
            touched.add(name)
    return touched


def test_no_gradient_crosses_the_levels():
    torch.manual_seed(0)
    agent, _ = make_director()
    data = agent.preprocess(pinpad_batch())
    post, _ = agent.wm.train_step(data, agent.autocast)
    start = {k: v.reshape(-1, *v.shape[2:]) for k, v in post.items()}
    traj = agent.imagine(start, data["is_terminal"].reshape(-1))
    traj["delta"] = traj["goal"] - traj["deter"]
    wtraj = split_traj(traj, agent.imag_k, agent.discount)
    # The worker's actor loss reaches only the worker's actor.
    adv = torch.randn(wtraj["weight"][:-1].shape)
    loss, _ = agent.worker._actor_loss(wtraj, adv)
    assert touched_modules(loss, {"manager": agent.manager, "wm": agent.wm, "goal_ae": agent.goal_ae,
                                  "worker": agent.worker.actor}) == {"worker"}
    # The manager's actor loss reaches only the manager's actor.
    mtraj = abstract_traj({k: v.detach() for k, v in traj.items()}, agent.imag_k, agent.discount)
    mloss, _ = agent.manager._actor_loss(mtraj, torch.randn(mtraj["weight"][:-1].shape))
    assert touched_modules(mloss, {"worker": agent.worker, "wm": agent.wm, "goal_ae": agent.goal_ae,
                                   "manager": agent.manager.actor}) == {"manager"}


def test_train_step_leaves_world_model_to_its_own_loss():
    torch.manual_seed(0)
    agent, _ = make_director()
    batch = pinpad_batch()
    data = agent.preprocess(batch)
    before = [p.detach().clone() for p in agent.wm.parameters()]
    post, _ = agent.wm.train_step(data, agent.autocast)
    after_wm = [p.detach().clone() for p in agent.wm.parameters()]
    agent.update_behavior(post, data)
    assert all(torch.equal(a, b) for a, b in zip(after_wm, agent.wm.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(before, after_wm))


@pytest.mark.parametrize("preset", ["no_goal_ae", "goal_reward_cosine_max", "goal_reward_inner",
                                    "goal_reward_inner_normed", "goal_reward_l2", "expl_manager",
                                    "expl_worker", "expl_both", "expl_none", "worker_task_reward"])
def test_ablation_presets_train(preset):
    torch.manual_seed(0)
    config = cfg.build(["pinpad", "debug", preset], {"agent": "director", "task": "pinpad_three"})
    env = make_env(config.task)
    agent = make_agent(config, env.observation_space, ActionSpace(env.action_space), torch.device("cpu"))
    metrics = agent.update(pinpad_batch())
    assert np.isfinite(float(metrics["model_loss_mean"]))
    assert np.isfinite(float(metrics["worker_actor_loss"]))
    assert np.isfinite(float(metrics["manager_actor_loss"]))
    worker_critics = {k for k in ("extr", "expl", "goal") if f"worker_{k}_critic_loss" in metrics}
    manager_critics = {k for k in ("extr", "expl", "goal") if f"manager_{k}_critic_loss" in metrics}
    assert worker_critics == {k for k in ("extr", "expl", "goal") if config.worker_rews[k]}
    assert manager_critics == {k for k in ("extr", "expl", "goal") if config.manager_rews[k]}
    if preset == "no_goal_ae":
        out, state = agent.policy(obs_at(pinpad_batch(b=2), 0, [True, True]))
        assert state["carry"]["goal"].shape == (2, config.rssm.deter)


def test_report_has_goal_videos():
    torch.manual_seed(0)
    agent, _ = make_director(**{"worker_report_horizon": 8})
    report = agent.report(pinpad_batch())
    for name in ("manager", "prior", "replay"):
        video = report[f"task_impl_{name}_image"]
        assert video.shape == (9, 3 * 64, 4 * 64, 3) and video.dtype == np.uint8
    assert report["goal_strip"].ndim == 3
