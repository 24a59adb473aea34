"""Imagination actor-critic (paper eqs. 9-12, docs/algorithm.md §7): critics with slow targets, λ-returns,
normalisers, entropy.

Trajectories are time-major dicts: states `deter [L+1, N, D]`, `stoch [L+1, N, S, C]`
(plus `goal` for the worker), `action [L+1, N, ...]` (the action taken at each state),
`cont [L+1, N]`, `weight [L+1, N]` and one `reward_<name> [L, N]` per reward, where
`reward_<name>[t]` is the reward for the transition s_t -> s_{t+1}.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from director import nets
from director.dists import entropy_bounds
from director.normalize import Normalize
from director.optim import AutoAdapt, Optimizer

ACTOR_DISTS = {True: "onehot", False: "normal"}  # the actor's distribution for discrete / continuous actions


def network_inputs(values: dict[str, torch.Tensor], keys: list[str]) -> torch.Tensor:
    """The actor's and critics' inputs: `values[k]` for k in `keys` concatenated to [..., D], each flattened to
    the rank of the state's `deter` (so `stoch [..., S, C]` may come first, or alone)."""
    return nets.concat_inputs(values, keys, ref="deter")


def lambda_return(reward: torch.Tensor, value: torch.Tensor, disc: torch.Tensor, lam: float) -> torch.Tensor:
    """λ-returns (eq. 10, algorithm.md §7.1): reward, disc [L, N], value [L+1, N] -> R [L, N].

    R_L = v_L;  R_t = r_t + disc_t·((1 − λ)·v_{t+1} + λ·R_{t+1}),  disc_t = γ·cont_{t+1}.
    """
    returns = []
    last = value[-1]
    for t in reversed(range(reward.shape[0])):
        last = reward[t] + disc[t] * ((1 - lam) * value[t + 1] + lam * last)
        returns.append(last)
    return torch.stack(returns[::-1])


class VFunction(nn.Module):
    """A state-value critic for one reward, with a slow target network (eq. 11, algorithm.md §7.1).

    The slow-target counter is a Python int (kept in the module's extra state), so deciding
    whether a copy is due needs no device sync (a due copy checks the weights are finite: one sync).
    """

    def __init__(self, name: str, in_dim: int, inputs: list[str], config):
        super().__init__()
        c = config.critic
        self.name, self.inputs = name, list(inputs)
        self.net = nets.MLP(in_dim, (), c.layers, c.units, c.act, c.norm, c.dist, c.outscale, float32=True)
        self.target_net = copy.deepcopy(self.net).requires_grad_(False)
        self.use_slow = config.slow_target
        self.slow_every = config.slow_target_update
        self.slow_fraction = config.slow_target_fraction
        self.discount, self.lam = config.discount, config.return_lambda
        o = config.critic_opt
        self.opt = Optimizer("critic", self.net, o.lr, o.eps, o.clip, o.wd, o.wd_pattern)
        self.updates = -1  # critic updates since the last copy to the target; -1 before the first
        self.slow_skipped = 0  # copies refused because the critic held a non-finite weight

    def get_extra_state(self) -> torch.Tensor:
        return torch.tensor(self.updates, dtype=torch.int64)

    def set_extra_state(self, state: torch.Tensor) -> None:
        self.updates = int(state)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Earlier versions kept the counter in a buffer named `updates`.
        if prefix + "updates" in state_dict:
            state_dict[prefix + "_extra_state"] = state_dict.pop(prefix + "updates")
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _value(self, inputs: torch.Tensor, slow: bool) -> torch.Tensor:
        net = self.target_net if (slow and self.use_slow) else self.net
        return net(inputs).mean

    def return_and_baseline(self, traj: dict, inputs: torch.Tensor | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """(λ-returns R [L, N], baseline v [L, N]), both from the slow target network.

        `inputs` is `network_inputs(traj, self.inputs)` [L+1, N, D], if the caller already has it.
        """
        inputs = network_inputs(traj, self.inputs) if inputs is None else inputs
        value = self._value(inputs, slow=True)  # [L+1, N], symexp'd
        reward = traj[f"reward_{self.name}"]
        disc = self.discount * traj["cont"][1:]
        return lambda_return(reward, value, disc, self.lam), value[:-1]

    def train_step(self, traj: dict, inputs: torch.Tensor | None = None
                   ) -> tuple[dict[str, torch.Tensor], tuple | None]:
        """Regress symlog(sg(R_t)) weighted by sg(weight_t); then maybe copy to the target.

        Returns the metrics and the (return, baseline) it regressed on, or None for the latter
        when the net that scores was just changed (they are then stale for the actor): the slow net
        at a copy, or, without slow targets, the online net at every step. `inputs` as for
        `return_and_baseline`.
        """
        traj = {k: v.detach() for k, v in traj.items()}
        inputs = (network_inputs(traj, self.inputs) if inputs is None else inputs).detach()
        ret, base = self.return_and_baseline(traj, inputs)
        dist = self.net(inputs[:-1])
        # sg(R): without a slow target the returns come from this very net and would carry its gradient.
        loss = -(dist.log_prob(ret.detach()) * traj["weight"][:-1]).mean()
        metrics = self.opt.step(loss)
        copied = self._update_slow()
        reward = traj[f"reward_{self.name}"]
        metrics.update({
            "imag_reward_mean": reward.mean(), "imag_reward_std": reward.std(),
            "imag_critic_mean": dist.mean.detach().mean(), "imag_critic_std": dist.mean.detach().std(),
            "imag_return_mean": ret.mean(), "imag_return_std": ret.std(),
        })
        return metrics, None if (copied or not self.use_slow) else (ret, base)

    @torch.no_grad()
    def _update_slow(self) -> bool:
        """Copies at critic updates 1, 101, 201, ... (algorithm.md §7.1); returns whether it copied.

        A critic with a non-finite weight is not copied: the target keeps its weights, the copy
        stays due and is tried again at the next update, and `slow_skipped` counts the refusal.
        """
        due = bool(self.updates < 0 or self.updates >= self.slow_every)
        if due and not _all_finite(self.net.parameters()):
            self.slow_skipped += 1
            return False
        if due:
            for target, source in zip(self.target_net.parameters(), self.net.parameters()):
                target.lerp_(source, self.slow_fraction)
            self.updates = 0
        self.updates += 1
        return due


class ImagActorCritic(nn.Module):
    """An actor trained on imagined trajectories against several critics (eq. 12, algorithm.md §7.2).

    `act_shape` is the action's shape: (A,) for env actions, (8, 8) for the
    manager's skills. `discrete` picks the one-hot or the Normal actor; `grad`
    is 'reinforce' or 'backprop'.
    """

    def __init__(self, config, *, in_dim: int, inputs: list[str], act_shape: tuple, discrete: bool,
                 scales: dict[str, float], grad: str, actent_target: float | None = None):
        super().__init__()
        if grad not in ("reinforce", "backprop"):
            raise ValueError(f"unknown actor gradient '{grad}'; known: reinforce, backprop")
        self.inputs, self.grad, self.discrete = list(inputs), grad, discrete
        self.act_shape = tuple(act_shape)
        self.scales = {k: v for k, v in scales.items() if v}
        if not self.scales:
            raise ValueError(f"an actor-critic needs at least one non-zero reward scale, got {scales}")
        a = config.actor
        dist = config.actor_dist_disc if discrete else config.actor_dist_cont
        if dist != ACTOR_DISTS[discrete]:
            key = "actor_dist_disc" if discrete else "actor_dist_cont"
            raise ValueError(f"{key} '{dist}' is not accepted for {'discrete' if discrete else 'continuous'} "
                             f"actions; accepted: {ACTOR_DISTS[discrete]}")
        self.actor = nets.MLP(in_dim, self.act_shape, a.layers, a.units, a.act, a.norm, dist, a.outscale,
                              unimix=a.unimix, minstd=a.minstd, maxstd=a.maxstd)
        self.critics = nn.ModuleDict({k: VFunction(k, in_dim, inputs, config) for k in self.scales})
        self.retnorms = nn.ModuleDict({k: Normalize(**config.retnorm.to_dict()) for k in self.scales})
        self.scorenorms = nn.ModuleDict({k: Normalize(**config.scorenorm.to_dict()) for k in self.scales})
        self.advnorm = Normalize(**config.advnorm.to_dict())
        # Entropy (algorithm.md §7.4): per-dimension scales over the action shape without the class axis
        # for discrete actions, over the action dims for continuous ones.
        self.perdim = config.actent_perdim and (len(self.act_shape) > 1 if discrete else True)
        self.ent_shape = (self.act_shape[:-1] if discrete else self.act_shape) if self.perdim else ()
        self.actent_norm = config.actent_norm
        self.ent_lo, self.ent_hi = entropy_bounds(dist, self.act_shape, a.minstd, a.maxstd, perdim=self.perdim)
        if self.actent_norm and not self.ent_hi > self.ent_lo:  # (ent − lo)/(hi − lo) would be 0/0 or reversed
            needs = f"at least 2 classes, got the action shape {list(self.act_shape)}" if discrete else \
                f"actor.minstd < actor.maxstd, got {a.minstd} and {a.maxstd}"
            raise ValueError(f"actent_norm normalises the entropy between its bounds, which needs {needs}")
        e = config.actent
        target = e.target if actent_target is None else actent_target
        self.actent = AutoAdapt(self.ent_shape, target, e.min, e.max, e.vel, inverse=True, impl=e.impl,
                                scale=e.scale)
        o = config.actor_opt
        self.opt = Optimizer("actor", self.actor, o.lr, o.eps, o.clip, o.wd, o.wd_pattern)

    def policy(self, state: dict[str, torch.Tensor]):
        """The action distribution at `state` (inputs are stop-gradiented, algorithm.md §3 and §7.2)."""
        return self.actor(network_inputs({k: v.detach() for k, v in state.items()}, self.inputs))

    def update(self, traj: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        # The networks' inputs [L+1, N, D], concatenated once for the critics and the actor.
        inputs = network_inputs(traj, self.inputs)
        metrics, targets = {}, {}
        for name, critic in self.critics.items():
            critic_metrics, targets[name] = critic.train_step(traj, inputs)
            metrics.update({f"{name}_{k}": v for k, v in critic_metrics.items()})
        total = 0.0
        for name, critic in self.critics.items():
            # REINFORCE needs no gradient through the return: reuse the critic's while still valid.
            reuse = self.grad == "reinforce" and targets[name] is not None
            ret, base = targets[name] if reuse else critic.return_and_baseline(traj, inputs)
            ret_n = self.retnorms[name](ret)
            base_n = self.retnorms[name](base, update=False)
            score = self.scorenorms[name](ret_n - base_n)
            metrics.update(_stats(f"{name}_score", score))
            total = total + self.scales[name] * score
        adv = self.advnorm(total)  # weighted sum, then EMA mean/std (algorithm.md §7.2)
        metrics.update(_stats("adv", adv))
        loss, actor_metrics = self._actor_loss(traj, adv, inputs)
        metrics.update(actor_metrics)
        metrics.update(self.opt.step(loss))
        return metrics

    def _actor_loss(self, traj: dict, adv: torch.Tensor, inputs: torch.Tensor | None = None):
        inputs = network_inputs(traj, self.inputs) if inputs is None else inputs
        dist = self.actor(inputs[:-1].detach())  # the policy's inputs are stop-gradiented, as in `policy`
        if self.grad == "reinforce":
            objective = dist.log_prob(traj["action"][:-1].detach()) * adv.detach()
        else:
            objective = adv  # gradients flow through returns into the dynamics
        ent = dist.entropy_per_dim() if self.perdim else dist.entropy()
        ent_n = (ent - self.ent_lo) / (self.ent_hi - self.ent_lo) if self.actent_norm else ent
        ent_loss, ent_metrics = self.actent(ent_n)
        if self.perdim:
            ent_loss = ent_loss.reshape(*ent_loss.shape[:2], -1).sum(-1)
        loss = ((-objective + ent_loss) * traj["weight"][:-1].detach()).mean()
        metrics = {f"actent_{k}": v for k, v in ent_metrics.items()}
        metrics["actor_ent"] = dist.entropy().detach().mean()
        return loss.float(), metrics


def _all_finite(tensors) -> bool:
    """Whether every element of every tensor is finite (one host sync)."""
    return bool(torch.stack([torch.isfinite(t).all() for t in tensors]).all())


def _stats(name: str, x: torch.Tensor) -> dict[str, torch.Tensor]:
    x = x.detach()
    return {f"{name}_mean": x.mean(), f"{name}_std": x.std(), f"{name}_mag": x.abs().mean(),
            f"{name}_max": x.abs().max()}
