"""Adam with the reference's ε convention, the optimiser wrapper, and adaptive loss scales (docs/algorithm.md §1.6)."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable

import torch
from torch import nn

from director import distributed

WD_PATTERNS = ("kernel",)
ADAPT_IMPLS = ("mult", "prop", "fixed")
ADAM_STATE = ("step", "exp_avg", "exp_avg_sq")


def _collect_params(params_or_modules) -> list[nn.Parameter]:
    """Trainable parameters of a module, a parameter, or an iterable of either, without duplicates."""
    single = isinstance(params_or_modules, (nn.Module, torch.Tensor))
    items = [params_or_modules] if single else params_or_modules
    params, seen = [], set()
    for item in items:
        for param in item.parameters() if isinstance(item, nn.Module) else [item]:
            if param.requires_grad and id(param) not in seen:
                seen.add(id(param))
                params.append(param)
    return params


class Adam(torch.optim.Optimizer):
    """Adam as Keras computes it: ε is added to √v before the bias correction.

    With moments m ← β₁·m + (1 − β₁)·g and v ← β₂·v + (1 − β₂)·g², step t (from 1) applies

        p ← p − lr·√(1 − β₂ᵗ)/(1 − β₁ᵗ) · m/(√v + ε)  =  p − lr · m̂/(√v̂ + ε/√(1 − β₂ᵗ)),

    with m̂ = m/(1 − β₁ᵗ), v̂ = v/(1 − β₂ᵗ). `torch.optim.Adam` divides by √v̂ + ε instead, so in its terms
    this ε is ε/√(1 − β₂ᵗ): 31.6× larger at step 1, 3.2× at step 100, → ε as t grows. A parameter without a
    gradient is skipped (its moments and step count stay). All parameters are updated in one pass of
    `torch._foreach_*` ops. The state has torch Adam's layout (`step`, `exp_avg`, `exp_avg_sq` per
    parameter), so a torch Adam state loads; the hyperparameters stay the constructor's.
    """

    def __init__(self, params, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-6):
        super().__init__(params, {"lr": lr, "betas": tuple(betas), "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):
        if closure is not None:
            raise ValueError("Adam.step takes no closure")
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            states = [self.state[p] for p in params]
            for param, state in zip(params, states):
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float32)  # on the host: reading it never syncs
                    state["exp_avg"] = torch.zeros_like(param, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(param, memory_format=torch.preserve_format)
            beta1, beta2 = group["betas"]
            grads = [p.grad for p in params]
            exp_avgs = [s["exp_avg"] for s in states]
            exp_avg_sqs = [s["exp_avg_sq"] for s in states]
            steps = [s["step"] for s in states]
            torch._foreach_add_(steps, 1.0)
            torch._foreach_lerp_(exp_avgs, grads, 1.0 - beta1)
            torch._foreach_mul_(exp_avg_sqs, beta2)
            torch._foreach_addcmul_(exp_avg_sqs, grads, grads, value=1.0 - beta2)
            denom = torch._foreach_sqrt(exp_avg_sqs)
            torch._foreach_add_(denom, group["eps"])
            sizes = [-group["lr"] * math.sqrt(1.0 - beta2**t) / (1.0 - beta1**t)
                     for t in (float(s) for s in steps)]
            torch._foreach_addcdiv_(params, exp_avgs, denom, sizes)
        return None

    def load_state_dict(self, state_dict: dict) -> None:
        for index, state in state_dict["state"].items():
            if set(state) != set(ADAM_STATE):
                raise ValueError(f"the saved optimiser state of parameter {index} has keys {sorted(state)}, "
                                 f"not Adam's {list(ADAM_STATE)}: it was saved by another optimiser")
        hyper = [{k: group[k] for k in self.defaults} for group in self.param_groups]
        super().load_state_dict(state_dict)
        for group, own in zip(self.param_groups, hyper):
            for key in [k for k in group if k != "params"]:
                del group[key]
            group.update(own)
        for state in self.state.values():  # torch's fused Adam keeps the step count on the device
            state["step"] = torch.tensor(float(state["step"]), dtype=torch.float32)


class Optimizer:
    """Adam (β 0.9, 0.999, Keras ε) with global-norm clipping and decoupled weight decay on kernels (algorithm.md §1.6).

    `step(loss)` computes the gradients of the float32 scalar `loss` w.r.t. this optimiser's parameters only
    (other modules' `.grad` stay untouched), scales them by clip/max(norm, clip) when their global norm
    exceeds `clip` (no clipping when `clip` is 0), and — only when the loss and the norm are finite —
    applies `p ← p·(1 − wd·lr)` to kernels (parameters with ndim ≥ 2: weight matrices, conv kernels; never
    biases, norm parameters or 1-D vectors), then the Adam step. A non-finite loss or gradient skips the
    whole update.

    On several ranks (director/distributed.py) the gradients and the loss are first averaged over the
    ranks, so the norm, the clipping, the skip decision and the step are the same on all of them.
    """

    def __init__(self, name: str, params_or_modules: nn.Module | Iterable, lr: float, eps: float = 1e-6,
                 clip: float = 100.0, wd: float = 0.0, wd_pattern: str = "kernel"):
        if wd_pattern not in WD_PATTERNS:
            raise ValueError(f"unknown wd_pattern '{wd_pattern}'; known: {', '.join(WD_PATTERNS)}")
        self.name, self.clip, self.wd = name, clip, wd
        self.params = _collect_params(params_or_modules)
        if not self.params:
            raise ValueError(f"optimizer '{name}' got no trainable parameters")
        self.opt = Adam(self.params, lr=lr, betas=(0.9, 0.999), eps=eps)
        self.steps = 0    # updates applied
        self.skipped = 0  # consecutive skipped (non-finite) updates

    @property
    def lr(self) -> float:
        return self.opt.param_groups[0]["lr"]

    def step(self, loss: torch.Tensor) -> dict[str, torch.Tensor]:
        """One update from `loss` (float32 scalar); returns detached metric tensors."""
        if loss.ndim != 0 or loss.dtype != torch.float32:
            raise ValueError(f"optimizer '{self.name}' needs a float32 scalar loss, "
                             f"got {loss.dtype} of shape {list(loss.shape)}")
        params = [p for p in self.params if p.requires_grad]
        self.opt.zero_grad(set_to_none=True)
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        for param, grad in zip(params, grads):
            # autograd may hand back a broadcast view (e.g. of a sum); the in-place clip needs real memory
            param.grad = grad.contiguous() if grad is not None and 0 in grad.stride() else grad
        with torch.no_grad():
            checked = loss.detach()
            if distributed.active():  # every rank continues with the same mean gradients and loss
                checked = distributed.average_gradients(params, checked)
            updated = [p for p in params if p.grad is not None]
            grads = [p.grad for p in updated]
            norm = _global_norm(grads, loss.device)  # before clipping
            if self.clip and grads:
                torch._foreach_mul_(grads, self.clip / norm.clamp(min=self.clip))
            finite = torch.isfinite(checked) & torch.isfinite(norm)
            if finite.item():  # the one host sync of the step
                kernels = [p for p in updated if p.ndim >= 2]
                if self.wd and kernels:
                    torch._foreach_mul_(kernels, 1.0 - self.wd * self.lr)  # decoupled weight decay
                self.opt.step()
                self.steps += 1
                self.skipped = 0
            else:
                self.skipped += 1
        return {
            f"{self.name}_loss": loss.detach(),
            f"{self.name}_grad_norm": norm,
            f"{self.name}_grad_overflow": (~finite).float(),
            f"{self.name}_grad_steps": torch.full((), float(self.steps), device=loss.device),
        }

    def state_dict(self) -> dict:
        return {"adam": self.opt.state_dict(), "steps": self.steps, "skipped": self.skipped}

    def load_state_dict(self, state: dict) -> None:
        """Loads `state_dict()`'s output: {'adam': a `torch.optim.Adam` state dict (the moments), 'steps': int,
        'skipped': int}."""
        missing = [key for key in ("adam", "steps", "skipped") if not isinstance(state, dict) or key not in state]
        if missing:
            given = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"optimizer '{self.name}': not a state of Optimizer.state_dict() (it lacks "
                             f"{', '.join(map(repr, missing))}; got {given})")
        # torch keeps same-device tensors of `state` as they are: copy them, or this optimiser would
        # share (and see every in-place update of) another live optimiser's Adam moments.
        try:
            self.opt.load_state_dict(copy.deepcopy(state["adam"]))
        except (KeyError, ValueError) as error:
            raise ValueError(f"optimizer '{self.name}': {error}") from None
        self.steps, self.skipped = int(state["steps"]), int(state["skipped"])


def _global_norm(grads: list[torch.Tensor], device: torch.device) -> torch.Tensor:
    """√(Σ‖g‖²) over all gradients, float32 on `device` (0 when there are none)."""
    if not grads:
        return torch.zeros((), device=device)
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads))).to(device)


class AutoAdapt(nn.Module):
    """Adaptive, non-trainable scale of a regulariser (algorithm.md §1.6), e.g. the KL or entropy coefficient.

    `forward(reg [..., *shape])` optionally updates the scale from the mean of `reg` over its leading axes,
    then returns (sg(scale)·reg, or −sg(scale)·reg when `inverse`; same shape as reg) and metrics
    `mean`, `std` (of reg), `scale_mean`, `scale_std` (unprefixed; the caller adds its name).
    A regulariser with a non-finite mean in any dimension leaves the whole scale as it was; `skipped`
    (not saved in the state dict) counts such updates. On several ranks the mean is over all ranks' batches.
    """

    def __init__(self, shape: tuple = (), target: float = 1.0, min: float = 1e-5, max: float = 1.0,
                 vel: float = 0.1, thres: float = 0.1, inverse: bool = False, impl: str = "mult",
                 scale: float = 1.0):
        super().__init__()
        if impl not in ADAPT_IMPLS:
            raise ValueError(f"unknown AutoAdapt impl '{impl}'; known: {', '.join(ADAPT_IMPLS)}")
        self.shape = tuple(shape)
        self.target, self.min, self.max, self.vel, self.thres = target, min, max, vel, thres
        self.inverse, self.impl = inverse, impl
        initial = scale if impl == "fixed" else 1.0  # mult/prop start at ones
        self.register_buffer("scale", torch.full(self.shape, float(initial)))
        self.register_buffer("skipped", torch.zeros((), dtype=torch.int64), persistent=False)

    @torch.no_grad()
    def update(self, reg: torch.Tensor) -> None:
        lead = reg.ndim - len(self.shape)
        if lead < 0 or tuple(reg.shape[lead:]) != self.shape:
            raise ValueError(f"AutoAdapt of shape {self.shape} got a regulariser of shape {list(reg.shape)}")
        reg = reg.detach().float()
        avg = reg.mean(dim=tuple(range(lead))) if lead else reg
        avg, = distributed.mean(avg)  # the mean over every rank's batch: one scale on all ranks
        if self.impl == "mult":
            above = avg > (1 + self.thres) * self.target
            below = avg < self.target / (1 + self.thres)
            if self.inverse:
                above, below = below, above
            grown = torch.where(above, self.scale * (1 + self.vel), self.scale)
            new = torch.where(below, self.scale / (1 + self.vel), grown)
        elif self.impl == "prop":
            direction = self.target - avg if self.inverse else avg - self.target
            new = self.scale + self.vel * direction
        else:
            return
        finite = torch.isfinite(avg).all()  # checked on the device: no host sync
        self.scale.copy_(torch.where(finite, new.clamp(self.min, self.max), self.scale))
        self.skipped.add_((~finite).long())

    def forward(self, reg: torch.Tensor, update: bool = True) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if update:
            self.update(reg)
        scale = self.scale.detach()
        loss = -scale * reg if self.inverse else scale * reg
        detached = reg.detach().float()
        metrics = {
            "mean": detached.mean(),
            "std": detached.std(correction=0),
            "scale_mean": scale.mean(),
            "scale_std": scale.std(correction=0),
        }
        return loss, metrics
