"""Actor-critic (docs/algorithm.md §7): λ-returns, weights, critic regression, slow critic, actor gradients, entropy."""

import copy
import math

import pytest
import torch
import torch.nn.functional as F

from director import config as cfg
from director.actor_critic import ImagActorCritic, VFunction, lambda_return
from director.dists import normal_entropy, symexp, symlog
from director.trajectory import cumulative_weight

L, N, IN = 3, 5, 4  # horizon, trajectories, input size of the toy 'deter'


def make_config(**overrides):
    return cfg.build(["pinpad", "debug"], {"agent": "dreamer", "task": "pinpad_three", **overrides})




def toy_traj(act_shape=(3,), discrete=True, rewards=("extr",), seed=0):
    """A time-major trajectory [L+1, N, ...] with a toy 'deter' input and non-trivial continuation."""
    gen = torch.Generator().manual_seed(seed)
    if discrete:
        action = F.one_hot(torch.randint(0, act_shape[-1], (L + 1, N, *act_shape[:-1]), generator=gen),
                           act_shape[-1]).float()
    else:
        action = torch.rand(L + 1, N, *act_shape, generator=gen) * 2 - 1
    cont = 0.5 + 0.5 * torch.rand(L + 1, N, generator=gen)
    traj = {"deter": torch.randn(L + 1, N, IN, generator=gen), "action": action, "cont": cont,
            "weight": cumulative_weight(cont, 0.99)}
    for name in rewards:
        traj[f"reward_{name}"] = torch.randn(L, N, generator=gen)
    return traj


def hand_lambda_return(reward, value, cont, gamma=0.99, lam=0.95):
    """R_L = v_L; R_t = r_t + γ·cont_{t+1}·((1 − λ)·v_{t+1} + λ·R_{t+1}), written out with a Python loop."""
    steps = reward.shape[0]
    out = [None] * (steps + 1)
    out[steps] = value[steps]
    for t in reversed(range(steps)):
        out[t] = reward[t] + gamma * cont[t + 1] * ((1 - lam) * value[t + 1] + lam * out[t + 1])
    return torch.stack(out[:steps])


# --------------------------------------------------------------------------- returns and weights


def test_lambda_return_three_steps_by_hand():
    # One trajectory, L = 3, γ = 0.9 folded into disc, λ = 0.5.
    reward = torch.tensor([[1.0], [2.0], [3.0]])
    value = torch.tensor([[10.0], [20.0], [30.0], [40.0]])
    cont = torch.tensor([[1.0], [1.0], [0.5], [0.0]])  # cont_{t+1} enters disc_t
    disc = 0.9 * cont[1:]
    # R_3 = 40
    # R_2 = 3 + 0.9·0·(...) = 3                       (cont_3 = 0: the episode ended at s_3)
    # R_1 = 2 + 0.9·0.5·(0.5·30 + 0.5·3) = 2 + 0.45·16.5 = 9.425
    # R_0 = 1 + 0.9·1·(0.5·20 + 0.5·9.425) = 1 + 0.9·14.7125 = 14.24125
    expected = torch.tensor([[14.24125], [9.425], [3.0]])
    torch.testing.assert_close(lambda_return(reward, value, disc, 0.5), expected)
    # λ = 1: discounted rewards + bootstrap; λ = 0: one-step TD targets.
    torch.testing.assert_close(lambda_return(reward, value, disc, 1.0),
                               torch.tensor([[1 + 0.9 * (2 + 0.45 * 3)], [2 + 0.45 * 3], [3.0]]))
    torch.testing.assert_close(lambda_return(reward, value, disc, 0.0),
                               torch.tensor([[1 + 0.9 * 20], [2 + 0.45 * 30], [3.0]]))


# --------------------------------------------------------------------------- critic


def make_critic(config=None, seed=0):
    torch.manual_seed(seed)
    return VFunction("extr", IN, ["deter"], config or make_config())


def set_constant_output(mlp, raw):
    with torch.no_grad():
        mlp.head.out.weight.zero_()
        mlp.head.out.bias.fill_(raw)


def test_return_and_baseline_use_the_slow_net_and_next_continuation():
    critic = make_critic()
    set_constant_output(critic.target_net, symlog(torch.tensor(2.0)).item())  # slow value 2 everywhere
    traj = toy_traj()
    ret, base = critic.return_and_baseline(traj)
    value = torch.full((L + 1, N), 2.0)
    torch.testing.assert_close(base, value[:-1])
    torch.testing.assert_close(ret, hand_lambda_return(traj["reward_extr"], value, traj["cont"]))
    # Without slow targets the online net scores.
    fast = make_critic(make_config(slow_target=False))
    ret_fast, base_fast = fast.return_and_baseline(traj)
    online = fast.net(traj["deter"]).mean
    torch.testing.assert_close(base_fast, online[:-1])
    torch.testing.assert_close(ret_fast, hand_lambda_return(traj["reward_extr"], online, traj["cont"]))


def test_critic_regresses_symlog_return_weighted():
    critic = make_critic()
    set_constant_output(critic.target_net, symlog(torch.tensor(-3.0)).item())
    traj = toy_traj(seed=1)
    traj["weight"] = torch.rand(L + 1, N)  # distinct weights per step
    before = copy.deepcopy(critic.net)
    metrics, targets = critic.train_step(traj)
    ret = hand_lambda_return(traj["reward_extr"], torch.full((L + 1, N), -3.0), traj["cont"])
    pred = before(traj["deter"][:-1]).pred  # raw output = prediction in symlog space
    expected = (traj["weight"][:-1] * (pred - symlog(ret)) ** 2).mean()
    torch.testing.assert_close(metrics["critic_loss"], expected)
    torch.testing.assert_close(metrics["imag_return_mean"], ret.mean())
    torch.testing.assert_close(metrics["imag_reward_mean"], traj["reward_extr"].mean())
    assert targets is None  # the first update copies to the slow net: its targets are stale for the actor
    # The gradient is the one of that loss, w.r.t. the online net only.
    grads = torch.autograd.grad(expected, list(before.parameters()))
    for param, grad in zip(critic.net.parameters(), grads):
        torch.testing.assert_close(param.grad, grad)
    assert all(not p.requires_grad and p.grad is None for p in critic.target_net.parameters())
    assert {id(p) for p in critic.opt.params} == {id(p) for p in critic.net.parameters()}


def test_the_critic_regresses_a_stop_gradient_return_without_a_slow_target():
    """Eq. 11 as algorithm.md §7.1 writes it: the critic regresses symlog(sg(R_t)). With `slow_target: false`
    the returns come from the online net itself; its gradient must still be the one towards fixed targets."""
    critic = make_critic(make_config(slow_target=False))
    traj = toy_traj(seed=8)
    before = copy.deepcopy(critic.net)
    critic.train_step(traj)
    with torch.no_grad():
        ret = hand_lambda_return(traj["reward_extr"], before(traj["deter"]).mean, traj["cont"])
    pred = before(traj["deter"][:-1]).pred
    expected = (traj["weight"][:-1] * (pred - symlog(ret)) ** 2).mean()
    grads = torch.autograd.grad(expected, list(before.parameters()))
    for param, grad in zip(critic.net.parameters(), grads):
        torch.testing.assert_close(param.grad, grad)


def test_slow_critic_copy_schedule():
    critic = make_critic()
    traj = toy_traj(seed=2)

    def same():
        return all(torch.equal(a, b) for a, b in zip(critic.net.parameters(), critic.target_net.parameters()))

    assert critic.updates == -1
    copies, stale = [], []
    for update in range(1, 203):
        _, targets = critic.train_step(traj)
        if same():
            copies.append(update)
        if targets is None:
            stale.append(update)
    # Copies right after critic updates 1, 101 and 201 (hard copy, fraction 1.0); different in between.
    assert copies == stale == [1, 101, 201]
    assert critic.updates == 2  # counter reset at update 201, then +1 per update
    # Without slow targets the online net scores and changes at every step: never reused by the actor.
    fast = make_critic(make_config(slow_target=False))
    assert all(fast.train_step(traj)[1] is None for _ in range(3))


def test_slow_critic_counter_round_trips_and_loads_the_older_buffer():
    critic = make_critic()
    for _ in range(3):
        critic.train_step(toy_traj(seed=2))
    state = critic.state_dict()
    assert int(state["_extra_state"]) == 3
    restored = make_critic(seed=1)
    restored.load_state_dict(state)
    assert restored.updates == 3
    # Checkpoints of earlier versions hold the counter as a buffer `updates`.
    old = {k: v for k, v in state.items() if k != "_extra_state"}
    old["updates"] = torch.tensor(42)
    restored.load_state_dict(old)
    assert restored.updates == 42


# --------------------------------------------------------------------------- actor


def make_ac(act_shape=(3,), discrete=True, scales=None, grad="reinforce", config=None, seed=0):
    torch.manual_seed(seed)
    return ImagActorCritic(config or make_config(), in_dim=IN, inputs=["deter"], act_shape=act_shape,
                           discrete=discrete, scales=scales or {"extr": 1.0}, grad=grad)


@pytest.mark.parametrize("act_shape", [(3,), (4, 3)])
def test_reinforce_actor_gradient_matches_hand_formula(act_shape):
    scales = {"extr": 1.0, "expl": 0.5}
    ac = make_ac(act_shape, scales=scales)
    traj = toy_traj(act_shape, rewards=scales, seed=3)
    actor0 = copy.deepcopy(ac.actor)
    metrics = ac.update(traj)
    # Advantages by hand (first normaliser updates, so bias correction makes the statistics exact):
    # per critic the λ-return and the baseline from the slow net (copied after its first update),
    # both divided by the population std of the returns; weighted sum; then standardised.
    total = 0.0
    for name, scale in scales.items():
        value = ac.critics[name].target_net(traj["deter"]).mean.detach().double()
        ret = hand_lambda_return(traj[f"reward_{name}"].double(), value, traj["cont"].double())
        std = (ret.pow(2).mean() - ret.mean() ** 2).sqrt().clamp(min=0.01)
        total = total + scale * (ret - value[:-1]) / std
    adv = ((total - total.mean()) / (total.pow(2).mean() - total.mean() ** 2).sqrt()).float()
    torch.testing.assert_close(metrics["adv_mean"], torch.tensor(0.0), atol=1e-6, rtol=0)
    # The policy: logits -> 0.99·softmax + 0.01/n (unimix), independent over the leading action axes.
    n = act_shape[-1]
    x = traj["deter"][:-1]
    raw = actor0.head.out(actor0.layers(x.reshape(-1, IN))).reshape(L, N, *act_shape)
    probs = 0.99 * torch.softmax(raw, -1) + 0.01 / n
    logp = (traj["action"][:-1] * probs.log()).sum(-1)  # [L, N, *dims]
    ent = -(probs * probs.log()).sum(-1)
    if len(act_shape) == 1:  # flat discrete: one scalar scale on the total entropy, bounds [0, ln n]
        logp, ent_n = logp, ent / math.log(n)
        assert ac.actent.scale.shape == ()
    else:  # [4, 3]: 4 per-latent entropies, bounds [0, ln 3], 4 scales, summed over the latents
        logp, ent_n = logp.sum(-1), ent / math.log(n)
        assert ac.actent.scale.shape == (4,)
    # Near-uniform initial policy: normalised entropy > 0.55 -> every scale shrinks once to 1/1.1.
    torch.testing.assert_close(ac.actent.scale, torch.full(ac.actent.scale.shape, 1 / 1.1))
    ent_term = (ac.actent.scale * ent_n).reshape(L, N, -1).sum(-1)
    loss = (traj["weight"][:-1] * (-logp * adv - ent_term)).mean()
    torch.testing.assert_close(metrics["actor_loss"], loss)
    grads = torch.autograd.grad(loss, list(actor0.parameters()))
    for param, grad in zip(ac.actor.parameters(), grads):
        torch.testing.assert_close(param.grad, grad, rtol=1e-4, atol=1e-7)
    # Closed form for the output bias: d/dz_j of log p_a and of H, with p = 0.99·softmax(z) + 0.01/n.
    sm = torch.softmax(raw, -1).detach()
    p = probs.detach()
    dp = 0.99 * (torch.diag_embed(sm) - sm[..., :, None] * sm[..., None, :])  # dp_i/dz_j [..., i, j]
    dlogp = torch.einsum("...i,...ij->...j", traj["action"][:-1] / p, dp)
    dent = -torch.einsum("...i,...ij->...j", p.log() + 1, dp)
    w = traj["weight"][:-1].reshape(L, N, *([1] * len(act_shape)))
    a = adv.reshape(L, N, *([1] * len(act_shape)))
    scale = ac.actent.scale.reshape(*ac.actent.scale.shape, 1)
    dz = w * (-a * dlogp - scale * dent / math.log(n)) / (L * N)
    torch.testing.assert_close(ac.actor.head.out.bias.grad, dz.reshape(L * N, -1).sum(0), rtol=1e-4,
                               atol=1e-7)


def test_actor_loss_does_not_update_the_critic():
    scales = {"extr": 1.0, "expl": 0.1}
    ac = make_ac(scales=scales)
    critics_only = copy.deepcopy(ac)
    traj = toy_traj(rewards=scales, seed=4)
    ac.update(traj)
    for name, critic in critics_only.critics.items():
        critic.train_step(traj)
        for a, b in zip(critic.net.parameters(), ac.critics[name].net.parameters()):
            assert torch.equal(a, b)
        for a, b in zip(critic.target_net.parameters(), ac.critics[name].target_net.parameters()):
            assert torch.equal(a, b)
    assert ac.opt.steps == 1 and all(c.opt.steps == 1 for c in ac.critics.values())
    assert {id(p) for p in ac.opt.params} == {id(p) for p in ac.actor.parameters()}


def test_backprop_gradient_flows_through_the_trajectory():
    # Continuous actions, backprop: the objective is the normalised advantage itself, so the gradient
    # reaches the actor only through what the trajectory computed from its actions.
    config = make_config(**{"actent.min": 0.0, "actent.max": 0.0})  # no entropy term
    ac = make_ac((2,), discrete=False, grad="backprop", config=config)
    traj = toy_traj((2,), discrete=False, seed=5)
    # Make the toy states and rewards differentiable functions of the actions a_t = π(s_t) sample.
    actor_in = traj["deter"]
    action = ac.policy({"deter": actor_in}).rsample()
    traj["action"] = action
    traj["deter"] = torch.cat([actor_in[:1], actor_in[1:] + action[:-1].sum(-1, keepdim=True)], 0)
    traj["reward_extr"] = -(action[:-1] ** 2).sum(-1)
    ac.update(traj)
    norm = sum(p.grad.abs().sum() for p in ac.actor.parameters() if p.grad is not None)
    assert norm > 0
    # Detached: no path from the actions into the objective, no gradient.
    ac2 = make_ac((2,), discrete=False, grad="backprop", config=config)
    ac2.update({k: v.detach() for k, v in traj.items()})
    assert all(p.grad is None or not p.grad.any() for p in ac2.actor.parameters())


def test_backprop_updates_move_the_actions_towards_higher_reward():
    # The reward -|a|^2 of the actor's own (reparameterised) actions: 30 updates must shrink |a|^2 several
    # times over; an objective of the wrong sign drives the actions to the bounds instead (about 2.9 here).
    config = make_config(**{"actent.min": 0.0, "actent.max": 0.0, "actor_opt.lr": 1e-3})
    ac = make_ac((2,), discrete=False, grad="backprop", config=config)
    traj = toy_traj((2,), discrete=False, seed=5)

    def energy():
        with torch.no_grad():
            return float((ac.policy({"deter": traj["deter"]}).sample() ** 2).sum(-1).mean())

    before = energy()
    for _ in range(30):
        action = ac.policy({"deter": traj["deter"]}).rsample()
        ac.update({**traj, "action": action, "reward_extr": -(action[:-1] ** 2).sum(-1)})
    assert energy() < 0.4 * before, (before, energy())


def test_the_entropy_bonus_of_a_backprop_actor_reads_the_stop_gradient_state():
    """Eq. 12 as algorithm.md §7.2 writes it: the bonus is η·H[π(· | sg(s_t))]. A backprop worker's states depend
    on its own actions, and the bonus's gradient must still be the one at states held fixed."""
    config = make_config(**{"actent.impl": "fixed", "actent.scale": 1.0})  # the same η at both calls
    ac = make_ac((2,), discrete=False, grad="backprop", config=config)
    traj = toy_traj((2,), discrete=False, seed=7)
    action = ac.policy({"deter": traj["deter"]}).rsample()
    moved = traj["deter"][1:] + action[:-1].sum(-1, keepdim=True)  # s_{t+1} depends on a_t
    live = {**traj, "action": action, "deter": torch.cat([traj["deter"][:1], moved], 0)}
    fixed = {k: v.detach() for k, v in live.items()}
    no_advantage = torch.zeros(L, N)  # the loss is then the entropy bonus alone
    params = list(ac.actor.parameters())

    def grads(traj):  # the mean's layer gets no gradient from the entropy at fixed states: zeros
        found = torch.autograd.grad(ac._actor_loss(traj, no_advantage)[0], params, allow_unused=True)
        return [torch.zeros_like(p) if g is None else g for p, g in zip(params, found)]
    grads_live, grads_fixed = grads(live), grads(fixed)
    assert any(g.abs().sum() > 0 for g in grads_fixed)
    for live_grad, fixed_grad in zip(grads_live, grads_fixed):
        torch.testing.assert_close(live_grad, fixed_grad)


# --------------------------------------------------------------------------- entropy


@pytest.mark.parametrize("act_shape, discrete, perdim, scale_shape, bounds", [
    ((5,), True, True, (), (0.0, math.log(5))),                              # discrete worker: total entropy
    ((3,), False, True, (3,), (normal_entropy(0.03), normal_entropy(1.0))),  # continuous: per dim
    ((8, 8), True, True, (8,), (0.0, math.log(8))),                           # manager codes: per latent
    ((3,), False, False, (), (3 * normal_entropy(0.03), 3 * normal_entropy(1.0))),
    ((8, 8), True, False, (), (0.0, 8 * math.log(8))),
])
def test_entropy_scale_shapes_and_normalisation(act_shape, discrete, perdim, scale_shape, bounds):
    config = make_config(actent_perdim=perdim)
    ac = make_ac(act_shape, discrete, config=config, grad="reinforce")
    assert ac.actent.scale.shape == scale_shape
    assert torch.equal(ac.actent.scale, torch.ones(scale_shape))  # initial 1.0 (mult ignores `scale`)
    assert (ac.ent_lo, ac.ent_hi) == pytest.approx(bounds)
    traj = toy_traj(act_shape, discrete, seed=6)
    dist = ac.policy({"deter": traj["deter"][:-1]})
    ent = dist.entropy_per_dim() if ac.perdim else dist.entropy()
    ent_n = (ent - bounds[0]) / (bounds[1] - bounds[0])
    assert ent_n.min() >= 0 and ent_n.max() <= 1
    metrics = ac.update(traj)
    torch.testing.assert_close(metrics["actent_mean"], ent_n.mean())
    assert ac.actent.scale.shape == scale_shape
    # Per dimension: each scale moved by ×1.1 or ÷1.1 (or stayed) according to its own mean entropy.
    avg = ent_n.reshape(-1, *scale_shape).mean(0)
    expected = torch.where(avg < 0.5 / 1.1, 1.1, torch.where(avg > 0.55, 1 / 1.1, 1.0))
    torch.testing.assert_close(ac.actent.scale, expected.float())


def test_the_actor_distribution_must_fit_the_action_space():
    # One-hot samples are no continuous action and a Normal's are no discrete one: refused when built.
    with pytest.raises(ValueError, match="actor_dist_cont 'onehot'.*accepted: normal"):
        make_ac((3,), discrete=False, config=make_config(actor_dist_cont="onehot"))
    with pytest.raises(ValueError, match="actor_dist_disc 'normal'.*accepted: onehot"):
        make_ac((3,), discrete=True, config=make_config(actor_dist_disc="normal"))


@pytest.mark.parametrize("act_shape, discrete, overrides", [
    ((3,), False, {"actor.minstd": 0.5, "actor.maxstd": 0.5}),  # (ent − lo)/(hi − lo) = 0/0: a NaN actor loss
    ((3,), False, {"actor.minstd": 1.0, "actor.maxstd": 0.5}),  # hi < lo: the bonus would shrink the entropy
    ((1,), True, {}),                                           # one action: ln 1 = 0 = lo
    ((8, 1), True, {}),                                         # skills of one class
])
def test_entropy_normalisation_needs_bounds_apart(act_shape, discrete, overrides):
    with pytest.raises(ValueError, match="actent_norm"):
        make_ac(act_shape, discrete, config=make_config(**overrides))
    # Without the normalisation the entropy needs no bounds: the update is finite.
    ac = make_ac(act_shape, discrete, config=make_config(actent_norm=False, **overrides))
    metrics = ac.update(toy_traj(act_shape, discrete))
    assert torch.isfinite(metrics["actor_loss"]) and metrics["actor_grad_overflow"] == 0


def test_inputs_are_flattened_to_the_rank_of_deter_in_any_order():
    # worker_inputs may list stoch [.., S, C] first or alone; it is flattened as when it follows deter.
    traj = toy_traj()
    traj["stoch"] = F.one_hot(torch.randint(0, 3, (L + 1, N, 2)), 3).float()
    config = make_config()
    for keys in (["stoch", "deter"], ["stoch"]):
        in_dim = 6 + (IN if "deter" in keys else 0)
        torch.manual_seed(0)
        ac = ImagActorCritic(config, in_dim=in_dim, inputs=keys, act_shape=(3,), discrete=True,
                             scales={"extr": 1.0}, grad="reinforce")
        parts = {"stoch": traj["stoch"].reshape(L + 1, N, 6), "deter": traj["deter"]}
        flat = torch.cat([parts[k] for k in keys], -1)
        torch.testing.assert_close(ac.policy(traj).logits, ac.actor(flat).logits)
        critic = ac.critics["extr"]
        torch.testing.assert_close(critic.return_and_baseline(traj)[1], critic.target_net(flat[:-1]).mean)
        assert torch.isfinite(ac.update(traj)["actor_loss"])


def test_unknown_gradient_and_empty_scales_are_rejected():
    with pytest.raises(ValueError, match="reinforce, backprop"):
        make_ac(grad="dynamics")
    with pytest.raises(ValueError, match="non-zero reward scale"):
        make_ac(scales={"extr": 0.0})


def test_symexp_of_critic_output_is_the_value():
    critic = make_critic()
    set_constant_output(critic.net, 1.5)
    torch.testing.assert_close(critic.net(torch.zeros(2, IN)).mean, symexp(torch.full((2,), 1.5)))
