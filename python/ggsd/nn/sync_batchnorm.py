"""Batch normalisation synchronised across DDP processes, on CPU (gloo) as well as CUDA.

``torch.nn.SyncBatchNorm`` refuses CPU tensors, so CPU multi-process training (and the test that
checks N processes reproduce one) would normalise each process's scenes with its own statistics.
:class:`SyncSparseBatchNorm` all-reduces the per-channel sums (forward) and gradient sums
(backward) instead, so every process normalises with the statistics of the whole global batch —
exactly the single-process computation.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from ggsd.nn.layers import SparseBatchNorm
from ggsd.nn.sparse_tensor import SparseTensor


class _SyncBatchNorm(torch.autograd.Function):
    """y = (x − μ) / σ · γ + β with μ, σ² over all processes' rows."""

    @staticmethod
    def forward(
        ctx: Any,
        x: torch.Tensor,
        weight: torch.Tensor,
        bias: torch.Tensor,
        eps: float,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        # Moments in float64: E[x²] − E[x]² cancels catastrophically in float32 when the mean is
        # large against the spread (post-ReLU activations), which would change the result.
        x64 = x.double()
        stats = torch.cat(
            [
                x64.sum(0),
                (x64 * x64).sum(0),
                torch.tensor([x.shape[0]], dtype=torch.float64, device=x.device),
            ]
        )
        dist.all_reduce(stats)
        c = x.shape[1]
        count = stats[-1].clamp(min=1)
        mean = stats[:c] / count
        var = (stats[c : 2 * c] / count - mean * mean).clamp(min=0)
        invstd = torch.rsqrt(var + eps).float()
        xhat = (x.float() - mean.float()) * invstd
        mean, var, count = mean.float(), var.float(), count.float()
        ctx.save_for_backward(xhat, weight, invstd, count)
        y = xhat * weight.float() + bias.float()
        return y.to(x.dtype), mean, var, count

    @staticmethod
    def backward(
        ctx: Any, grad_y: torch.Tensor, *_: Any
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, None]:
        xhat, weight, invstd, count = ctx.saved_tensors
        g = grad_y.float()
        grad_bias = g.sum(0)
        grad_weight = (g * xhat).sum(0)
        sums = torch.cat([grad_bias, grad_weight]).double()
        dist.all_reduce(sums)
        c = g.shape[1]
        mean_g = (sums[:c] / count).float()
        mean_gx = (sums[c:] / count).float()
        grad_x = (g - mean_g - xhat * mean_gx) * (invstd * weight.float())
        return (
            grad_x.to(grad_y.dtype),
            grad_weight.to(weight.dtype),
            grad_bias.to(weight.dtype),
            None,
        )


class SyncSparseBatchNorm(SparseBatchNorm):
    """:class:`SparseBatchNorm` with statistics over every DDP process (training mode).

    Outside training, or without an initialised process group of more than one process, it is
    exactly :class:`SparseBatchNorm`.
    """

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        """Normalises the (M, C) features of ``x`` with global-batch statistics."""
        synced = self.training and dist.is_available() and dist.is_initialized()
        if not synced or dist.get_world_size() == 1:
            return super().forward(x)
        if not self.affine:  # pragma: no cover - MinkUNet's batch norms are affine
            raise NotImplementedError("SyncSparseBatchNorm needs affine=True")
        y, mean, var, count = _SyncBatchNorm.apply(x.features, self.weight, self.bias, self.eps)
        if self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                m = self.momentum if self.momentum is not None else 0.1
                unbiased = var * count / (count - 1).clamp(min=1)
                self.running_mean.mul_(1 - m).add_(mean.to(self.running_mean.dtype), alpha=m)
                self.running_var.mul_(1 - m).add_(unbiased.to(self.running_var.dtype), alpha=m)
                if self.num_batches_tracked is not None:
                    self.num_batches_tracked.add_(1)
        return x.replace_features(y)


def convert_sync_batchnorm(module: nn.Module) -> nn.Module:
    """Swaps every :class:`SparseBatchNorm` of ``module`` for a :class:`SyncSparseBatchNorm`.

    The new modules hold the same parameters and statistics; in place, returns ``module``.
    """
    for name, child in module.named_children():
        if isinstance(child, SparseBatchNorm) and not isinstance(child, SyncSparseBatchNorm):
            sync = SyncSparseBatchNorm(
                child.num_features, eps=child.eps, momentum=child.momentum
            ).to(next(child.parameters()).device)
            sync.load_state_dict(child.state_dict())
            setattr(module, name, sync)
        else:
            convert_sync_batchnorm(child)
    return module
