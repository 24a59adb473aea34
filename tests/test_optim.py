import copy

import numpy as np
import pytest
import torch
from torch import nn

from director.normalize import Normalize
from director.optim import AutoAdapt, Optimizer


class Toy(nn.Module):
    """A kernel, a bias, a LayerNorm (weight + bias) and a 1-D learned vector."""

    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(4, 3)
        self.norm = nn.LayerNorm(3, eps=1e-3)
        self.initial = nn.Parameter(torch.randn(3))

    def forward(self, x):
        return self.norm(self.linear(x) + self.initial)


def _loss(model, x):
    return (model(x) * torch.arange(3.0)).pow(2).sum() + model.initial.pow(3).sum()


def test_weight_decay_touches_kernels_only():
    torch.manual_seed(0)
    model = Toy()
    with torch.no_grad():
        model.norm.weight.uniform_(0.5, 1.5)
        model.norm.bias.uniform_(-1, 1)
    plain, decayed = copy.deepcopy(model), copy.deepcopy(model)
    lr, wd = 1e-3, 50.0
    opt_plain = Optimizer("model", plain, lr=lr, wd=0.0)
    opt_decay = Optimizer("model", decayed, lr=lr, wd=wd)
    x = torch.randn(8, 4)
    opt_plain.step(_loss(plain, x))
    opt_decay.step(_loss(decayed, x))
    for name in ["linear.bias", "norm.weight", "norm.bias", "initial"]:
        assert torch.equal(dict(plain.named_parameters())[name], dict(decayed.named_parameters())[name]), name
    # Decoupled decay before the Adam step: decayed = plain − wd·lr·w0 (Adam's step ignores w's value).
    w0 = model.linear.weight
    torch.testing.assert_close(decayed.linear.weight, plain.linear.weight - wd * lr * w0)
    assert not torch.equal(decayed.linear.weight, plain.linear.weight)


def test_one_adam_step_has_the_keras_epsilon():
    # Step 1 with lr 0.1, ε 1e-6: m = 0.1·g, v = 0.001·g², p ← p − lr·√0.001/0.1 · m/(√v + ε)
    # = p − 0.1·√0.001·g/(√0.001·|g| + ε). For g = 1e-4: 0.1·3.16228e-7/(3.16228e-6 + 1e-6) = 0.0759747;
    # torch's ε placement (m̂/(√v̂ + ε)) would step 0.0990099. Large gradients hardly see ε.
    param = nn.Parameter(torch.tensor([1.0, -2.0, 0.5]))
    grad = torch.tensor([1e-4, -2e-3, 0.5])
    opt = Optimizer("actor", [param], lr=0.1, eps=1e-6, clip=0.0)
    opt.step((param * grad).sum())
    expected = torch.tensor([0.9240253073, -1.9015565280, 0.4000063242])
    torch.testing.assert_close(param.detach(), expected, rtol=0, atol=2e-7)
    state = opt.opt.state[param]
    assert state["step"].item() == 1.0 and state["step"].device.type == "cpu"
    torch.testing.assert_close(state["exp_avg"], 0.1 * grad)
    torch.testing.assert_close(state["exp_avg_sq"], 0.001 * grad**2)


def _keras_adam_loop(model, batches, scales, lr, eps, clip, wd):
    """Hand-written reference: gradients from autograd, then the update in float64 numpy, step by step."""
    params = list(model.parameters())
    values = [p.detach().double().numpy().copy() for p in params]
    m = [np.zeros_like(v) for v in values]
    v = [np.zeros_like(x) for x in values]
    for t, (x, scale) in enumerate(zip(batches, scales), 1):
        with torch.no_grad():
            for p, value in zip(params, values):
                p.copy_(torch.from_numpy(value))
        grads = [g.double().numpy() for g in torch.autograd.grad(scale * _loss(model, x), params)]
        norm = np.sqrt(sum((g**2).sum() for g in grads))
        grads = [g * clip / max(norm, clip) for g in grads]
        for i, (value, g) in enumerate(zip(values, grads)):
            if value.ndim >= 2:
                value *= 1 - wd * lr
            m[i] = 0.9 * m[i] + 0.1 * g
            v[i] = 0.999 * v[i] + 0.001 * g**2
            value -= lr * np.sqrt(1 - 0.999**t) / (1 - 0.9**t) * m[i] / (np.sqrt(v[i]) + eps)
    return values


def test_adam_steps_match_a_hand_written_keras_loop():
    torch.manual_seed(1)
    model = Toy()
    reference = copy.deepcopy(model)
    # Small loss scales keep gradients near ε, large ones make the clip act on some steps.
    batches = [torch.randn(8, 4) for _ in range(6)]
    scales = (1e-6, 1e-2, 30.0, 1e-5, 1e-2, 0.1)
    opt = Optimizer("model", model, lr=1e-2, eps=1e-4, clip=5.0, wd=0.3)
    norms = [opt.step(scale * _loss(model, x))["model_grad_norm"].item() for x, scale in zip(batches, scales)]
    assert min(norms) < 1e-3 and sum(n > 5.0 for n in norms) == 2 and opt.steps == len(batches)
    expected = _keras_adam_loop(reference, batches, scales, lr=1e-2, eps=1e-4, clip=5.0, wd=0.3)
    for param, want in zip(model.parameters(), expected):
        torch.testing.assert_close(param.detach().double(), torch.from_numpy(want), rtol=1e-5, atol=1e-6)


def test_torch_adam_steps_elsewhere_when_gradients_are_near_epsilon():
    torch.manual_seed(1)
    ours, theirs = Toy(), Toy()
    theirs.load_state_dict(ours.state_dict())
    x = torch.randn(8, 4)
    Optimizer("model", ours, lr=1e-2, eps=1e-4, clip=0.0).step(1e-5 * _loss(ours, x))  # gradients of order ε
    torch_opt = torch.optim.Adam(theirs.parameters(), lr=1e-2, eps=1e-4)
    (1e-5 * _loss(theirs, x)).backward()
    torch_opt.step()
    gap = max((a - b).abs().max().item() for a, b in zip(ours.parameters(), theirs.parameters()))
    assert gap > 1e-3  # steps of at most lr = 1e-2: the two conventions differ by tens of percent


def test_clipping_caps_the_global_norm_and_reports_the_raw_norm():
    model = Toy()
    opt = Optimizer("actor", model, lr=1e-3, clip=0.5)
    loss = _loss(model, torch.randn(8, 4) * 100)
    raw = torch.sqrt(sum(g.pow(2).sum() for g in torch.autograd.grad(loss, list(model.parameters()),
                                                                    retain_graph=True)))
    assert raw > 0.5
    metrics = opt.step(loss)
    torch.testing.assert_close(metrics["actor_grad_norm"], raw)
    clipped = torch.sqrt(sum(p.grad.pow(2).sum() for p in model.parameters()))
    torch.testing.assert_close(clipped, torch.tensor(0.5), rtol=1e-4, atol=1e-5)
    assert set(metrics) == {"actor_loss", "actor_grad_norm", "actor_grad_overflow", "actor_grad_steps"}
    assert metrics["actor_grad_overflow"].item() == 0.0


def test_nonfinite_loss_or_gradient_skips_the_update_and_counts():
    model = Toy()
    opt = Optimizer("model", model, lr=1e-1, wd=1.0)
    before = copy.deepcopy(model.state_dict())
    metrics = opt.step(_loss(model, torch.randn(8, 4)) * float("nan"))
    assert metrics["model_grad_overflow"].item() == 1.0
    assert (opt.skipped, opt.steps) == (1, 0)
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key
    # A finite loss with an infinite gradient (d sqrt(w)/dw at w = 0).
    with torch.no_grad():
        model.initial[0] = 0.0
    before = copy.deepcopy(model.state_dict())
    opt.step(model.initial.abs().sqrt().sum())
    assert (opt.skipped, opt.steps) == (2, 0)
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key
    assert not opt.opt.state  # Adam moments untouched
    opt.step(_loss(model, torch.randn(8, 4)))
    assert (opt.skipped, opt.steps) == (0, 1)


def test_an_infinite_loss_with_finite_gradients_skips_the_update():
    """algorithm.md §1.6: a non-finite loss skips the whole update even where its gradients are finite
    (here an infinite constant term, whose gradient is zero)."""
    model = Toy()
    opt = Optimizer("model", model, lr=1e-1, wd=1.0)
    before = copy.deepcopy(model.state_dict())
    metrics = opt.step(_loss(model, torch.randn(8, 4)) + torch.tensor(float("inf")))
    assert torch.isfinite(metrics["model_grad_norm"]) and metrics["model_grad_overflow"].item() == 1.0
    assert (opt.skipped, opt.steps) == (1, 0) and not opt.opt.state
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_gradients_reach_only_the_optimizers_parameters():
    actor, world = nn.Linear(3, 2), nn.Linear(3, 3)
    opt = Optimizer("actor", actor, lr=1e-3)
    loss = actor(world(torch.randn(4, 3))).sum()
    opt.step(loss)
    assert world.weight.grad is None and actor.weight.grad is not None


def test_optimizer_rejects_bad_inputs():
    model = Toy()
    opt = Optimizer("model", [model.linear, model.norm, model.initial], lr=1e-3)
    assert len(opt.params) == 5
    with pytest.raises(ValueError, match="float32 scalar"):
        opt.step(_loss(model, torch.randn(2, 4)).double())
    with pytest.raises(ValueError, match="float32 scalar"):
        opt.step(model(torch.randn(2, 4)).sum(0))
    with pytest.raises(ValueError, match="known: kernel"):
        Optimizer("model", model, lr=1e-3, wd_pattern="bias")


def test_state_dict_round_trip_gives_identical_next_step():
    torch.manual_seed(2)
    model = Toy()
    opt = Optimizer("model", model, lr=1e-2, wd=1e-2)
    x = torch.randn(8, 4)
    for _ in range(3):
        opt.step(_loss(model, x))
    opt.step(_loss(model, x) * float("inf"))
    clone = Toy()
    clone.load_state_dict(model.state_dict())
    clone_opt = Optimizer("model", clone, lr=1e-2, wd=1e-2)
    clone_opt.load_state_dict(copy.deepcopy(opt.state_dict()))
    assert (clone_opt.steps, clone_opt.skipped) == (3, 1)
    opt.step(_loss(model, x))
    clone_opt.step(_loss(clone, x))
    for a, b in zip(model.parameters(), clone.parameters()):
        assert torch.equal(a, b)


def test_a_torch_adam_state_loads_and_keeps_its_moments():
    torch.manual_seed(5)
    old = Toy()
    torch_opt = torch.optim.Adam(old.parameters(), lr=0.5, eps=1e-6)  # what checkpoints held before
    x = torch.randn(8, 4)
    for _ in range(3):
        torch_opt.zero_grad()
        _loss(old, x).backward()
        torch_opt.step()
    model = Toy()
    model.load_state_dict(old.state_dict())
    opt = Optimizer("model", model, lr=1e-2, eps=1e-6, clip=0.0)
    opt.load_state_dict({"adam": torch_opt.state_dict(), "steps": 3, "skipped": 0, "scaler": None})
    assert opt.lr == 1e-2 and opt.opt.param_groups[0]["eps"] == 1e-6  # the config's, not the checkpoint's
    assert set(opt.opt.param_groups[0]) == {"params", "lr", "betas", "eps"}
    for param, old_param in zip(model.parameters(), old.parameters()):
        state, old_state = opt.opt.state[param], torch_opt.state[old_param]
        assert torch.equal(state["exp_avg"], old_state["exp_avg"])
        assert state["exp_avg"].data_ptr() != old_state["exp_avg"].data_ptr()
        assert state["step"].item() == 3.0
    # The next step is Keras step 4 from the loaded moments.
    before = [p.detach().clone() for p in model.parameters()]
    moments = [(torch_opt.state[p]["exp_avg"].clone(), torch_opt.state[p]["exp_avg_sq"].clone())
               for p in old.parameters()]
    grads = torch.autograd.grad(_loss(model, x), list(model.parameters()))
    opt.step(_loss(model, x))
    for param, start, grad, (m, v) in zip(model.parameters(), before, grads, moments):
        m, v = 0.9 * m + 0.1 * grad, 0.999 * v + 0.001 * grad**2
        want = start - 1e-2 * (1 - 0.999**4) ** 0.5 / (1 - 0.9**4) * m / (v.sqrt() + 1e-6)
        torch.testing.assert_close(param.detach(), want)


def test_another_optimizers_state_fails_with_a_clear_message():
    model = Toy()
    sgd = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    _loss(model, torch.randn(8, 4)).backward()
    sgd.step()
    opt = Optimizer("critic", model, lr=1e-3)
    with pytest.raises(ValueError, match="optimizer 'critic': .* not Adam's .* saved by another optimiser"):
        opt.load_state_dict({"adam": sgd.state_dict(), "steps": 1, "skipped": 0})
    other = Optimizer("critic", nn.Linear(4, 3), lr=1e-3)
    other.step(other.params[0].sum() + other.params[1].sum())
    with pytest.raises(ValueError, match="optimizer 'critic': "):
        opt.load_state_dict(other.state_dict())  # another parameter layout
    torch_adam = torch.optim.Adam(model.parameters())
    with pytest.raises(ValueError, match=r"optimizer 'critic': not a state of Optimizer.state_dict\(\) \(it lacks "
                                         r"'adam', 'steps', 'skipped'; got \['param_groups', 'state'\]\)"):
        opt.load_state_dict(torch_adam.state_dict())  # a bare torch state: the wrapped form is needed


def test_parameters_without_gradient_keep_their_moments_and_step_count():
    model = Toy()
    opt = Optimizer("model", model, lr=1e-2, wd=0.5)
    x = torch.randn(8, 4)
    opt.step(_loss(model, x))
    weight = model.linear.weight.detach().clone()
    opt.step(model.initial.sum())  # reaches only `initial`
    assert torch.equal(model.linear.weight, weight)  # neither the Adam step nor the decay
    assert opt.opt.state[model.linear.weight]["step"].item() == 1.0
    assert opt.opt.state[model.initial]["step"].item() == 2.0 and opt.steps == 2


def test_clip_zero_means_no_clipping():
    torch.manual_seed(3)
    model = Toy()
    opt = Optimizer("model", model, lr=1e-3, clip=0.0)
    metrics = opt.step(_loss(model, torch.randn(8, 4)) * 1e3)
    norm = torch.sqrt(sum(p.grad.pow(2).sum() for p in model.parameters()))
    assert metrics["model_grad_norm"] > 100 and torch.allclose(norm, metrics["model_grad_norm"])


# AutoAdapt (docs/algorithm.md §1.6) --------------------------------------------------------------------------------


def test_autoadapt_mult_update_rule():
    adapt = AutoAdapt((), target=2.0, min=1e-3, max=10.0)
    assert adapt.scale.item() == 1.0
    adapt(torch.full((5,), 2.3))  # above (1.1·2 = 2.2) -> ×1.1
    assert adapt.scale.item() == pytest.approx(1.1)
    adapt(torch.full((5,), 2.1))  # within [2/1.1, 2.2] -> unchanged
    assert adapt.scale.item() == pytest.approx(1.1)
    adapt(torch.full((5,), 1.8))  # below 2/1.1 = 1.818 -> ÷1.1
    assert adapt.scale.item() == pytest.approx(1.0)
    adapt(torch.full((5,), 100.0), update=False)
    assert adapt.scale.item() == pytest.approx(1.0)


def test_autoadapt_bounds_and_per_dim_shape():
    adapt = AutoAdapt((3,), target=1.0, min=0.8, max=1.2)
    reg = torch.tensor([[5.0, 1.0, 0.0], [5.0, 1.0, 0.0]])  # dims: above, within, below
    for _ in range(10):
        loss, metrics = adapt(reg)
    torch.testing.assert_close(adapt.scale, torch.tensor([1.2, 1.0, 0.8]))
    torch.testing.assert_close(loss, adapt.scale * reg)
    torch.testing.assert_close(metrics["mean"], reg.mean())
    torch.testing.assert_close(metrics["std"], reg.std(correction=0))
    torch.testing.assert_close(metrics["scale_mean"], adapt.scale.mean())
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        adapt(torch.zeros(2, 4))


def test_autoadapt_inverse_swaps_directions_and_negates_loss():
    adapt = AutoAdapt((), target=0.5, min=1e-5, max=100.0, inverse=True)
    reg = torch.full((4,), 0.2, requires_grad=True)  # entropy too small -> scale grows
    loss, _ = adapt(reg)
    assert adapt.scale.item() == pytest.approx(1.1)
    torch.testing.assert_close(loss, -1.1 * reg.detach())
    (grad,) = torch.autograd.grad(loss.sum(), reg)
    torch.testing.assert_close(grad, torch.full((4,), -1.1))  # the scale carries no gradient
    adapt(torch.full((4,), 0.9))
    adapt(torch.full((4,), 0.9))
    assert adapt.scale.item() == pytest.approx(1.1 / 1.1 / 1.1)


def test_autoadapt_prop_and_fixed():
    prop = AutoAdapt((), target=1.0, min=0.0, max=5.0, vel=0.5, impl="prop")
    prop(torch.tensor([3.0]))
    assert prop.scale.item() == pytest.approx(1.0 + 0.5 * 2.0)
    fixed = AutoAdapt((), target=1.0, impl="fixed", scale=3e-3)
    loss, _ = fixed(torch.tensor([100.0]))
    assert fixed.scale.item() == pytest.approx(3e-3) and loss.item() == pytest.approx(0.3)
    with pytest.raises(ValueError, match="known: mult, prop, fixed"):
        AutoAdapt(impl="adaptive")
    # An inverse `prop` scale moves against the regulariser: it shrinks above the target and grows below it.
    inverse = AutoAdapt((), target=1.0, min=0.0, max=5.0, vel=0.5, impl="prop", inverse=True)
    inverse(torch.tensor([2.0]))
    assert inverse.scale.item() == pytest.approx(1.0 - 0.5 * 1.0)
    inverse(torch.tensor([0.0]))
    assert inverse.scale.item() == pytest.approx(0.5 + 0.5 * 1.0)


def test_autoadapt_scale_is_a_buffer():
    adapt = AutoAdapt((2,), target=1.0)
    assert list(adapt.parameters()) == [] and "scale" in adapt.state_dict()


# Normalize (docs/algorithm.md §7.3) --------------------------------------------------------------------------------


def _hand_normalize(batches, decay, max_, impl):
    mean = sqs = 0.0
    out = []
    for step, x in enumerate(batches, 1):
        values = x.double().flatten().tolist()
        mean = decay * mean + (1 - decay) * sum(values) / len(values)
        sqs = decay * sqs + (1 - decay) * sum(v * v for v in values) / len(values)
        corr = 1 - decay**step
        mu, var = mean / corr, sqs / corr - (mean / corr) ** 2
        scale = 1 / max(var**0.5, 1 / max_)
        out.append((x.double() - (mu if impl == "mean_std" else 0.0)) * scale)
    return out


@pytest.mark.parametrize("impl, decay, max_", [("mean_std", 0.99, 1e8), ("std", 0.999, 1e2)])
def test_normalize_bias_correction_three_steps(impl, decay, max_):
    torch.manual_seed(3)
    batches = [torch.randn(4, 5) * 3 + 1, torch.randn(4, 5) * 0.5 - 2, torch.randn(4, 5) * 10]
    norm = Normalize(impl, decay=decay, max=max_)
    expected = _hand_normalize(batches, decay, max_, impl)
    for x, want in zip(batches, expected):
        got = norm(x)
        assert got.dtype == torch.float32
        torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5)
    assert norm.step.item() == 3 and norm.mean.dtype == torch.float64


def test_normalize_std_floor_and_update_flag():
    norm = Normalize("std", decay=0.999, max=100.0)
    constant = torch.full((10,), 0.5)
    torch.testing.assert_close(norm(constant), constant * 100.0)  # std 0 floored at 1/max
    state = {k: v.clone() for k, v in norm.state_dict().items()}
    norm(torch.randn(10), update=False)
    assert all(torch.equal(state[k], v) for k, v in norm.state_dict().items())


def test_normalize_off_tracks_statistics_and_passes_gradients():
    off = Normalize("off")
    x = torch.randn(6)
    assert torch.equal(off(x), x) and off.step.item() == 1
    norm = Normalize("mean_std")
    torch.testing.assert_close(norm(x, update=False), x)  # identity before the first update
    x = torch.randn(6, requires_grad=True)
    out = norm(x)
    (grad,) = torch.autograd.grad(out.sum(), x)
    _, scale = norm.stats()
    torch.testing.assert_close(grad, torch.full((6,), scale.item(), dtype=torch.float32))
    with pytest.raises(ValueError, match="known: mean_std, std, off"):
        Normalize("minmax")
