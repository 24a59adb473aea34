"""Output distributions of every network head (docs/algorithm.md §1.1).

All distribution parameters, log-probabilities and entropies are float32, whatever the compute dtype of
the network that produced them (algorithm.md §1.7). Layouts: a distribution over an event of shape `E` built
from parameters `[..., *E]` has batch shape `[...]`; `log_prob` and `entropy` return `[...]`.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.distributions import Bernoulli, Independent, Normal

DIST_NAMES = ("mse", "symlog", "binary", "onehot", "normal")


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x)·ln(1 + |x|)."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """sign(x)·(e^|x| − 1), the inverse of `symlog`."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


def _sum_event(x: torch.Tensor, event_dims: int) -> torch.Tensor:
    """Sums the last `event_dims` axes of `x` (none when 0)."""
    return x.sum(dim=tuple(range(-event_dims, 0))) if event_dims > 0 else x


def _independent(base, event_dims: int):
    return Independent(base, event_dims, validate_args=False) if event_dims > 0 else base


def one_hot_at(index: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Float32 one-hot shaped like `like` [..., n] with its 1 at `index` [..., 1].

    A scatter, so nothing syncs with the host (F.one_hot checks the largest index there)."""
    return torch.zeros_like(like, dtype=torch.float32).scatter_(-1, index, 1.0)


def mode_onehot(logits: torch.Tensor) -> torch.Tensor:
    """One-hot argmax [..., n] of `logits` [..., n] (no gradient)."""
    return one_hot_at(logits.argmax(-1, keepdim=True), logits)


def unimix_probs(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    """(1 − u)·softmax(logits) + u/n over the last axis (unimix); the softmax when u = 0."""
    probs = torch.softmax(logits, -1)
    return (1.0 - unimix) * probs + unimix / logits.shape[-1] if unimix > 0.0 else probs


def sample_onehot(probs: torch.Tensor) -> torch.Tensor:
    """One-hot samples [..., n] of categoricals with `probs` [..., n], by inverse CDF.

    One uniform number per categorical (multinomial draws one per class, and its random numbers
    cost more than the rest of the sampling).
    """
    with torch.no_grad():
        uniform = torch.rand(*probs.shape[:-1], 1, device=probs.device)  # in [0, 1)
        # The first class whose cumulative probability exceeds u: `<=` so that u = 0 skips leading zeros.
        index = (probs.cumsum(-1) <= uniform).sum(-1, keepdim=True).clamp(max=probs.shape[-1] - 1)
        return one_hot_at(index, probs)


def straight_through_onehot(probs: torch.Tensor) -> torch.Tensor:
    """Straight-through sample (algorithm.md §1.1): value exactly one-hot, gradient w.r.t. `probs` the identity."""
    return sample_onehot(probs.detach()) + (probs - probs.detach())


class OneHotDist:
    """Categorical over the last axis of `logits [..., n]`, one-hot valued (`onehot`).

    With `event_dims=2` (logits `[..., S, n]`) the S categoricals are independent and `log_prob` / `entropy`
    sum over them. `unimix` mixes the softmax with the uniform: probs = (1 − u)·softmax + u/n.
    Written out rather than built on torch.distributions, whose argument checks and multinomial sampler
    cost host syncs and ~3% of a train step.
    """

    def __init__(self, logits: torch.Tensor, unimix: float = 0.0, event_dims: int = 1):
        if event_dims not in (1, 2):
            raise ValueError(f"OneHotDist event_dims must be 1 or 2, got {event_dims}")
        logits = logits.float()
        self.classes = logits.shape[-1]
        self.event_dims = event_dims
        if unimix > 0.0:
            self.probs = unimix_probs(logits, unimix)
            self.logits = torch.log(self.probs)
        else:
            # Clamped like torch's Categorical, so that 0·log 0 stays 0 for saturated logits.
            self.logits = torch.log_softmax(logits, -1).clamp(min=torch.finfo(torch.float32).min)
            self.probs = self.logits.exp()

    @property
    def mean(self) -> torch.Tensor:
        return self.probs

    def mode(self) -> torch.Tensor:
        """One-hot argmax [..., n] (no gradient)."""
        return mode_onehot(self.logits)

    def sample(self) -> torch.Tensor:
        return sample_onehot(self.probs.detach())

    def rsample(self) -> torch.Tensor:
        return straight_through_onehot(self.probs)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        return _sum_event((x.float() * self.logits).sum(-1), self.event_dims - 1)

    def entropy_per_dim(self) -> torch.Tensor:
        """Entropy of each categorical, not summed over the independent axis: [..., S] (or [...])."""
        return -(self.probs * self.logits).sum(-1)

    def entropy(self) -> torch.Tensor:
        return _sum_event(self.entropy_per_dim(), self.event_dims - 1)


def kl_onehot(post_logits: torch.Tensor, prior_logits: torch.Tensor, event_dims: int = 2) -> torch.Tensor:
    """KL(post ‖ prior) of independent categoricals given logits `[..., S, n]` (float32), summed over S.

    `event_dims` counts the class axis: 2 for `[..., S, n]` latents (RSSM, skills), 1 for `[..., n]`.
    Balancing (algorithm.md §1.5) is the caller's: detach one side before calling.
    """
    post = torch.log_softmax(post_logits.float(), -1)
    prior = torch.log_softmax(prior_logits.float(), -1)
    kl = (post.exp() * (post - prior)).sum(-1)
    return _sum_event(kl, event_dims - 1)


class MSEDist:
    """Deterministic "distribution" (`mse`): mode = mean = pred; log_prob = −Σ_event (pred − x)²."""

    def __init__(self, pred: torch.Tensor, event_dims: int = 0):
        self.pred = pred.float()
        self.event_dims = event_dims

    @property
    def mean(self) -> torch.Tensor:
        return self.pred

    def mode(self) -> torch.Tensor:
        return self.pred

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        return -_sum_event((self.pred - x.float()) ** 2, self.event_dims)


class SymlogDist:
    """MSE in symlog space (`symlog`): mode = mean = symexp(pred);
    log_prob(x) = −Σ_event (pred − symlog x)². No two-hot discretisation."""

    def __init__(self, pred: torch.Tensor, event_dims: int = 0):
        self.pred = pred.float()
        self.event_dims = event_dims

    @property
    def mean(self) -> torch.Tensor:
        return symexp(self.pred)

    def mode(self) -> torch.Tensor:
        return symexp(self.pred)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        return -_sum_event((self.pred - symlog(x.float())) ** 2, self.event_dims)


class _TorchBacked:
    """Delegates sampling, float32 log-probabilities and entropies to `self.dist`, a torch distribution
    (the `Independent` wrapper of `self.base` when there are event axes)."""

    dist: torch.distributions.Distribution
    base: torch.distributions.Distribution

    def sample(self) -> torch.Tensor:
        return self.dist.sample()

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        return self.dist.log_prob(x.float())

    def entropy(self) -> torch.Tensor:
        return self.dist.entropy()


class BernoulliDist(_TorchBacked):
    """Bernoulli with `logits [..., *E]` (`binary`), independent over the last `event_dims` axes."""

    def __init__(self, logits: torch.Tensor, event_dims: int = 0):
        self.base = Bernoulli(logits=logits.float(), validate_args=False)
        self.dist = _independent(self.base, event_dims)

    @property
    def mean(self) -> torch.Tensor:
        return self.base.probs

    def mode(self) -> torch.Tensor:
        return (self.base.probs > 0.5).float()


class NormalDist(_TorchBacked):
    """Bounded Gaussian policy (`normal`, algorithm.md §7.5), independent over the last axis `[..., A]`.

    mean = tanh(mean_raw), std = (maxstd − minstd)·σ(std_raw) + minstd. Samples are not squashed.
    """

    def __init__(self, mean_raw: torch.Tensor, std_raw: torch.Tensor, minstd: float = 0.1,
                 maxstd: float = 1.0, event_dims: int = 1):
        mean = torch.tanh(mean_raw.float())
        std = (maxstd - minstd) * torch.sigmoid(std_raw.float()) + minstd
        self.base = Normal(mean, std, validate_args=False)
        self.dist = _independent(self.base, event_dims)

    @property
    def mean(self) -> torch.Tensor:
        return self.base.mean

    @property
    def std(self) -> torch.Tensor:
        return self.base.stddev

    def mode(self) -> torch.Tensor:
        return self.base.mean

    def rsample(self) -> torch.Tensor:
        return self.dist.rsample()

    def entropy_per_dim(self) -> torch.Tensor:
        """Entropy of each action dimension: [..., A]."""
        return self.base.entropy()


def variance_scaling_(weight: torch.Tensor, scale: float) -> torch.Tensor:
    """Keras VarianceScaling(scale, fan_avg, uniform) on a Linear weight [out, in].

    U(±sqrt(3·scale / ((fan_in + fan_out)/2))); scale 0 gives a zero kernel.
    """
    fan_out, fan_in = weight.shape
    limit = math.sqrt(3.0 * scale / ((fan_in + fan_out) / 2.0))
    with torch.no_grad():
        return weight.uniform_(-limit, limit) if limit > 0 else weight.zero_()


def float32_linear(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """`layer(x)` computed in float32, also under autocast (whose bf16 keeps 8 significant bits)."""
    with torch.autocast(x.device.type, enabled=False):
        return layer(x.float())


class DistHead(nn.Module):
    """Output layer (algorithm.md §1.1): features [..., in_dim] -> distribution with event `shape`.

    A Linear with bias to prod(shape) outputs (VarianceScaling(outscale) kernel, zero bias), reshaped to
    `[..., *shape]`. It runs in float32 under autocast too, so values, logits and means are never rounded
    to bf16. `normal` adds a Glorot-initialised Linear for the std.
    """

    def __init__(self, in_dim: int, shape: tuple | int, dist: str, outscale: float = 1.0, unimix: float = 0.0,
                 minstd: float = 0.1, maxstd: float = 1.0):
        super().__init__()
        if dist not in DIST_NAMES:
            raise ValueError(f"unknown dist '{dist}'; known: {', '.join(DIST_NAMES)}")
        self.shape = (shape,) if isinstance(shape, int) else tuple(shape)
        if dist == "onehot" and len(self.shape) not in (1, 2):
            raise ValueError(f"onehot head needs shape (classes,) or (latents, classes), got {self.shape}")
        if dist == "normal" and len(self.shape) != 1:
            raise ValueError(f"normal head needs shape (actions,), got {self.shape}")
        self.dist, self.unimix, self.minstd, self.maxstd = dist, unimix, minstd, maxstd
        size = math.prod(self.shape)
        self.out = nn.Linear(in_dim, size)
        variance_scaling_(self.out.weight, outscale)
        nn.init.zeros_(self.out.bias)
        if dist == "normal":
            self.std_layer = nn.Linear(in_dim, size)
            nn.init.xavier_uniform_(self.std_layer.weight)
            nn.init.zeros_(self.std_layer.bias)

    def forward(self, x: torch.Tensor):
        lead = x.shape[:-1]
        out = float32_linear(self.out, x).reshape(*lead, *self.shape)
        event_dims = len(self.shape)
        if self.dist == "mse":
            return MSEDist(out, event_dims)
        if self.dist == "symlog":
            return SymlogDist(out, event_dims)
        if self.dist == "binary":
            return BernoulliDist(out, event_dims)
        if self.dist == "onehot":
            return OneHotDist(out, self.unimix, event_dims)
        std = float32_linear(self.std_layer, x).reshape(*lead, *self.shape)
        return NormalDist(out, std, self.minstd, self.maxstd)


def normal_entropy(std: float) -> float:
    """H(N(0, std)) = ½·ln(2πe·std²) in nats."""
    return 0.5 * math.log(2 * math.pi * math.e * std**2)


def entropy_bounds(dist: str, shape: tuple | int, minstd: float = 0.1, maxstd: float = 1.0,
                   perdim: bool = False) -> tuple[float, float]:
    """(lo, hi) for entropy normalisation ent_n = (ent − lo)/(hi − lo) (algorithm.md §7.4).

    onehot: total (0, prod(shape[:-1])·ln n); per categorical (0, ln n).
    normal: total (A·H(N(0, minstd)), A·H(N(0, maxstd))); per dimension without the factor A.
    """
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    if dist == "onehot":
        count = 1 if perdim else math.prod(shape[:-1])
        return 0.0, count * math.log(shape[-1])
    if dist == "normal":
        count = 1 if perdim else math.prod(shape)
        return count * normal_entropy(minstd), count * normal_entropy(maxstd)
    raise ValueError(f"entropy bounds exist for dist onehot or normal, not '{dist}'")
