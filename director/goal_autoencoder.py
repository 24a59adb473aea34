"""Goal autoencoder: a VAE over the world model's deterministic states (paper eq. 4, docs/algorithm.md §2).

The encoder q(z | g) maps a deter vector g [..., D] to a skill z: `skill_shape` (8×8)
independent one-hot categoricals (straight-through samples, no unimix); the
decoder maps a flattened skill [..., 64] back to a deter vector (MSE, no tanh)
and does not see the current state. The prior is uniform. The manager picks
skills; the decoder turns them into goals; the reconstruction error of a state
is the exploration reward (eq. 6).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from director import nets
from director.dists import OneHotDist, kl_onehot
from director.optim import AutoAdapt, Optimizer

EXPL_REWARDS = ("squared", "abs", "elbo_scaled", "elbo_unscaled")


class GoalAutoencoder(nn.Module):
    def __init__(self, config, deter: int):
        super().__init__()
        e, d = config.goal_encoder, config.goal_decoder
        if e.dist != "onehot":
            raise ValueError(f"goal_encoder.dist must be onehot (discrete skills), got '{e.dist}'; "
                             "use the no_goal_ae preset for continuous goals")
        if d.dist in ("onehot", "binary"):  # goals are real vectors (deter states)
            raise ValueError(f"goal_decoder.dist must be a distribution over real vectors (mse, symlog or normal), "
                             f"got '{d.dist}'")
        self.skill_shape = tuple(config.skill_shape)
        if len(self.skill_shape) != 2:
            raise ValueError(f"skill_shape must be [latents, classes], got {list(self.skill_shape)}")
        self.deter = deter
        self.enc = nets.MLP(deter, self.skill_shape, e.layers, e.units, e.act, e.norm, "onehot", e.outscale,
                            unimix=e.unimix)
        self.dec = nets.MLP(math.prod(self.skill_shape), (deter,), d.layers, d.units, d.act, d.norm, d.dist,
                            d.outscale)
        k = config.goal_beta
        self.use_kl = config.goal_kl
        self.kl_adapt = AutoAdapt((), k.target, k.min, k.max, k.vel, impl=k.impl, scale=k.scale)
        if config.adver_impl not in EXPL_REWARDS:
            raise ValueError(f"unknown adver_impl '{config.adver_impl}'; known: {', '.join(EXPL_REWARDS)}")
        self.expl_impl = config.adver_impl
        o = config.goal_opt
        self.opt = Optimizer("goal", [self.enc, self.dec], o.lr, o.eps, o.clip, o.wd, o.wd_pattern)

    def encode(self, goal: torch.Tensor) -> OneHotDist:
        """q(z | g): goal [..., D] -> 8 independent 8-way categoricals."""
        return self.enc(goal.float())

    def decoder_dist(self, skill: torch.Tensor):
        """Skill [..., 8, 8] -> the decoder's distribution over goals [..., D]."""
        return self.dec(skill.reshape(*skill.shape[:-2], -1))

    def decode(self, skill: torch.Tensor) -> torch.Tensor:
        """Skill [..., 8, 8] -> goal [..., D] (the decoder's mode)."""
        return self.decoder_dist(skill).mode()

    def prior(self, shape: tuple) -> OneHotDist:
        """The uniform prior over skills, batch `shape`."""
        return OneHotDist(torch.zeros(*shape, *self.skill_shape, device=self.kl_adapt.scale.device), event_dims=2)

    def kl(self, dist: OneHotDist) -> torch.Tensor:
        """KL(q || uniform) = Σ_latents (Σ_c p ln p + ln C); 0 for uniform, L·ln C for one-hot."""
        return kl_onehot(dist.logits, torch.zeros_like(dist.logits))

    def loss(self, goal: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """VAE loss on goals [N, D] (eq. 4): mean(Σ_i (dec(z)_i − g_i)² + β·KL), z ~ q(z | g)."""
        goal = goal.detach().float()
        dist = self.encode(goal)
        rec = -self.decoder_dist(dist.rsample()).log_prob(goal)
        kl = self.kl(dist)
        metrics = {"goalrec_mean": rec.detach().mean(), "goalrec_std": rec.detach().std(),
                   "goalkl_mean": kl.detach().mean(), "goalkl_std": kl.detach().std()}
        loss = rec
        if self.use_kl:
            kl_term, kl_metrics = self.kl_adapt(kl)
            loss = loss + kl_term
            metrics.update({f"goalkl_{k}": v for k, v in kl_metrics.items() if k.startswith("scale")})
        return loss.mean(), metrics

    def train_step(self, goal: torch.Tensor, autocast) -> dict[str, torch.Tensor]:
        with autocast():
            loss, metrics = self.loss(goal)
        metrics.update(self.opt.step(loss.float()))
        return metrics

    def expl_reward(self, deter: torch.Tensor) -> torch.Tensor:
        """Exploration reward of states [..., D] (eq. 6, `adver`): error of their reconstruction
        through a *sampled* skill, averaged over the D dimensions (the VAE loss sums)."""
        deter = deter.float()
        dist = self.encode(deter)
        dec = self.decoder_dist(dist.sample())
        recon = dec.mode()
        if self.expl_impl == "squared":
            return ((recon - deter) ** 2).mean(-1)
        if self.expl_impl == "abs":
            return (recon - deter).abs().mean(-1)
        loglik = dec.log_prob(deter)  # the decoder's, as in the loss: −Σ_i (dec(z)_i − g_i)² for mse
        kl = self.kl(dist)
        if self.expl_impl == "elbo_scaled":
            return kl - loglik / self.kl_adapt.scale.clamp(min=1e-8)
        return kl - loglik  # elbo_unscaled
