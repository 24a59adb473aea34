"""The goal autoencoder (paper eq. 4, docs/algorithm.md §2) and the exploration reward (eq. 6, §5)."""

import math

import pytest
import torch

from director import config as cfg
from director.dists import OneHotDist, symlog
from director.goal_autoencoder import GoalAutoencoder

D = 16


def make_ae(seed=0, **overrides):
    torch.manual_seed(seed)
    config = cfg.build(["pinpad", "debug"], overrides)
    return GoalAutoencoder(config, deter=D)


def goals(n=32, seed=1):
    return torch.tanh(torch.randn(n, D, generator=torch.Generator().manual_seed(seed)))


def test_kl_to_the_uniform_prior():
    ae = make_ae()
    assert ae.kl(OneHotDist(torch.zeros(1, 8, 8), event_dims=2)).item() == pytest.approx(0.0, abs=1e-6)
    onehot = torch.full((1, 8, 8), -1e4)
    onehot[..., 0] = 1e4
    assert ae.kl(OneHotDist(onehot, event_dims=2)).item() == pytest.approx(8 * math.log(8), rel=1e-5)
    logits = torch.randn(3, 8, 8)
    q = torch.softmax(logits, -1)
    by_hand = (q * q.log()).sum(-1).sum(-1) + 8 * math.log(8)  # Σ_latents (Σ_c q ln q + ln C)
    torch.testing.assert_close(ae.kl(OneHotDist(logits, event_dims=2)), by_hand)
    prior = ae.prior((3,))
    assert ae.kl(prior).tolist() == pytest.approx([0.0] * 3, abs=1e-6)
    sample = prior.sample()
    assert sample.shape == (3, 8, 8) and torch.equal(sample.sum(-1), torch.ones(3, 8))


@pytest.mark.parametrize("use_kl", [True, False])
def test_loss_is_the_summed_reconstruction_error_plus_beta_kl(use_kl):
    ae = make_ae(goal_kl=use_kl)
    g = goals()
    torch.manual_seed(7)
    loss, metrics = ae.loss(g)
    # The same straight-through sample, drawn again from the same random state.
    torch.manual_seed(7)
    dist = ae.encode(g)
    z = dist.rsample()
    rec = ((ae.dec(z.reshape(len(g), -1)).mode() - g) ** 2).sum(-1)
    kl = ae.kl(dist)
    # The adaptive β was moved by this call's KL (target 10 nats, first value 1, at most 1) before use.
    beta = ae.kl_adapt.scale
    expected = (rec + beta * kl).mean() if use_kl else rec.mean()
    torch.testing.assert_close(loss, expected)
    torch.testing.assert_close(metrics["goalrec_mean"], rec.mean())
    torch.testing.assert_close(metrics["goalkl_mean"], kl.mean())
    assert ("goalkl_scale_mean" in metrics) == use_kl
    step = 1 / 1.1 if kl.mean() < 10 / 1.1 else 1.0
    assert beta.item() == pytest.approx(step if use_kl else 1.0)


def test_loss_trains_through_the_skill_sample_but_not_into_the_goal():
    ae = make_ae()
    g = goals().requires_grad_(True)
    loss, _ = ae.loss(g)
    loss.backward()
    assert g.grad is None  # the goals are targets: sg(deter)
    assert ae.enc.head.out.weight.grad.abs().sum() > 0  # straight-through: the encoder learns from reconstruction
    assert ae.dec.head.out.weight.grad.abs().sum() > 0


def test_train_step_updates_the_encoder_and_decoder_only():
    import contextlib
    ae = make_ae()
    before = {n: p.detach().clone() for n, p in ae.named_parameters()}
    metrics = ae.train_step(goals(), contextlib.nullcontext)
    assert {id(p) for p in ae.opt.params} == {id(p) for p in [*ae.enc.parameters(), *ae.dec.parameters()]}
    changed = {n.split(".")[0] for n, p in ae.named_parameters() if not torch.equal(before[n], p)}
    assert changed == {"enc", "dec"}
    assert metrics["goal_grad_steps"] == 1


@pytest.mark.parametrize("impl", ["squared", "abs", "elbo_scaled", "elbo_unscaled"])
def test_exploration_reward_is_the_error_of_a_sampled_reconstruction(impl):
    ae = make_ae(adver_impl=impl)
    with torch.no_grad():
        ae.kl_adapt.scale.fill_(0.25)
    deter = goals(12).reshape(3, 4, D)  # any leading shape
    torch.manual_seed(3)
    reward = ae.expl_reward(deter)
    torch.manual_seed(3)
    dist = ae.encode(deter)
    error = ae.decode(dist.sample()) - deter
    expected = {
        "squared": (error ** 2).mean(-1),       # eq. 6, averaged over the D dimensions
        "abs": error.abs().mean(-1),
        "elbo_scaled": ae.kl(dist) + (error ** 2).sum(-1) / 0.25,
        "elbo_unscaled": ae.kl(dist) + (error ** 2).sum(-1),
    }[impl]
    assert reward.shape == (3, 4)
    torch.testing.assert_close(reward, expected)
    # Sampled, not the mode: another draw gives another reward.
    torch.manual_seed(4)
    assert not torch.equal(ae.expl_reward(deter), reward)


@pytest.mark.parametrize("impl", ["elbo_scaled", "elbo_unscaled"])
def test_the_elbo_exploration_rewards_use_the_decoders_likelihood(impl):
    # With a symlog decoder the likelihood is −Σ (out − symlog g)², as in the autoencoder's loss, and the
    # reconstruction errors compare symexp(out) with g.
    ae = make_ae(adver_impl=impl, **{"goal_decoder.dist": "symlog"})
    with torch.no_grad():
        ae.kl_adapt.scale.fill_(0.25)
    deter = goals(12).reshape(3, 4, D) * 3
    torch.manual_seed(3)
    reward = ae.expl_reward(deter)
    torch.manual_seed(3)
    dist = ae.encode(deter)
    out = ae.dec(dist.sample().reshape(3, 4, -1)).pred  # the decoder's raw output
    nll = ((out - symlog(deter)) ** 2).sum(-1)
    expected = ae.kl(dist) + (nll / 0.25 if impl == "elbo_scaled" else nll)
    torch.testing.assert_close(reward, expected)


def test_unknown_settings_are_rejected():
    with pytest.raises(ValueError, match="adver_impl"):
        make_ae(adver_impl="disagreement")
    with pytest.raises(ValueError, match="skill_shape"):
        make_ae(skill_shape=[64])
    with pytest.raises(ValueError, match="onehot"):
        make_ae(**{"goal_encoder.dist": "normal"})
    for dist in ("onehot", "binary"):  # the decoder reconstructs real deter states
        with pytest.raises(ValueError, match=f"goal_decoder.dist must be .* got '{dist}'"):
            make_ae(**{"goal_decoder.dist": dist})
    for dist in ("mse", "symlog", "normal"):
        assert make_ae(**{"goal_decoder.dist": dist}).decode(torch.zeros(2, 8, 8)).shape == (2, D)
