"""Goal rewards: how well a state f reaches a goal g (paper eq. 8 and appendix C, docs/algorithm.md §5).

Every function takes the goals and states of an imagined trajectory,
`goal [L+1, N, D]` (the goal *active at* each step) and `deter [L+1, N, D]`, and
returns the reward for arriving at s_1 .. s_L, `[L, N]`, computed in float32
with the goal stop-gradiented. Most compare goal_t with deter_t; `diff` uses
the step before; the `enc*` variants also need the goal autoencoder and the
skills. Names are selected with `goal_reward`; the paper's names are aliases.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

EPS = 1e-12


def _norm(x: torch.Tensor) -> torch.Tensor:
    return x.norm(dim=-1, keepdim=True) + EPS


def cosine_max(g, f):
    # Eq. 8: (g·f) / max(|g|, |f|)^2 — 1 only at f = g, penalises over- and undershoot.
    scale = torch.maximum(_norm(g), _norm(f))
    return ((g / scale) * (f / scale)).sum(-1)


def dot(g, f):
    return (g * f).sum(-1)


def normed_inner(g, f):
    gnorm = _norm(g)
    return ((g / gnorm) * (f / gnorm)).sum(-1)


def neg_distance(g, f):
    return -(g - f).norm(dim=-1)  # the paper's L2Norm, the reference's `norm`


def squared(g, f):
    return -((g - f) ** 2).sum(-1)


def normed_squared(g, f):
    return -(((g - f) / _norm(g)) ** 2).mean(-1)


def direction(g, f):
    return ((g / _norm(g)) * f).sum(-1)


def cosine_lower(g, f):
    return ((g / _norm(g)) * (f / torch.maximum(_norm(g), _norm(f)))).sum(-1)


def cosine_frac(g, f):
    gnorm, fnorm = _norm(g), _norm(f)
    cos = ((g / gnorm) * (f / fnorm)).sum(-1)
    return cos * (torch.minimum(gnorm, fnorm) / torch.maximum(gnorm, fnorm)).squeeze(-1)


def epsilon(g, f):
    return ((g - f).mean(-1) < 1e-3).float()  # signed mean, as in the reference (algorithm.md §10)


# Rewards comparing goal_t and deter_t.
STEPWISE: dict[str, Callable] = {
    "cosine_max": cosine_max,
    "cosine_max_pos": lambda g, f: F.relu(cosine_max(g, f)),
    "dot": dot,
    "normed_inner": normed_inner,
    "normed_inner_clip": lambda g, f: normed_inner(g, f).clamp(-1, 1),
    "normed_inner_clip_pos": lambda g, f: normed_inner(g, f).clamp(0, 1),
    "norm": neg_distance,
    "squared": squared,
    "normed_squared": normed_squared,
    "dir": direction,
    "cosine_lower": cosine_lower,
    "cosine_lower_pos": lambda g, f: F.relu(cosine_lower(g, f)),
    "cosine_frac": cosine_frac,
    "cosine_frac_pos": lambda g, f: F.relu(cosine_frac(g, f)),
    "epsilon": epsilon,
}
# Rewards that need more of the trajectory or the goal autoencoder.
SKILL_REWARDS = ("enclogprob", "encprob", "enc_normed_cos", "enc_normed_squared")  # need the autoencoder's skills
SPECIAL = ("diff", *SKILL_REWARDS)
ALIASES = {"inner": "dot", "inner_normed": "normed_inner", "l2": "norm", "l2norm": "norm"}
NAMES = tuple(STEPWISE) + SPECIAL + tuple(ALIASES)


def resolve(name: str) -> str:
    name = ALIASES.get(name, name)
    if name not in STEPWISE and name not in SPECIAL:
        raise ValueError(f"unknown goal_reward '{name}'; known: {', '.join(NAMES)}")
    return name


def goal_reward(name: str, goal: torch.Tensor, deter: torch.Tensor, skill: torch.Tensor | None = None,
                autoencoder=None) -> torch.Tensor:
    """Reward for arriving at s_1..s_L: goal, deter [L+1, N, D] (skill [L+1, N, 8, 8]) -> [L, N]."""
    name = resolve(name)
    g, f = goal.detach().float(), deter.float()
    if name in STEPWISE:
        return STEPWISE[name](g[1:], f[1:])
    if name == "diff":
        prev = g[:-1]
        return ((prev / _norm(prev)) * (f[1:] - f[:-1])).sum(-1)
    if autoencoder is None or skill is None:
        raise ValueError(f"goal_reward '{name}' needs the goal autoencoder and the skills")
    dist = autoencoder.encode(g[1:])  # uses the goal, not the state (algorithm.md §5)
    code = skill[1:].float()
    if name == "enclogprob":
        return dist.log_prob(code)
    if name == "encprob":
        return dist.log_prob(code).exp()
    # Both the probabilities p [.., latents, classes] and the code z are divided by ‖p‖, the Frobenius norm
    # over latents × classes: p·z/‖p‖² (not a cosine: ‖z‖ is not divided out), −mean((p − z)²)/‖p‖².
    probs = dist.probs
    sqnorm = probs.square().sum((-2, -1))
    if name == "enc_normed_cos":
        return (probs * code).sum((-2, -1)) / sqnorm
    return -(probs - code).square().mean((-2, -1)) / sqnorm  # enc_normed_squared
