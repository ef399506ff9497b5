"""Exponential moving average of a model: the stage-2 pseudo-label teacher (paper §3.4)."""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn


class ModelEMA(nn.Module):
    """Exponential moving average of a model's weights.

    θ_ema ← m · θ_ema + (1 − m) · θ after every optimiser step, for the parameters and the
    floating-point buffers alike (BatchNorm running statistics; as timm's ``ModelEmaV2``):
    copying the online model's running statistics into the averaged weights would normalise
    them with statistics of different weights, and the averaged model would follow the online
    one's drift. Integer buffers (``num_batches_tracked``) are copied. The paper does not state
    m; the default 0.999 is the usual mean-teacher value (an effective window of ~1000 steps).

    The EMA model starts as a copy of ``model`` when stage 2 begins (the stage-1 result) and is
    always in eval mode.
    """

    def __init__(self, model: nn.Module, momentum: float = 0.999) -> None:
        super().__init__()
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {momentum}")
        self.module = copy.deepcopy(model).eval()
        self.momentum = float(momentum)
        for p in self.module.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One EMA step towards ``model``'s current weights."""
        for ema_p, p in zip(self.module.parameters(), model.parameters()):
            ema_p.mul_(self.momentum).add_(p.detach(), alpha=1.0 - self.momentum)
        for ema_b, b in zip(self.module.buffers(), model.buffers()):
            if ema_b.is_floating_point():
                ema_b.mul_(self.momentum).add_(b.detach(), alpha=1.0 - self.momentum)
            else:
                ema_b.copy_(b)

    def train(self, mode: bool = True) -> ModelEMA:
        """The EMA copy never trains (BatchNorm uses its running statistics)."""
        super().train(False)
        return self

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        """Runs the averaged model."""
        return self.module(*args, **kwargs)

    def extra_repr(self) -> str:
        """The momentum, in the module's repr."""
        return f"momentum={self.momentum}"
