"""World model (paper eq. 2, docs/algorithm.md §1): encoder, RSSM, decoder, reward and continue heads, loss, report.

Batches are batch-major: observations `[B, T, ...]`, latent states are the RSSM's dicts
`{deter [B, T, D], stoch [B, T, S, C], logit [B, T, S, C]}` (director/rssm.py). `imagine` rolls any
policy out in the model.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import torch
from torch import nn

from director import nets
from director.dists import MSEDist, kl_onehot
from director.optim import AutoAdapt, Optimizer
from director.rssm import RSSM, State
from director.trajectory import cumulative_weight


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
    The CNN keys are stacked on channels, so their images must have one height and width.
    """
    for pattern in (cnn_pattern, mlp_pattern):
        try:
            re.compile(pattern)
        except re.error as error:
            raise ValueError(f"the key pattern '{pattern}' is not a regular expression: {error}") from None

    def chosen(pattern: str, key: str) -> bool:
        return key not in STEP_KEYS if pattern == "auto" else re.match(pattern, key) is not None

    cnn = [k for k, s in shapes.items() if len(s) == 3 and chosen(cnn_pattern, k)]
    mlp = [k for k, s in shapes.items() if len(s) in mlp_ranks and chosen(mlp_pattern, k)]
    sizes = {k: tuple(shapes[k][:2]) for k in cnn}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"the CNN's image keys are stacked on channels and need one size, got {sizes} "
                         f"(cnn_keys '{cnn_pattern}')")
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
        self.decoder_chunk = config.decoder.chunk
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

    def _decoder_loss(self, feat: torch.Tensor, data: dict[str, torch.Tensor]):
        """The decoder's negative log-likelihoods {key: [B, T]} and their scaled mean, a scalar of the model loss.

        With `decoder.chunk` = n > 0 (and gradients on) the B·T frames are decoded n at a time and each
        chunk's gradients are taken right away, so that only one chunk's activations are alive at once (the
        image maps are most of an update's memory, docs/benchmarks.md). The scalar returned then stands in
        for the loss: its value is the loss and its gradient the one summed over the chunks, for the
        decoder's weights through Σ p·g_p and for the rest of the model through feat·g_feat.
        """
        frames, keys = feat.shape[0] * feat.shape[1], self.decoder.cnn_keys + self.decoder.mlp_keys
        if not keys or not self.decoder_chunk or self.decoder_chunk >= frames or not torch.is_grad_enabled():
            losses = {key: -dist.log_prob(data[key]) for key, dist in self.decoder(feat).items()}
            zero = feat.new_zeros((), dtype=torch.float32)  # the loss of a decoder without keys
            return losses, sum((self._scale(k) * v for k, v in losses.items()), zero).mean()
        flat_feat = feat.detach().flatten(0, 1).requires_grad_()  # the chunks below are slices of it, not leaves
        targets = {key: data[key].flatten(0, 1) for key in keys}
        params = [p for p in self.decoder.parameters() if p.requires_grad]
        feat_grads, param_grads, parts = [], [torch.zeros_like(p) for p in params], []
        for start in range(0, frames, self.decoder_chunk):
            piece = flat_feat[start:start + self.decoder_chunk]
            nll = {key: -dist.log_prob(targets[key][start:start + len(piece)])
                   for key, dist in self.decoder(piece).items()}
            total = sum(self._scale(k) * v.sum() for k, v in nll.items()) / frames
            feat_grad, *grads = torch.autograd.grad(total, [piece, *params], materialize_grads=True)
            feat_grads.append(feat_grad)
            torch._foreach_add_(param_grads, grads)
            parts.append({key: v.detach() for key, v in nll.items()})
        losses = {key: torch.cat([part[key] for part in parts]).reshape(feat.shape[:2]) for key in parts[0]}
        value = sum(self._scale(k) * v for k, v in losses.items()).mean()
        stand_in = (feat * torch.cat(feat_grads).reshape(feat.shape)).sum() + \
            sum((p * g).sum() for p, g in zip(params, param_grads))
        return losses, stand_in - stand_in.detach() + value

    def loss(self, data: dict[str, torch.Tensor], update_kl: bool = True):
        """Model loss on a preprocessed batch [B, T]; returns (loss, post, metrics)."""
        embed = self.encoder(data)
        post, prior = self.rssm.observe(embed, data["action"], data["is_first"])
        feat = self.rssm.features(post)
        losses, decoder_loss = self._decoder_loss(feat, data)
        reward_dist = self.heads["reward"](feat)
        cont_dist = self.heads["cont"](feat)
        losses["reward"] = -reward_dist.log_prob(data["reward"])
        losses["cont"] = -cont_dist.log_prob(data["cont"])
        # KL balancing (algorithm.md §1.5): 0.8·KL(sg(post) || prior) + 0.2·KL(post || sg(prior)).
        b = self.kl_balance
        post_logit, prior_logit = self.rssm.mixed_logit(post["logit"]), self.rssm.mixed_logit(prior["logit"])
        kl_value = kl_onehot(post_logit, prior_logit)
        kl_bal = b * kl_onehot(post_logit.detach(), prior_logit) + \
            (1 - b) * kl_onehot(post_logit, prior_logit.detach())
        kl_term, kl_metrics = self.kl_adapt(kl_bal, update=update_kl)
        losses["kl"] = kl_term
        model_loss = decoder_loss + sum(self._scale(k) * losses[k] for k in ("reward", "cont", "kl")).mean()
        metrics = {f"wmkl_{k}": v for k, v in kl_metrics.items()}
        metrics["kl"] = kl_value.detach().mean()
        for key, value in losses.items():
            value = value.detach()
            metrics[f"{key}_loss_mean"] = value.mean()
            metrics[f"{key}_loss_std"] = value.std()
        metrics["model_loss_mean"] = model_loss.detach()
        with torch.no_grad():
            metrics["prior_ent"] = self.rssm.dist(prior["logit"]).entropy().mean()
            metrics["post_ent"] = self.rssm.dist(post["logit"]).entropy().mean()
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
            # 5 observed steps, fewer in chunks of 6 steps or less: at least one step is predicted open loop.
            n, context = min(6, data["is_first"].shape[0]), min(5, data["is_first"].shape[1] - 1)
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
