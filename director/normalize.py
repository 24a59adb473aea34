"""EMA normalisation of returns, advantages and scores (docs/algorithm.md §7.3)."""

from __future__ import annotations

import torch
from torch import nn

from director import distributed

NORM_IMPLS = ("mean_std", "std", "off")


class Normalize(nn.Module):
    """Scalar EMA statistics in float64 over all elements of x, with bias correction.

    update: step += 1; μ ← d·μ + (1−d)·mean(x); q ← d·q + (1−d)·mean(x²).
    transform: c = 1 − d^step, μ̂ = μ/c, var = q/c − μ̂², s = 1/max(sqrt(var), 1/max);
    `mean_std`: (x − μ̂)·s; `std`: x·s (no mean subtraction); `off`: x (statistics still tracked).
    Before the first update the transform is the identity. Gradients flow through x, not the statistics.
    A batch whose statistics are not finite (a NaN or inf anywhere in x) is not folded in: the state
    stays as it was and `skipped` (not saved in the state dict) counts the batch. On several ranks the
    batch statistics are means over all ranks' batches (equal sizes), so every rank folds in the same.
    """

    def __init__(self, impl: str = "mean_std", decay: float = 0.99, max: float = 1e8):
        super().__init__()
        if impl not in NORM_IMPLS:
            raise ValueError(f"unknown Normalize impl '{impl}'; known: {', '.join(NORM_IMPLS)}")
        self.impl, self.decay, self.max = impl, decay, max
        for name in ("mean", "sqs", "step"):
            self.register_buffer(name, torch.zeros((), dtype=torch.float64))
        self.register_buffer("skipped", torch.zeros((), dtype=torch.int64), persistent=False)

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.detach().double()
        batch_mean, batch_sqs = distributed.mean(x.mean(), (x * x).mean())  # over every rank's batch
        mean = self.decay * self.mean + (1 - self.decay) * batch_mean
        sqs = self.decay * self.sqs + (1 - self.decay) * batch_sqs
        finite = torch.isfinite(mean) & torch.isfinite(sqs)  # checked on the device: no host sync
        self.mean.copy_(torch.where(finite, mean, self.mean))
        self.sqs.copy_(torch.where(finite, sqs, self.sqs))
        self.step.add_(finite.double())
        self.skipped.add_((~finite).long())

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Bias-corrected (mean, scale = 1/max(std, 1/max)), float64 scalars."""
        started = self.step > 0
        corr = torch.where(started, 1 - self.decay**self.step, torch.ones_like(self.step))
        mean = torch.where(started, self.mean / corr, torch.zeros_like(self.mean))
        var = torch.where(started, self.sqs / corr - mean**2, torch.ones_like(self.sqs))
        scale = torch.rsqrt(var.clamp(min=1.0 / self.max**2))
        return mean, scale

    def forward(self, x: torch.Tensor, update: bool = True) -> torch.Tensor:
        if update:
            self.update(x)
        if self.impl == "off":
            return x
        mean, scale = self.stats()
        scale = scale.to(x.dtype)
        if self.impl == "std":
            return x * scale
        return (x - mean.to(x.dtype)) * scale
