"""The flat Dreamer agent and the LatentAgent base (docs/algorithm.md §8): acting, one train step, imagination,
gradient routing, state round trips."""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from director import checkpoint
from director import config as cfg
from director.envs import make_env
from director.run.build import make_agent
from director.spaces import ActionSpace
from director.world_model import imagine

IMAGE = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)


def make_config(**overrides):
    return cfg.build(["pinpad", "debug"], {"agent": "dreamer", "task": "pinpad_three", **overrides})




def build(seed=0, continuous=False, **overrides):
    torch.manual_seed(seed)
    config = make_config(**overrides)
    if continuous:
        obs_space = gym.spaces.Dict({"image": IMAGE})
        act_space = ActionSpace(gym.spaces.Box(-1, 1, (2,), np.float32))
    else:
        env = make_env("pinpad_three")
        obs_space, act_space = env.observation_space, ActionSpace(env.action_space)
        env.close()
    return make_agent(config, obs_space, act_space, torch.device("cpu"))


def random_batch(agent, b=2, t=4, seed=0):
    rng = np.random.default_rng(seed)
    act = agent.act_space
    batch = {
        "image": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
        "action": act.sample(b * t, rng).reshape(b, t, *act.shape),
        "reward": rng.normal(size=(b, t)).astype(np.float32),
        "is_first": np.zeros((b, t), bool), "is_last": np.zeros((b, t), bool),
        "is_terminal": rng.random((b, t)) < 0.25,
    }
    batch["is_first"][:, 0] = True
    batch["action"][:, 0] = 0
    return batch


def first_obs(batch, t=0):
    return {k: v[:, t] for k, v in batch.items() if k != "action"}


def params(module):
    return {n: p.detach().clone() for n, p in module.named_parameters()}


def assert_same_params(a, b):
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name


def assert_same_metrics(a, b):
    assert a.keys() == b.keys()
    for key in a:
        x, y = torch.as_tensor(a[key]), torch.as_tensor(b[key])
        assert torch.equal(x, y) or (x.isnan().all() and y.isnan().all()), key


# --------------------------------------------------------------------------- acting


def test_policy_outputs_state_and_reset():
    agent = build()
    batch = random_batch(agent)
    obs = first_obs(batch)
    torch.manual_seed(1)
    out, state = agent.policy(obs)
    action = out["action"]
    assert action.shape == (2, 5) and action.dtype == np.float32
    np.testing.assert_array_equal(action.sum(-1), np.ones(2))  # one-hot rows
    latent, prev_action = state["latent"], state["action"]
    assert latent["deter"].shape == (2, 1024) and latent["stoch"].shape == (2, 8, 8)
    assert torch.equal(prev_action, torch.as_tensor(action))
    # A later step with is_first resets to the learned initial state: same as starting fresh.
    later = first_obs(batch, 2)
    later["is_first"] = np.ones(2, bool)
    torch.manual_seed(2)
    reset, reset_state = agent.policy(later, state)
    torch.manual_seed(2)
    fresh, fresh_state = agent.policy(later)
    np.testing.assert_array_equal(reset["action"], fresh["action"])
    for key in reset_state["latent"]:
        assert torch.equal(reset_state["latent"][key], fresh_state["latent"][key])
    # Without is_first the previous state matters.
    later["is_first"] = np.zeros(2, bool)
    torch.manual_seed(2)
    _, kept_state = agent.policy(later, state)
    assert not torch.equal(kept_state["latent"]["deter"], fresh_state["latent"]["deter"])


def test_eval_mode_takes_the_policy_mode():
    agent = build()
    obs = first_obs(random_batch(agent))
    torch.manual_seed(0)
    _, state = agent.policy(obs)
    latent = state["latent"]
    torch.manual_seed(3)
    out, _ = agent.policy(first_obs(random_batch(agent), 1), state, mode="eval")
    torch.manual_seed(3)
    data = agent.preprocess(first_obs(random_batch(agent), 1))
    with torch.no_grad():
        post = agent.wm.rssm.obs_step(latent, state["action"], agent.wm.encoder(data), data["is_first"])
        expected = agent.ac.policy(post).mode()
    np.testing.assert_array_equal(out["action"], expected.numpy())


# --------------------------------------------------------------------------- imagination


def test_imagine_bookkeeping():
    agent = build()
    wm = agent.wm
    gen = torch.Generator().manual_seed(0)
    n, horizon = 6, 4
    start = {"deter": torch.tanh(torch.randn(n, 1024, generator=gen)),
             "stoch": F.one_hot(torch.randint(0, 8, (n, 8), generator=gen), 8).float(),
             "logit": torch.randn(n, 8, 8, generator=gen)}
    is_terminal = torch.tensor([0.0, 1.0, 0.0, 0.0, 1.0, 0.0])

    steps = []

    def policy(state, t):
        steps.append(t)
        return agent.ac.policy(state).mode(), {"tag": state["deter"][:, :2]}

    torch.manual_seed(4)
    with torch.no_grad():
        traj = imagine(wm, policy, start, is_terminal, horizon, 0.99)
    assert traj["deter"].shape == (horizon + 1, n, 1024) and traj["action"].shape == (horizon + 1, n, 5)
    assert traj["tag"].shape == (horizon + 1, n, 2)
    assert steps == list(range(horizon + 1))  # the policy is told the step index
    torch.manual_seed(4)
    with torch.no_grad():
        state = start
        for t in range(horizon + 1):
            if t:
                state = wm.rssm.img_step(state, traj["action"][t - 1])  # s_t = img_step(s_{t-1}, a_{t-1})
            for key in ("deter", "stoch", "logit"):
                assert torch.equal(traj[key][t], state[key]), (key, t)
            assert torch.equal(traj["action"][t], agent.ac.policy(state).mode())
        states = {k: traj[k][1:] for k in ("deter", "stoch")}
        reward, cont = wm.predict(states, "reward"), wm.predict(states, "cont")
    assert torch.equal(traj["deter"][0], start["deter"])
    torch.testing.assert_close(traj["cont"][0], 1 - is_terminal)  # cont_0 from the data
    torch.testing.assert_close(traj["cont"][1:], cont)  # then the continue head's probability
    torch.testing.assert_close(traj["weight"], torch.cumprod(0.99 * traj["cont"], 0) / 0.99)
    assert reward.shape == (horizon, n)


def test_imagination_is_reproducible_under_a_seed():
    agent = build()
    post = {k: v.detach() for k, v in agent.wm.rssm.initial_state(4).items()}

    def rollout(seed):
        torch.manual_seed(seed)
        with torch.no_grad():
            return imagine(agent.wm, lambda s, t: (agent.ac.policy(s).sample(), {}), post, torch.zeros(4), 6, 0.99)

    a, b, c = rollout(0), rollout(0), rollout(1)
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["action"], c["action"])
    assert not torch.equal(a["stoch"], c["stoch"])


# --------------------------------------------------------------------------- training


def test_train_step_updates_each_optimizer_once():
    agent = build()
    batch = random_batch(agent)
    assert set(agent.optimizers()) == {"wm", "ac", "ac.critics.extr"}
    before = params(agent.nets)
    torch.manual_seed(0)
    metrics = agent.update(batch)
    after = params(agent.nets)
    assert agent.wm.opt.steps == agent.ac.opt.steps == agent.ac.critics["extr"].opt.steps == 1
    for prefix in ("wm.encoder", "wm.rssm", "wm.decoder", "wm.heads", "ac.actor", "ac.critics.extr.net"):
        assert any(not torch.equal(before[n], after[n]) for n in before if n.startswith(prefix)), prefix
    # The slow critic was hard-copied after the first critic update.
    critic = agent.ac.critics["extr"]
    for a, b in zip(critic.net.parameters(), critic.target_net.parameters()):
        assert torch.equal(a, b)
    for key in ("model_loss_mean", "image_loss_mean", "kl_loss_mean", "model_grad_norm", "actor_loss",
                "actor_grad_norm", "extr_critic_loss", "extr_imag_return_mean", "extr_score_mag", "adv_std",
                "actent_scale_mean", "wmkl_scale_mean", "prior_ent", "reward_pos_acc"):
        assert key in metrics, key
    # The imagination starts from every posterior state: the critic saw B·T = 8 trajectories of 16 steps.
    assert torch.isfinite(metrics["actor_loss"]) and torch.isfinite(metrics["extr_critic_loss"])


def test_behaviour_imagines_from_every_posterior_state_with_head_rewards():
    agent = build()
    data = agent.preprocess(random_batch(agent))
    post, _ = agent.wm.train_step(data, agent.autocast)
    captured = {}
    original = agent.ac.update

    def update(traj):
        captured.update(traj)
        return original(traj)

    agent.ac.update = update
    agent.update_behavior(post, data)
    traj = captured
    assert traj["deter"].shape == (16 + 1, 2 * 4, 1024)  # horizon 16 from all B·T posterior states
    assert torch.equal(traj["deter"][0], post["deter"].reshape(8, 1024))
    assert torch.equal(traj["stoch"][0], post["stoch"].reshape(8, 8, 8))
    torch.testing.assert_close(traj["cont"][0], 1 - data["is_terminal"].reshape(-1))
    with torch.no_grad():  # the behaviour update did not change the model, so this recomputes the same
        states = {k: traj[k][1:] for k in ("deter", "stoch")}
        reward, cont = agent.wm.predict(states, "reward"), agent.wm.predict(states, "cont")
    # reward_extr[t] is the reward head at s_{t+1}: the reward for the transition s_t -> s_{t+1}.
    torch.testing.assert_close(traj["reward_extr"], reward)
    torch.testing.assert_close(traj["cont"][1:], cont)
    assert not any(v.requires_grad for v in traj.values())  # reinforce: imagination off the tape


@pytest.mark.parametrize("continuous", [False, True])
def test_behaviour_update_leaves_the_world_model_alone(continuous):
    agent = build(continuous=continuous)
    assert agent.ac.grad == ("backprop" if continuous else "reinforce")
    data = agent.preprocess(random_batch(agent))
    post, _ = agent.wm.train_step(data, agent.autocast)
    assert not any(v.requires_grad for v in post.values())  # imagination starts are constants
    wm_before, critic_before = params(agent.wm), params(agent.ac.critics)
    wm_opt = copy.deepcopy(agent.wm.opt.opt.state_dict())
    actor_before = params(agent.ac.actor)
    torch.manual_seed(0)
    agent.update_behavior(post, data)
    assert_same_params(wm_before, params(agent.wm))
    assert agent.wm.opt.steps == 1
    assert all(torch.equal(a["exp_avg"], b["exp_avg"])
               for a, b in zip(wm_opt["state"].values(), agent.wm.opt.opt.state_dict()["state"].values()))
    assert any(not torch.equal(actor_before[n], p) for n, p in params(agent.ac.actor).items())
    assert any(not torch.equal(critic_before[n], p) for n, p in params(agent.ac.critics).items())


def test_backprop_gradient_reaches_the_actor_through_the_dynamics():
    # Entropy off (scale bounds [0, 0]): every actor gradient then comes through the imagined
    # actions -> img_step -> rewards, continuation and slow values.
    agent = build(continuous=True, **{"actent.min": 0.0, "actent.max": 0.0})
    data = agent.preprocess(random_batch(agent))
    post, _ = agent.wm.train_step(data, agent.autocast)
    torch.manual_seed(0)
    metrics = agent.update_behavior(post, data)
    assert metrics["actent_scale_mean"] == 0
    grads = [p.grad for p in agent.ac.actor.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0
    # Without a path through the dynamics (actions detached before img_step) there is nothing.
    agent2 = build(continuous=True, **{"actent.min": 0.0, "actent.max": 0.0})
    post2, _ = agent2.wm.train_step(data, agent2.autocast)
    original = agent2.wm.rssm.img_step
    agent2.wm.rssm.img_step = lambda prev, action, sample=True: original(prev, action.detach(), sample)
    torch.manual_seed(0)
    agent2.update_behavior(post2, data)
    assert all(p.grad is None or not p.grad.any() for p in agent2.ac.actor.parameters())


def test_bf16_train_step_runs_in_bf16_and_hands_float32_to_the_losses():
    full, half = build(precision="32"), build(precision="bf16")
    batch = random_batch(full)
    seen = {}
    for name, agent in (("32", full), ("bf16", half)):
        agent.wm.encoder.register_forward_hook(
            lambda m, i, out, name=name: seen.setdefault(name, out.dtype) and None)
        original = agent.ac.update

        def update(traj, original=original, name=name):
            seen[f"{name}_traj"] = {v.dtype for v in traj.values()}
            return original(traj)

        agent.ac.update = update
    torch.manual_seed(0)
    metrics_full = full.update(batch)
    torch.manual_seed(0)
    metrics_half = half.update(batch)
    assert seen["32"] == torch.float32 and seen["bf16"] == torch.bfloat16
    assert seen["32_traj"] == seen["bf16_traj"] == {torch.float32}
    for key in ("model_loss", "actor_loss", "extr_critic_loss", "model_grad_norm"):
        assert metrics_half[key].dtype == torch.float32 and torch.isfinite(metrics_half[key]), key
    # Same weights and seed: the model loss (computed before any update) agrees as in test_world_model.
    assert abs(metrics_half["model_loss"] - metrics_full["model_loss"]) <= 5e-4 * metrics_full["model_loss"]
    out, _ = half.policy(first_obs(batch))
    assert out["action"].dtype == np.float32 and (out["action"].sum(-1) == 1).all()


# --------------------------------------------------------------------------- state round trips


def _trained(seed=0, steps=2):
    agent = build(seed)
    batch = random_batch(agent)
    for i in range(steps):
        torch.manual_seed(100 + i)
        agent.update(batch)
    return agent, batch


def _check_identical(a, b, batch):
    ac_a, ac_b = a.ac, b.ac
    # Non-trivial state was carried: counters, normalisers, adaptive scales, optimiser moments.
    assert int(ac_b.critics["extr"].updates) == int(ac_a.critics["extr"].updates) == 2
    assert ac_b.retnorms["extr"].step == 2 and ac_b.advnorm.step == 2
    assert torch.equal(ac_b.actent.scale, ac_a.actent.scale) and not torch.equal(ac_b.actent.scale,
                                                                                 torch.ones(()))
    assert torch.equal(b.wm.kl_adapt.scale, a.wm.kl_adapt.scale)
    assert b.wm.opt.steps == 2 and ac_b.opt.steps == 2
    torch.manual_seed(5)
    out_a, state_a = a.policy(first_obs(batch))
    torch.manual_seed(5)
    out_b, state_b = b.policy(first_obs(batch))
    np.testing.assert_array_equal(out_a["action"], out_b["action"])
    torch.manual_seed(6)
    out_a, _ = a.policy(first_obs(batch, 1), state_a, mode="eval")
    torch.manual_seed(6)
    out_b, _ = b.policy(first_obs(batch, 1), state_b, mode="eval")
    np.testing.assert_array_equal(out_a["action"], out_b["action"])
    torch.manual_seed(7)
    metrics_a = a.update(batch)
    torch.manual_seed(7)
    metrics_b = b.update(batch)
    assert_same_metrics(metrics_a, metrics_b)
    assert_same_params(params(a.nets), params(b.nets))
    for name in ("ac.critics.extr.target_net.head.out.weight",):
        assert torch.equal(a.state_dict()["modules"][name], b.state_dict()["modules"][name])


def test_state_dict_round_trip_gives_identical_outputs_and_next_step():
    a, batch = _trained()
    b = build(seed=1)
    b.load_state_dict(a.state_dict())
    _check_identical(a, b, batch)


def test_round_trip_needs_the_optimizer_state():
    # The check above is sensitive: restoring the modules without the Adam moments changes the next step.
    a, batch = _trained()
    b = build(seed=1)
    b.nets.load_state_dict(a.state_dict()["modules"])
    torch.manual_seed(7)
    a.update(batch)
    torch.manual_seed(7)
    b.update(batch)
    pa, pb = params(a.nets), params(b.nets)
    assert any(not torch.equal(pa[n], pb[n]) for n in pa)


def test_checkpoint_round_trip(tmp_path):
    a, batch = _trained()
    path = tmp_path / "agent.pt"
    checkpoint.save(path, a.state_dict())
    b = build(seed=1)
    b.load_state_dict(checkpoint.load(path))  # torch.load(weights_only=True)
    _check_identical(a, b, batch)


def test_load_rejects_a_different_optimizer_set():
    a, _ = _trained(steps=1)
    state = a.state_dict()
    del state["optimizers"]["ac"]
    with pytest.raises(KeyError, match="optimizers differ"):
        build(seed=1).load_state_dict(state)
