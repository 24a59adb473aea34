"""Optimiser wrapper and adaptive loss scales (docs/algorithm.md §1.6)."""

from __future__ import annotations

import copy
from collections.abc import Iterable

import torch
from torch import nn

WD_PATTERNS = ("kernel",)
ADAPT_IMPLS = ("mult", "prop", "fixed")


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


class Optimizer:
    """Adam (β 0.9, 0.999) with global-norm clipping and decoupled weight decay on kernels (algorithm.md §1.6).

    `step(loss)` computes the gradients of the float32 scalar `loss` w.r.t. this optimiser's parameters only
    (other modules' `.grad` stay untouched), clips their global norm at `clip`, and — only when the loss and
    the norm are finite — applies `p ← p·(1 − wd·lr)` to kernels (parameters with ndim ≥ 2: weight matrices,
    conv kernels; never biases, norm parameters or 1-D vectors), then the Adam step. A non-finite loss or
    gradient skips the whole update. `scaler` is an optional `torch.amp.GradScaler` for CUDA float16.
    """

    def __init__(self, name: str, params_or_modules: nn.Module | Iterable, lr: float, eps: float = 1e-6,
                 clip: float = 100.0, wd: float = 0.0, wd_pattern: str = "kernel",
                 scaler: torch.amp.GradScaler | None = None):
        if wd_pattern not in WD_PATTERNS:
            raise ValueError(f"unknown wd_pattern '{wd_pattern}'; known: {', '.join(WD_PATTERNS)}")
        self.name, self.clip, self.wd, self.scaler = name, clip, wd, scaler
        self.params = _collect_params(params_or_modules)
        if not self.params:
            raise ValueError(f"optimizer '{name}' got no trainable parameters")
        self.kernels = [p for p in self.params if p.ndim >= 2]
        fused = True if all(p.is_cuda for p in self.params) else None
        self.opt = torch.optim.Adam(self.params, lr=lr, betas=(0.9, 0.999), eps=eps, fused=fused)
        self.steps = 0    # updates applied
        self.skipped = 0  # consecutive skipped (non-finite) updates

    @property
    def lr(self) -> float:
        return self.opt.param_groups[0]["lr"]

    def step(self, loss: torch.Tensor, retain_graph: bool = False) -> dict[str, torch.Tensor]:
        """One update from `loss` (float32 scalar); returns detached metric tensors."""
        if loss.ndim != 0 or loss.dtype != torch.float32:
            raise ValueError(f"optimizer '{self.name}' needs a float32 scalar loss, "
                             f"got {loss.dtype} of shape {list(loss.shape)}")
        params = [p for p in self.params if p.requires_grad]
        self.opt.zero_grad(set_to_none=True)
        scaled = self.scaler.scale(loss) if self.scaler is not None else loss
        grads = torch.autograd.grad(scaled, params, retain_graph=retain_graph, allow_unused=True)
        for param, grad in zip(params, grads):
            param.grad = grad
        if self.scaler is not None:
            self.scaler.unscale_(self.opt)
        norm = nn.utils.clip_grad_norm_(params, self.clip).to(loss.device)  # norm before clipping
        finite = torch.isfinite(loss.detach()) & torch.isfinite(norm)
        if finite.item():  # the one host sync of the step
            if self.wd and self.kernels:
                with torch.no_grad():
                    torch._foreach_mul_(self.kernels, 1.0 - self.wd * self.lr)  # decoupled weight decay
            if self.scaler is not None:
                self.scaler.step(self.opt)
            else:
                self.opt.step()
            self.steps += 1
            self.skipped = 0
        else:
            self.skipped += 1
        metrics = {
            f"{self.name}_loss": loss.detach(),
            f"{self.name}_grad_norm": norm.detach(),
            f"{self.name}_grad_overflow": (~finite).float(),
            f"{self.name}_grad_steps": torch.full((), float(self.steps), device=loss.device),
        }
        if self.scaler is not None:
            self.scaler.update()
            metrics[f"{self.name}_grad_scale"] = torch.full((), self.scaler.get_scale(), device=loss.device)
        return metrics

    def state_dict(self) -> dict:
        return {"adam": self.opt.state_dict(), "steps": self.steps, "skipped": self.skipped,
                "scaler": self.scaler.state_dict() if self.scaler is not None else None}

    def load_state_dict(self, state: dict) -> None:
        # torch keeps same-device tensors of `state` as they are: copy them, or this optimiser would
        # share (and see every in-place update of) another live optimiser's Adam moments.
        self.opt.load_state_dict(copy.deepcopy(state["adam"]))
        self.steps, self.skipped = int(state["steps"]), int(state["skipped"])
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])


class AutoAdapt(nn.Module):
    """Adaptive, non-trainable scale of a regulariser (algorithm.md §1.6), e.g. the KL or entropy coefficient.

    `forward(reg [..., *shape])` optionally updates the scale from the mean of `reg` over its leading axes,
    then returns (sg(scale)·reg, or −sg(scale)·reg when `inverse`; same shape as reg) and metrics
    `mean`, `std` (of reg), `scale_mean`, `scale_std` (unprefixed; the caller adds its name).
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

    @torch.no_grad()
    def update(self, reg: torch.Tensor) -> None:
        lead = reg.ndim - len(self.shape)
        if lead < 0 or tuple(reg.shape[lead:]) != self.shape:
            raise ValueError(f"AutoAdapt of shape {self.shape} got a regulariser of shape {list(reg.shape)}")
        reg = reg.detach().float()
        avg = reg.mean(dim=tuple(range(lead))) if lead else reg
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
        self.scale.copy_(new.clamp(self.min, self.max))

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
