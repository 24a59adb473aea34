import math

import pytest
import torch
from torch.distributions import Independent, OneHotCategorical, kl_divergence

from director import dists


def test_symlog_symexp_values_and_inverse():
    x = torch.tensor([-100.0, -1.0, 0.0, 0.5, 3.0, 1e4])
    torch.testing.assert_close(dists.symlog(x), torch.sign(x) * torch.log(1 + x.abs()))
    torch.testing.assert_close(dists.symexp(dists.symlog(x)), x)
    torch.testing.assert_close(dists.symlog(dists.symexp(x[:-1] / 10)), x[:-1] / 10)
    assert dists.symlog(torch.tensor(math.e - 1)).item() == pytest.approx(1.0)


@pytest.mark.parametrize("unimix", [0.0, 0.1])
def test_onehot_straight_through_forward_and_gradient(unimix):
    torch.manual_seed(0)
    logits = torch.randn(5, 3, 6, requires_grad=True)
    w = torch.randn(5, 3, 6)
    sample = dists.OneHotDist(logits, unimix=unimix, event_dims=2).rsample()
    # Forward value is exactly one-hot.
    assert sample.shape == (5, 3, 6)
    assert set(sample.detach().unique().tolist()) <= {0.0, 1.0}
    assert torch.all(sample.detach().sum(-1) == 1)
    (grad_sample,) = torch.autograd.grad((sample * w).sum(), logits)
    probs = (1 - unimix) * torch.softmax(logits, -1) + unimix / 6
    (grad_probs,) = torch.autograd.grad((probs * w).sum(), logits)
    torch.testing.assert_close(grad_sample, grad_probs)


def test_onehot_unimix_probs_mode_and_float32():
    logits = torch.tensor([[2.0, 0.0, -1.0, 5.0]], dtype=torch.bfloat16)
    dist = dists.OneHotDist(logits, unimix=0.2)
    expected = 0.8 * torch.softmax(logits.float(), -1) + 0.05
    torch.testing.assert_close(dist.probs, expected)
    assert dist.probs.dtype == torch.float32
    torch.testing.assert_close(dist.mode(), torch.tensor([[0.0, 0.0, 0.0, 1.0]]))
    torch.testing.assert_close(dist.log_prob(dist.mode()), expected[:, 3].log())


def test_onehot_entropy_per_dim_sums_to_entropy_and_matches_closed_form():
    logits = torch.randn(4, 8, 5)
    dist = dists.OneHotDist(logits, unimix=0.01, event_dims=2)
    per_dim = dist.entropy_per_dim()
    assert per_dim.shape == (4, 8) and dist.entropy().shape == (4,)
    torch.testing.assert_close(per_dim.sum(-1), dist.entropy())
    p = 0.99 * torch.softmax(logits, -1) + 0.01 / 5
    torch.testing.assert_close(per_dim, -(p * p.log()).sum(-1))


def test_onehot_log_prob_sums_over_independent_latents():
    logits = torch.randn(3, 4, 6)
    dist = dists.OneHotDist(logits, event_dims=2)
    sample = dist.sample()
    expected = (torch.log_softmax(logits, -1) * sample).sum((-1, -2))
    torch.testing.assert_close(dist.log_prob(sample), expected)


def test_onehot_rejects_bad_event_dims():
    with pytest.raises(ValueError, match="1 or 2"):
        dists.OneHotDist(torch.zeros(2, 3), event_dims=3)


def test_kl_helper_matches_torch_kl_divergence():
    post, prior = torch.randn(2, 7, 4, 5), torch.randn(2, 7, 4, 5) * 2
    kl = dists.kl_onehot(post, prior)
    reference = kl_divergence(Independent(OneHotCategorical(logits=post), 1),
                              Independent(OneHotCategorical(logits=prior), 1))
    assert kl.shape == (2, 7)
    torch.testing.assert_close(kl, reference)
    torch.testing.assert_close(dists.kl_onehot(post[..., 0, :], prior[..., 0, :], event_dims=1),
                               kl_divergence(OneHotCategorical(logits=post[..., 0, :]),
                                             OneHotCategorical(logits=prior[..., 0, :])))
    assert dists.kl_onehot(post.half(), prior.half()).dtype == torch.float32


def test_symlog_and_mse_log_prob_closed_forms():
    pred = torch.tensor([[0.5, -1.0], [2.0, 0.0]])
    x = torch.tensor([[1.0, -3.0], [0.0, 10.0]])
    symlog = dists.SymlogDist(pred, event_dims=1)
    torch.testing.assert_close(symlog.mode(), torch.sign(pred) * (torch.exp(pred.abs()) - 1))
    torch.testing.assert_close(symlog.mean, symlog.mode())
    expected = -((pred - torch.sign(x) * torch.log1p(x.abs())) ** 2).sum(-1)
    torch.testing.assert_close(symlog.log_prob(x), expected)
    scalar = dists.SymlogDist(pred, event_dims=0)
    assert scalar.log_prob(x).shape == (2, 2)
    mse = dists.MSEDist(pred, event_dims=2)
    assert mse.mode() is mse.mean
    torch.testing.assert_close(mse.log_prob(x), -((pred - x) ** 2).sum())


def test_bernoulli_dist():
    logits = torch.tensor([[-2.0, 0.3], [4.0, -0.1]])
    dist = dists.BernoulliDist(logits, event_dims=1)
    torch.testing.assert_close(dist.mean, torch.sigmoid(logits))
    torch.testing.assert_close(dist.mode(), torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
    x = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    p = torch.sigmoid(logits)
    expected = (x * p.log() + (1 - x) * (1 - p).log()).sum(-1)
    torch.testing.assert_close(dist.log_prob(x), expected)
    assert dists.BernoulliDist(logits).log_prob(x).shape == (2, 2)


def test_normal_dist_bounds_and_entropies():
    mean_raw = torch.tensor([[-50.0, 0.0, 0.7]])
    std_raw = torch.tensor([[-50.0, 0.0, 50.0]])
    dist = dists.NormalDist(mean_raw, std_raw, minstd=0.03, maxstd=1.0)
    torch.testing.assert_close(dist.mean, torch.tanh(mean_raw))
    torch.testing.assert_close(dist.mode(), torch.tanh(mean_raw))
    torch.testing.assert_close(dist.std, torch.tensor([[0.03, 0.03 + 0.97 * 0.5, 1.0]]))
    per_dim = dist.entropy_per_dim()
    assert per_dim.shape == (1, 3) and dist.entropy().shape == (1,)
    torch.testing.assert_close(per_dim.sum(-1), dist.entropy())
    torch.testing.assert_close(per_dim, 0.5 * torch.log(2 * math.pi * math.e * dist.std**2))
    x = torch.tensor([[0.1, 2.0, -3.0]])  # samples are not squashed: out-of-range values are valid
    expected = (-((x - dist.mean) ** 2) / (2 * dist.std**2) - dist.std.log() - 0.5 * math.log(2 * math.pi))
    torch.testing.assert_close(dist.log_prob(x), expected.sum(-1))


def test_normal_rsample_is_reparameterised():
    mean_raw = torch.zeros(1000, 2, requires_grad=True)
    std_raw = torch.zeros(1000, 2)
    sample = dists.NormalDist(mean_raw, std_raw, 0.1, 1.0).rsample()
    (grad,) = torch.autograd.grad(sample.sum(), mean_raw)
    torch.testing.assert_close(grad, torch.ones_like(grad))  # d tanh(m)/dm at 0


def test_disthead_outscale_init_bound_and_zero_kernel():
    head = dists.DistHead(200, (3,), "mse", outscale=0.1)
    limit = math.sqrt(3 * 0.1 / ((200 + 3) / 2))
    assert head.out.weight.abs().max() <= limit
    assert head.out.weight.abs().max() > 0.9 * limit
    assert torch.all(head.out.bias == 0)
    zero = dists.DistHead(20, (8, 8), "onehot", outscale=0.0)
    assert torch.all(zero.out.weight == 0)
    dist = zero(torch.randn(5, 20))
    torch.testing.assert_close(dist.probs, torch.full((5, 8, 8), 1 / 8))


def test_disthead_shapes_dtypes_and_errors():
    x = torch.randn(2, 3, 10)
    assert dists.DistHead(10, (), "symlog")(x).mode().shape == (2, 3)
    assert dists.DistHead(10, (), "binary")(x).mean.shape == (2, 3)
    normal = dists.DistHead(10, (4,), "normal", minstd=0.03, maxstd=1.0)
    glorot = math.sqrt(6 / (10 + 4))
    assert normal.std_layer.weight.abs().max() <= glorot and torch.all(normal.std_layer.bias == 0)
    dist = normal(x)
    assert dist.sample().shape == (2, 3, 4) and dist.std.min() >= 0.03 and dist.std.max() <= 1.0
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert dists.DistHead(10, (5,), "onehot")(x).logits.dtype == torch.float32
    with pytest.raises(ValueError, match="known: mse, symlog, binary, onehot, normal"):
        dists.DistHead(10, (4,), "gaussian")


def test_entropy_bounds():
    assert dists.entropy_bounds("onehot", (8, 8)) == (0.0, pytest.approx(8 * math.log(8)))
    assert dists.entropy_bounds("onehot", (8, 8), perdim=True) == (0.0, pytest.approx(math.log(8)))
    assert dists.entropy_bounds("onehot", (5,)) == (0.0, pytest.approx(math.log(5)))
    h = lambda std: 0.5 * math.log(2 * math.pi * math.e * std**2)
    lo, hi = dists.entropy_bounds("normal", (6,), minstd=0.03, maxstd=1.0)
    assert lo == pytest.approx(6 * h(0.03)) and hi == pytest.approx(6 * h(1.0))
    lo, hi = dists.entropy_bounds("normal", (6,), minstd=0.03, maxstd=1.0, perdim=True)
    assert lo == pytest.approx(h(0.03)) and hi == pytest.approx(1.4189385)
    # The bounds are the entropies of the extreme distributions.
    extreme = dists.NormalDist(torch.zeros(6), torch.full((6,), -100.0), 0.03, 1.0)
    assert extreme.entropy().item() == pytest.approx(6 * h(0.03), rel=1e-5)
    with pytest.raises(ValueError, match="onehot or normal"):
        dists.entropy_bounds("mse", (3,))


def test_sample_onehot_never_draws_a_class_of_probability_zero_at_the_ends_of_the_uniform(monkeypatch):
    probs = torch.tensor([[0.0, 0.5, 0.5, 0.0]]).expand(3, 4)
    ends = torch.tensor([[0.0], [0.5], [1.0 - 2.0 ** -24]])  # the least, a boundary, the greatest torch.rand gives
    monkeypatch.setattr(torch, "rand", lambda *shape, device=None: ends)
    assert dists.sample_onehot(probs).argmax(-1).tolist() == [1, 2, 2]


def test_sample_onehot_stays_in_range_when_the_cumulative_sum_rounds_below_the_uniform(monkeypatch):
    # Float32 probabilities may sum to a little less than the largest uniform torch.rand gives (1 − 2⁻²⁴):
    # no cumulative sum then exceeds u, and the index must still name the last class, not one past it.
    probs = torch.tensor([[0.5, 0.4999999]])
    assert probs.cumsum(-1)[0, -1] < 1.0 - 2.0**-24
    monkeypatch.setattr(torch, "rand", lambda *shape, device=None: torch.tensor([[1.0 - 2.0**-24]]))
    torch.testing.assert_close(dists.sample_onehot(probs), torch.tensor([[0.0, 1.0]]))


def test_normal_head_takes_its_mean_from_the_output_layer_and_its_std_from_the_std_layer():
    """algorithm.md §1.1 `normal`: mean tanh(x̂) of the output layer, std (max − min)·σ(ŝ) + min of the second."""
    head = dists.DistHead(3, (2,), "normal", minstd=0.1, maxstd=1.0)
    with torch.no_grad():
        head.out.weight.zero_()
        head.out.bias.copy_(torch.tensor([0.5, -1.0]))
        head.std_layer.weight.zero_()
        head.std_layer.bias.copy_(torch.tensor([0.0, 2.0]))
    dist = head(torch.randn(4, 3))
    torch.testing.assert_close(dist.mean, torch.tanh(torch.tensor([0.5, -1.0])).expand(4, 2))
    torch.testing.assert_close(dist.std, (0.9 * torch.sigmoid(torch.tensor([0.0, 2.0])) + 0.1).expand(4, 2))
