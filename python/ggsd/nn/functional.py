"""Sparse convolution as gather → matmul per kernel offset → scatter-add, with its own backward.

:func:`sparse_conv` is the one compute kernel of :mod:`ggsd.nn`. Its autograd function reuses the
kernel map in the backward pass instead of saving the gathered inputs (the memory of a k³
kernel's gathers would be k³ times the input's):

* ``grad_in[in_rows_k] += grad_out[out_rows_k] @ W[k]ᵀ``
* ``grad_W[k] = in[in_rows_k]ᵀ @ grad_out[out_rows_k]``

The offset whose pairs are the identity (the centre of an odd submanifold kernel) is one plain
matmul over all rows, without gather or scatter.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator, Optional

import torch

from ggsd.nn.sparse_tensor import TorchKernelMap


class FlopCounter:
    """Matmul work of the sparse convolutions run inside :func:`count_flops`.

    Attributes:
        flops: multiply-add FLOPs, 2·rows·C_in·C_out per matmul, forward only (a backward pass
            does twice as many).
        matmuls: ``(rows, C_in, C_out)`` of every forward matmul, in order (one per non-empty
            kernel offset).
    """

    def __init__(self) -> None:
        self.flops = 0
        self.matmuls: list[tuple[int, int, int]] = []


_COUNTER: Optional[FlopCounter] = None


@contextlib.contextmanager
def count_flops() -> Iterator[FlopCounter]:
    """Records the forward matmuls of the sparse convolutions run in the block (benchmarks)."""
    global _COUNTER
    previous, _COUNTER = _COUNTER, FlopCounter()
    try:
        yield _COUNTER
    finally:
        _COUNTER = previous


def _add_flops(rows: int, c_in: int, c_out: int) -> None:
    if _COUNTER is not None and rows:
        _COUNTER.flops += 2 * rows * c_in * c_out
        _COUNTER.matmuls.append((rows, c_in, c_out))


def _gather_mm_scatter(
    source: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    num_rows: int,
    *,
    transpose: bool,
) -> torch.Tensor:
    """``out[o] += source[i] @ W[k]`` over all pairs (``transpose``: the adjoint, i ↔ o, Wᵀ)."""
    c_out = weight.shape[1] if transpose else weight.shape[2]
    identity = kmap.identity_offset
    if identity >= 0:
        w = weight[identity].t() if transpose else weight[identity]
        out = source @ w  # every site pairs with itself: no gather, no scatter
    else:
        out = source.new_zeros(num_rows, c_out)
    for k in range(kmap.volume):
        if k == identity:
            continue
        src_rows, dst_rows = kmap.pairs(k)  # logical pairs (mirrored offsets swapped views)
        if src_rows.numel() == 0:
            continue
        if transpose:
            src_rows, dst_rows = dst_rows, src_rows
        w = weight[k].t() if transpose else weight[k]
        out.index_add_(0, dst_rows, source.index_select(0, src_rows) @ w)
    return out


def _weight_grad(
    features: torch.Tensor, grad_out: torch.Tensor, kmap: TorchKernelMap, weight: torch.Tensor
) -> torch.Tensor:
    grad = torch.zeros_like(weight)
    for k in range(kmap.volume):
        if k == kmap.identity_offset:
            torch.mm(features.t(), grad_out, out=grad[k])
            continue
        in_rows, out_rows = kmap.pairs(k)
        if in_rows.numel() == 0:
            continue
        gathered = features.index_select(0, in_rows)
        torch.mm(gathered.t(), grad_out.index_select(0, out_rows), out=grad[k])
    return grad


class _SparseConv(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, features: torch.Tensor, weight: torch.Tensor, kmap: TorchKernelMap
    ) -> torch.Tensor:
        ctx.save_for_backward(features, weight)
        ctx.kmap = kmap
        return _gather_mm_scatter(features, weight, kmap, kmap.num_out, transpose=False)

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[Any, ...]:
        features, weight = ctx.saved_tensors
        kmap: TorchKernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        grad_in = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_in = _gather_mm_scatter(grad_out, weight, kmap, kmap.num_in, transpose=True)
        if ctx.needs_input_grad[1]:
            grad_w = _weight_grad(features, grad_out, kmap, weight)
        return grad_in, grad_w, None


def sparse_conv(
    features: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    bias: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Sparse convolution of ``features`` over the pairs of ``kmap``.

    Args:
        features: (M_in, C_in) float input features (rows of the map's input coordinates).
        weight: (K, C_in, C_out) kernel, K = the map's offset count (MinkowskiEngine layout).
        kmap: the kernel map, on the features' device.
        bias: optional (C_out,) bias.

    Returns:
        (M_out, C_out) output features. Under ``torch.autocast`` the inputs are cast to the
        autocast dtype (float16/bfloat16) and the matmuls run in it; accumulation is in that dtype.
    """
    device_type = features.device.type
    if torch.is_autocast_enabled(device_type):
        dtype = torch.get_autocast_dtype(device_type)
        features, weight = features.to(dtype), weight.to(dtype)
        bias = None if bias is None else bias.to(dtype)
    elif weight.dtype != features.dtype:
        raise TypeError(
            f"features dtype {features.dtype} differs from the weight's {weight.dtype} "
            "(cast the model or the features, or use torch.autocast)"
        )
    if weight.shape[0] != kmap.volume:
        raise ValueError(f"weight has {weight.shape[0]} offsets, the kernel map {kmap.volume}")
    if features.shape[0] != kmap.num_in:
        raise ValueError(f"features have {features.shape[0]} rows, the kernel map {kmap.num_in}")
    if _COUNTER is not None:
        for k in range(kmap.volume):
            _add_flops(kmap.pair_count(k), weight.shape[1], weight.shape[2])
    with torch.autocast(device_type, enabled=False):
        out = _SparseConv.apply(features.contiguous(), weight, kmap)
    if bias is not None:
        out = out.add_(bias)  # in place: the sum's backward needs neither operand
    return out


def linear(
    features: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None
) -> torch.Tensor:
    """A 1×1×1 convolution: ``features @ weight[0] (+ bias)``, weight (1, C_in, C_out)."""
    _add_flops(features.shape[0], weight.shape[1], weight.shape[2])
    if bias is None:
        return features @ weight[0]
    return torch.addmm(bias, features, weight[0])  # the bias inside the GEMM: one pass


__all__ = ["FlopCounter", "count_flops", "linear", "sparse_conv"]
