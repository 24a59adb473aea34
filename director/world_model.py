"""World model (paper eq. 2, docs/algorithm.md §1): encoder, RSSM, decoder, reward and continue heads, loss, report.

Batches are batch-major: observations `[B, T, ...]`, latent states are dicts
`{deter [B, T, D], stoch [B, T, S, C], logit [B, T, S, C]}`. The action stored
at index t is the one that produced observation t (zeros at `is_first`), so
`observe` feeds `action[t]` as the previous action together with `embed[t]`.

The file is longer than most: its parts are built, trained and reported as one model, and `imagine`
rolls any policy out in it.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import torch
from torch import nn

from director import nets
from director.dists import (
    MSEDist,
    OneHotDist,
    float32_linear,
    kl_onehot,
    mode_onehot,
    straight_through_onehot,
    unimix_probs,
)
from director.optim import AutoAdapt, Optimizer
from director.trajectory import cumulative_weight

State = dict[str, torch.Tensor]


def preprocess(batch: dict[str, Any], device: torch.device) -> dict[str, torch.Tensor]:
    """Numpy batch -> tensors on `device` (algorithm.md §1.2): uint8 images to [0, 1], the rest float32.

    `cont = 1 - is_terminal` is added; `log_*` keys are dropped.
    """
    out = {}
    for key, value in batch.items():
        if key.startswith("log_"):
            continue
        tensor = torch.as_tensor(np.asarray(value)).to(device, non_blocking=True)
        if tensor.dtype == torch.uint8 and tensor.ndim > 3:  # batched images [N, H, W, C] or [B, T, H, W, C]
            tensor = tensor.float() / 255.0
        else:
            tensor = tensor.float()
        out[key] = tensor
    out["cont"] = 1.0 - out["is_terminal"]
    return out


STEP_KEYS = ("reward", "is_first", "is_last", "is_terminal")  # what the driver adds to the env's observations


def select_keys(shapes: dict[str, tuple], cnn_pattern: str, mlp_pattern: str,
                mlp_ranks: tuple[int, ...]) -> tuple[list[str], list[str]]:
    """Keys for the CNN (rank 3) and the MLP (ranks in `mlp_ranks`) (algorithm.md §1.2).

    A pattern is a regex matched at the start of the key, or `auto`: every key of the observation
    space, so images go to the CNN and vectors to the MLP, without the driver's reward and flags.
    """
    def chosen(pattern: str, key: str) -> bool:
        return key not in STEP_KEYS if pattern == "auto" else re.match(pattern, key) is not None

    cnn = [k for k, s in shapes.items() if len(s) == 3 and chosen(cnn_pattern, k)]
    mlp = [k for k, s in shapes.items() if len(s) in mlp_ranks and chosen(mlp_pattern, k)]
    return cnn, mlp


class MultiEncoder(nn.Module):
    """Observations -> embedding: CNN over the image keys (stacked on channels) ++ MLP over vectors.

    docs/algorithm.md §1.4.
    """

    def __init__(self, shapes: dict[str, tuple], config):
        super().__init__()
        self.cnn_keys, self.mlp_keys = select_keys(shapes, config.cnn_keys, config.mlp_keys, (0, 1))
        if not self.cnn_keys and not self.mlp_keys:
            raise ValueError(f"the encoder's key patterns select no observation key of {sorted(shapes)} "
                             f"(cnn_keys '{config.cnn_keys}', mlp_keys '{config.mlp_keys}')")
        self.out_dim = 0
        if self.cnn_keys:
            size = shapes[self.cnn_keys[0]][:2]
            channels = sum(shapes[k][-1] for k in self.cnn_keys)
            self.cnn = nets.ConvEncoder(channels, config.cnn_depth, tuple(config.cnn_kernels), config.act,
                                        config.norm, size=size)
            self.out_dim += self.cnn.out_dim
        if self.mlp_keys:
            in_dim = sum(int(np.prod(shapes[k])) for k in self.mlp_keys)
            self.mlp = nets.MLP(in_dim, None, config.mlp_layers, config.mlp_units, config.act, config.norm)
            self.out_dim += self.mlp.out_dim

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        if self.cnn_keys:
            parts.append(self.cnn(torch.cat([obs[k] for k in self.cnn_keys], -1)))
        if self.mlp_keys:
            lead = obs["is_first"].shape
            vectors = [obs[k].reshape(*lead, -1) for k in self.mlp_keys]  # scalars get a trailing dim
            parts.append(self.mlp(torch.cat(vectors, -1)))
        return torch.cat(parts, -1)


class MultiDecoder(nn.Module):
    """Features -> a distribution per observation key: sigmoid CNN for images, MSE MLP heads for vectors.

    docs/algorithm.md §1.4.
    """

    def __init__(self, shapes: dict[str, tuple], feat_dim: int, config):
        super().__init__()
        shapes = {k: v for k, v in shapes.items() if k not in STEP_KEYS}
        self.cnn_keys, self.mlp_keys = select_keys(shapes, config.cnn_keys, config.mlp_keys, (1,))
        self.shapes = shapes
        if self.cnn_keys:
            size = shapes[self.cnn_keys[0]][:2]
            self.channels = [shapes[k][-1] for k in self.cnn_keys]
            self.cnn = nets.ConvDecoder(feat_dim, sum(self.channels), config.cnn_depth,
                                        tuple(config.cnn_kernels), config.act, config.norm, size=size)
        if self.mlp_keys:
            self.mlp = nets.MLP(feat_dim, None, config.mlp_layers, config.mlp_units, config.act, config.norm)
            self.heads = nn.ModuleDict({
                k: nets.DistHead(config.mlp_units, shapes[k], "mse", outscale=0.1) for k in self.mlp_keys})

    def forward(self, feat: torch.Tensor) -> dict[str, Any]:
        dists = {}
        if self.cnn_keys:
            mean = self.cnn(feat)  # [..., H, W, sum(C)] in [0, 1]
            for key, part in zip(self.cnn_keys, mean.split(self.channels, -1)):
                dists[key] = MSEDist(part, event_dims=3)  # summed squared error over H, W, C
        if self.mlp_keys:
            hidden = self.mlp(feat)
            for key in self.mlp_keys:
                dists[key] = self.heads[key](hidden)
        return dists


class RSSM(nn.Module):
    """Recurrent state-space model with discrete latents (algorithm.md §1.3)."""

    def __init__(self, deter: int, stoch: int, classes: int, units: int, act_dim: int, embed_dim: int,
                 act: str = "elu", norm: str = "layer", unimix: float = 0.0, initial: str = "learned2"):
        super().__init__()
        if initial not in ("learned2", "zeros"):
            raise ValueError(f"unknown rssm.initial '{initial}'; known: learned2, zeros")
        self.deter, self.stoch, self.classes, self.unimix = deter, stoch, classes, unimix
        self.img_in = nets.Dense(stoch * classes + act_dim, units, act, norm)
        self.gru = nets.NormGRUCell(units, deter, norm=norm != "none")
        self.img_out = nets.Dense(deter, units, act, norm)
        self.img_stats = nets.glorot_(nn.Linear(units, stoch * classes))
        self.obs_out = nets.Dense(deter + embed_dim, units, act, norm)
        self.obs_stats = nets.glorot_(nn.Linear(units, stoch * classes))
        self.initial = nn.Parameter(torch.zeros(deter), requires_grad=initial == "learned2")

    @property
    def feat_dim(self) -> int:
        return self.deter + self.stoch * self.classes

    def _dist(self, logit: torch.Tensor) -> OneHotDist:
        return OneHotDist(logit, self.unimix, event_dims=2)

    def _sample(self, logit: torch.Tensor, sample: bool = True) -> torch.Tensor:
        """Straight-through one-hot sample (or the mode) of logits [..., S, C] (algorithm.md §1.1).

        The same as `OneHotDist(logit, unimix).rsample()` without computing log-probabilities, which the
        RSSM's samples do not need (the KL works on the logits).
        """
        if not sample:
            return mode_onehot(logit)
        return straight_through_onehot(unimix_probs(logit, self.unimix))

    def _logit(self, layer: nn.Linear, hidden: torch.Tensor) -> torch.Tensor:
        return float32_linear(layer, hidden).reshape(*hidden.shape[:-1], self.stoch, self.classes)

    def get_stoch(self, deter: torch.Tensor) -> torch.Tensor:
        """The prior's mode one-hot for a deter vector (initial state, goal decoding)."""
        return self._sample(self._logit(self.img_stats, self.img_out(deter)), sample=False)

    def initial_state(self, batch: int | tuple) -> State:
        """learned2: deter = tanh(v), stoch = get_stoch(deter), logit = 0."""
        batch = (batch,) if isinstance(batch, int) else tuple(batch)
        deter = torch.tanh(self.initial).expand(*batch, self.deter)
        return {"deter": deter, "stoch": self.get_stoch(deter),
                "logit": torch.zeros(*batch, self.stoch, self.classes, device=deter.device)}

    def img_step(self, prev: State, action: torch.Tensor, sample: bool = True) -> State:
        """Prior step: (s_{t-1}, a_{t-1}) -> s_t."""
        stoch = prev["stoch"].reshape(*prev["stoch"].shape[:-2], -1)
        x = self.img_in(torch.cat([stoch, action.to(stoch.dtype)], -1))
        deter = self.gru(x, prev["deter"])
        logit = self._logit(self.img_stats, self.img_out(deter))
        return {"deter": deter, "stoch": self._sample(logit, sample), "logit": logit}

    def prior_logit(self, deter: torch.Tensor) -> torch.Tensor:
        """The prior's logits [..., S, C] at deter [..., D] (for the KL; any number of leading dims)."""
        return self._logit(self.img_stats, self.img_out(deter))

    def _project_inputs(self, action: torch.Tensor, embed: torch.Tensor, is_first: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """The parts of a posterior step that do not depend on the previous state, for any leading dims.

        img_in's Linear over concat(stoch, action) is split into a stoch part (per step) and an action
        part; obs_out's over concat(deter, embed) into a deter part and an embed part. The action and
        embed parts (with the biases) are computed here, for a whole sequence in one matmul each. The
        action is zero at `is_first`.
        """
        stoch_dim = self.stoch * self.classes
        action = action * _expand(1.0 - is_first.float(), action)
        action_in = self.img_in.partial(action, stoch_dim, stoch_dim + action.shape[-1], bias=True)
        embed_in = self.obs_out.partial(embed, self.deter, self.deter + embed.shape[-1], bias=True)
        return action_in, embed_in

    def _post_step(self, prev: State, init: State | None, is_first: torch.Tensor, action_in: torch.Tensor,
                   embed_in: torch.Tensor, sample: bool) -> State:
        """One posterior step from projected inputs; at `is_first` the previous state is `init`
        (None: no row starts an episode)."""
        deter, stoch = prev["deter"], prev["stoch"]
        if init is not None:
            keep = 1.0 - is_first.float()
            deter = deter * _expand(keep, deter) + init["deter"] * _expand(1.0 - keep, init["deter"])
            stoch = stoch * _expand(keep, stoch) + init["stoch"] * _expand(1.0 - keep, init["stoch"])
        stoch = stoch.reshape(*stoch.shape[:-2], -1)
        x = self.img_in.activate(self.img_in.partial(stoch.to(action_in.dtype), 0, stoch.shape[-1], False)
                                 + action_in)
        deter = self.gru(x, deter)
        hidden = self.obs_out.activate(self.obs_out.partial(deter, 0, self.deter, False) + embed_in)
        logit = self._logit(self.obs_stats, hidden)
        return {"deter": deter, "stoch": self._sample(logit, sample), "logit": logit}

    def obs_step(self, prev: State, action: torch.Tensor, embed: torch.Tensor,
                 is_first: torch.Tensor, sample: bool = True, init: State | None = None,
                 any_first: bool = True) -> State:
        """Posterior step (s_{t-1}, a_{t-1}, e_t) -> s_t; at `is_first` the previous state is the initial
        state and the action zero. The posterior's deter is the prior's: the GRU step from (s_{t-1}, a_{t-1}).

        `init` is the initial state for this batch, if the caller already has it; `any_first=False`
        tells that no row starts an episode, so the initial state is not needed (the policy knows it
        from the host's `is_first`).
        """
        if any_first and init is None:
            init = self.initial_state(is_first.shape)
        init = init if any_first else None
        action_in, embed_in = self._project_inputs(action, embed, is_first)
        return self._post_step(prev, init, is_first, action_in, embed_in, sample)

    def observe(self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor,
                state: State | None = None) -> tuple[State, State]:
        """Scan obs_step over T: embed [B, T, E], action [B, T, A], is_first [B, T] -> post, prior [B, T].

        The prior holds `deter` (the posterior's) and `logit`, computed after the scan for all steps at
        once; it is not sampled (nothing uses a prior sample of observed steps).
        """
        init = self.initial_state(embed.shape[0])  # the same for every step of the scan
        state = init if state is None else state
        action_in, embed_in = self._project_inputs(action, embed, is_first)
        posts = []
        for t in range(embed.shape[1]):
            state = self._post_step(state, init, is_first[:, t], action_in[:, t], embed_in[:, t], sample=True)
            posts.append(state)
        post = _stack(posts, 1)
        return post, {"deter": post["deter"], "logit": self.prior_logit(post["deter"])}

    def imagine(self, action: torch.Tensor, state: State) -> State:
        """Scan img_step over an open-loop action sequence [B, T, A] -> prior states [B, T]."""
        states = []
        for t in range(action.shape[1]):
            state = self.img_step(state, action[:, t])
            states.append(state)
        return _stack(states, 1)

    @staticmethod
    def features(state: State) -> torch.Tensor:
        """concat(deter, flatten(stoch)) [..., D + S·C]."""
        stoch = state["stoch"]
        return torch.cat([state["deter"], stoch.reshape(*stoch.shape[:-2], -1).to(state["deter"].dtype)], -1)


def _expand(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return mask.reshape(*mask.shape, *([1] * (like.ndim - mask.ndim))).to(like.dtype)


def _stack(states: list[State], dim: int) -> State:
    return {k: torch.stack([s[k] for s in states], dim) for k in states[0]}


def balance_stats(pred: torch.Tensor, target: torch.Tensor, loss: torch.Tensor, thres: float,
                  name: str) -> dict[str, torch.Tensor]:
    """Losses and accuracies on positive/negative targets; NaN when a class is absent."""
    pos, neg = (target > thres).float(), (target <= thres).float()
    correct = ((pred > thres) == (target > thres)).float()

    def masked_mean(x, mask):
        return (x * mask).sum() / mask.sum()  # NaN for an empty mask, as in the reference

    return {f"{name}_pos_loss": masked_mean(loss, pos), f"{name}_neg_loss": masked_mean(loss, neg),
            f"{name}_pos_acc": masked_mean(correct, pos), f"{name}_neg_acc": masked_mean(correct, neg),
            f"{name}_rate": pos.mean(), f"{name}_avg": target.mean(), f"{name}_pred": pred.mean()}


class WorldModel(nn.Module):
    """Encoder + RSSM + decoder + reward and continue heads, trained with the loss of eq. 2 (algorithm.md §1.5)."""

    def __init__(self, config, obs_space, act_dim: int):
        super().__init__()
        shapes = {k: tuple(v.shape) for k, v in obs_space.items() if not k.startswith("log_")}
        enc_shapes = {**shapes, "reward": (), "is_terminal": ()}  # '.*' also selects them (algorithm.md §1.2)
        self.encoder = MultiEncoder(enc_shapes, config.encoder)
        r = config.rssm
        self.rssm = RSSM(r.deter, r.stoch, r.classes, r.units, act_dim, self.encoder.out_dim, r.act, r.norm,
                         r.unimix, r.initial)
        feat = self.rssm.feat_dim
        self.decoder = MultiDecoder(shapes, feat, config.decoder)
        self.heads = nn.ModuleDict({"reward": self._head(feat, config.reward_head),
                                    "cont": self._head(feat, config.cont_head)})
        self.kl_balance = config.wmkl_balance
        self.loss_scales = config.loss_scales
        w = config.wmkl
        self.kl_adapt = AutoAdapt((), w.target, w.min, w.max, w.vel, impl=w.impl, scale=w.scale)
        o = config.model_opt
        self.opt = Optimizer("model", self, o.lr, o.eps, o.clip, o.wd, o.wd_pattern)

    @staticmethod
    def _head(feat: int, c) -> nets.MLP:
        return nets.MLP(feat, (), c.layers, c.units, c.act, c.norm, c.dist, c.outscale, float32=True)

    def _scale(self, key: str) -> float:
        if key in ("kl", "reward", "cont"):
            return self.loss_scales[key]
        return self.loss_scales.image if key in self.decoder.cnn_keys else self.loss_scales.vector

    def loss(self, data: dict[str, torch.Tensor], update_kl: bool = True):
        """Model loss on a preprocessed batch [B, T]; returns (loss, post, metrics)."""
        embed = self.encoder(data)
        post, prior = self.rssm.observe(embed, data["action"], data["is_first"])
        feat = self.rssm.features(post)
        losses = {}
        for key, dist in self.decoder(feat).items():
            losses[key] = -dist.log_prob(data[key])
        reward_dist = self.heads["reward"](feat)
        cont_dist = self.heads["cont"](feat)
        losses["reward"] = -reward_dist.log_prob(data["reward"])
        losses["cont"] = -cont_dist.log_prob(data["cont"])
        # KL balancing (algorithm.md §1.5): 0.8·KL(sg(post) || prior) + 0.2·KL(post || sg(prior)).
        b = self.kl_balance
        kl_value = kl_onehot(post["logit"], prior["logit"])
        kl_bal = b * kl_onehot(post["logit"].detach(), prior["logit"]) + \
            (1 - b) * kl_onehot(post["logit"], prior["logit"].detach())
        kl_term, kl_metrics = self.kl_adapt(kl_bal, update=update_kl)
        losses["kl"] = kl_term
        model_loss = sum(self._scale(k) * v for k, v in losses.items()).mean()
        metrics = {f"wmkl_{k}": v for k, v in kl_metrics.items()}
        metrics["kl"] = kl_value.detach().mean()
        for key, value in losses.items():
            value = value.detach()
            metrics[f"{key}_loss_mean"] = value.mean()
            metrics[f"{key}_loss_std"] = value.std()
        metrics["model_loss_mean"] = model_loss.detach()
        with torch.no_grad():
            metrics["prior_ent"] = OneHotDist(prior["logit"], event_dims=2).entropy().mean()
            metrics["post_ent"] = OneHotDist(post["logit"], event_dims=2).entropy().mean()
            metrics.update(balance_stats(reward_dist.mean, data["reward"], losses["reward"].detach(),
                                         0.1, "reward"))
            metrics.update(balance_stats(cont_dist.mean, data["cont"], losses["cont"].detach(), 0.5, "cont"))
        return model_loss, post, metrics

    def train_step(self, data: dict[str, torch.Tensor], autocast) -> tuple[State, dict[str, torch.Tensor]]:
        """One optimiser step; returns the detached posterior [B, T] and metrics."""
        with autocast():
            loss, post, metrics = self.loss(data)
        metrics.update(self.opt.step(loss.float()))
        return {k: v.detach() for k, v in post.items()}, metrics

    def predict(self, states: State, head: str) -> torch.Tensor:
        """A head's mean on (imagined) states: the symexp'd reward or the continue probability."""
        return self.heads[head](self.rssm.features(states)).mean

    @torch.no_grad()
    def decode_image(self, states: State, key: str | None = None) -> torch.Tensor:
        key = key or self.decoder.cnn_keys[0]
        return self.decoder(self.rssm.features(states))[key].mode()

    @torch.no_grad()
    def report(self, data: dict[str, torch.Tensor], autocast) -> dict[str, Any]:
        """Loss metrics (no KL-scale update) and the open-loop video (algorithm.md §1.8)."""
        with autocast():
            _, _, metrics = self.loss(data, update_kl=False)
            if not self.decoder.cnn_keys:
                return metrics
            n, context = min(6, data["is_first"].shape[0]), 5
            sub = {k: v[:n] for k, v in data.items()}
            embed = self.encoder(sub)
            post, _ = self.rssm.observe(embed[:, :context], sub["action"][:, :context],
                                        sub["is_first"][:, :context])
            start = {k: v[:, -1] for k, v in post.items()}
            prior = self.rssm.imagine(sub["action"][:, context:], start)
            key = self.decoder.cnn_keys[0]
            recon = self.decoder(self.rssm.features(post))[key].mode()
            openl = self.decoder(self.rssm.features(prior))[key].mode()
        model = torch.cat([recon, openl], 1).float()
        truth = sub[key].float()
        error = (model - truth + 1) / 2
        video = torch.cat([truth, model, error], 2)  # [N, T, 3H, W, C]
        video = video.permute(1, 2, 0, 3, 4).reshape(video.shape[1], video.shape[2], -1, video.shape[-1])
        video = (video.clamp(0, 1) * 255).to(torch.uint8).cpu().numpy()
        metrics[f"openl_{key}"] = video
        # A still of the same: up to 8 evenly spaced frames from the last context step on, side by side.
        picks = list(range(context - 1, video.shape[0], max(1, (video.shape[0] - context) // 6)))[:8]
        metrics[f"openl_{key}_strip"] = np.concatenate([video[i] for i in picks], axis=1)
        return metrics


def imagine(model: WorldModel, policy, start: State, is_terminal: torch.Tensor, horizon: int,
            discount: float) -> dict[str, torch.Tensor]:
    """Rolls `policy` out in the model for `horizon` steps from `start` [N] (algorithm.md §4).

    `policy(state, t) -> (action, extras)` is called on s_t for t = 0 .. H; extras
    (e.g. the goal in use) are stacked like the states. Returns a time-major trajectory
    [H+1, N, ...] with deter, stoch, logit, action, the extras, `cont`
    (cont_0 = 1 - is_terminal, then the continue head's probability) and
    `weight` = cumprod(γ·cont)/γ.
    """
    state = {k: start[k] for k in ("deter", "stoch", "logit")}
    steps = []
    for t in range(horizon + 1):
        if t:
            state = model.rssm.img_step(state, steps[-1]["action"])
        action, extras = policy(state, t)
        steps.append({**state, "action": action, **extras})
    traj = {k: torch.stack([s[k] for s in steps]) for k in steps[0]}
    cont = model.predict({k: traj[k][1:] for k in ("deter", "stoch")}, "cont")
    traj["cont"] = torch.cat([(1.0 - is_terminal.float())[None], cont.float()], 0)
    traj["weight"] = cumulative_weight(traj["cont"], discount)
    return traj
