"""The recurrent state-space model with discrete latents (docs/algorithm.md §1.3).

A latent state is a dict `{deter [..., D], stoch [..., S, C], logit [..., S, C]}`: the GRU's
deterministic state, a one-hot sample of S categorical latents with C classes each, and their logits.
Sequences are batch-major (`[B, T, ...]`). The action stored at index t is the one that produced
observation t (zeros at `is_first`), so `observe` feeds `action[t]` as the previous action together
with `embed[t]`.
"""

from __future__ import annotations

import torch
from torch import nn

from director import nets
from director.dists import OneHotDist, float32_linear, mode_onehot, straight_through_onehot, unimix_probs

State = dict[str, torch.Tensor]


class RSSM(nn.Module):
    """Recurrent state-space model with discrete latents (algorithm.md §1.3)."""

    def __init__(self, deter: int, stoch: int, classes: int, units: int, act_dim: int, embed_dim: int,
                 act: str = "elu", norm: str = "layer", unimix: float = 0.0, initial: str = "learned2"):
        super().__init__()
        if initial not in ("learned2", "zeros"):
            raise ValueError(f"unknown rssm.initial '{initial}'; known: learned2, zeros")
        self.deter, self.stoch, self.classes, self.unimix = deter, stoch, classes, unimix
        self.zero_initial = initial == "zeros"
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

    def dist(self, logit: torch.Tensor) -> OneHotDist:
        """The latent distribution of logits [..., S, C] that the samples come from (with `unimix`):
        the KL and the entropies are taken of it."""
        return OneHotDist(logit, self.unimix, event_dims=2)

    def mixed_logit(self, logit: torch.Tensor) -> torch.Tensor:
        """Logits of `dist(logit)` for the KL: log of the mixed probabilities, the logits themselves without unimix."""
        return torch.log(unimix_probs(logit.float(), self.unimix)) if self.unimix > 0.0 else logit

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
        """learned2: deter = tanh(v), stoch = get_stoch(deter), logit = 0; zeros: all three zero."""
        batch = (batch,) if isinstance(batch, int) else tuple(batch)
        deter = torch.tanh(self.initial).expand(*batch, self.deter)  # v stays 0 for zeros: deter 0
        logit = torch.zeros(*batch, self.stoch, self.classes, device=deter.device)
        stoch = logit.to(deter.dtype) if self.zero_initial else self.get_stoch(deter)
        return {"deter": deter, "stoch": stoch, "logit": logit}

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
