"""A fused gather → GEMM → scatter-add Triton kernel for :func:`ggsd.nn.sparse_conv` (opt-in).

``sparse_conv(..., backend="triton")`` runs each group of kernel offsets of the grouped plan
(:mod:`ggsd.nn.functional`) as one kernel: a program loads ``BLOCK_M`` pair rows of one offset,
gathers their input rows straight from the features, multiplies them with the offset's weight
tile on the tensor cores (float32 accumulator) and atomically adds the float32 result into the
output rows, so neither the gathered ``(G, P, C_in)`` buffer nor the ``(G, P, C_out)`` products
are ever written to memory. It serves the forward pass and the backward's input gradient (the
same sum with the map's roles swapped and ``Wᵀ``); the weight gradient, the identity offset and
the deterministic mode stay with the torch grouped path (the atomics add in a run-dependent
order).

The kernel runs on CUDA tensors, or on CPU tensors under Triton's interpreter
(``TRITON_INTERPRET=1`` set before Triton is first imported; for tests). Operands must be
float16, bfloat16 or float32 (``tl.dot`` has no float64; float32 is multiplied in IEEE float32,
not TF32).
"""

from __future__ import annotations

import os
from typing import Any

import torch

_triton: Any = None
_kernel: Any = None


def available(device: torch.device) -> bool:
    """Whether the kernel can run on ``device`` (CUDA, or any device under the interpreter)."""
    if device.type != "cuda" and os.environ.get("TRITON_INTERPRET") != "1":
        return False
    try:
        _load()
    except ImportError:
        return False
    return True


def _load() -> Any:
    """Imports Triton and defines the kernel on first use (Triton is optional)."""
    global _triton, _kernel
    if _kernel is not None:
        return _kernel
    import triton
    import triton.language as tl

    @triton.jit
    def gather_mm_scatter(
        source,  # (M_src, C_in) operands, row-major
        weight,  # (G, C_in, C_out) view: strides given
        out,  # (M_dst + 1, C_out) float32 accumulator, row-major
        src_rows,  # (G, P) int32/int64, padded
        dst_rows,  # (G, P)
        counts,  # (G,) int32: real pairs of each offset
        P,
        C_IN,
        C_OUT,
        stride_wg,
        stride_wk,
        stride_wn,
        BLOCK_M: tl.constexpr,
        BLOCK_N: tl.constexpr,
        BLOCK_K: tl.constexpr,
        IEEE: tl.constexpr,
    ):
        pid_m = tl.program_id(0)
        pid_n = tl.program_id(1)
        g = tl.program_id(2)
        count = tl.load(counts + g)
        rows = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
        in_pair = rows < count  # the offset's real pairs; the padding is masked, not computed
        src = tl.load(src_rows + g * P + rows, mask=in_pair, other=0).to(tl.int64)
        dst = tl.load(dst_rows + g * P + rows, mask=in_pair, other=0).to(tl.int64)
        cols = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
        in_col = cols < C_OUT
        acc = tl.zeros((BLOCK_M, BLOCK_N), dtype=tl.float32)
        for k0 in range(0, C_IN, BLOCK_K):
            ks = k0 + tl.arange(0, BLOCK_K)
            in_k = ks < C_IN
            a = tl.load(
                source + src[:, None] * C_IN + ks[None, :],
                mask=in_pair[:, None] & in_k[None, :],
                other=0.0,
            )
            b = tl.load(
                weight + g * stride_wg + ks[:, None] * stride_wk + cols[None, :] * stride_wn,
                mask=in_k[:, None] & in_col[None, :],
                other=0.0,
            )
            if IEEE:
                acc += tl.dot(a, b, input_precision="ieee")
            else:
                acc += tl.dot(a, b)
        tl.atomic_add(
            out + dst[:, None] * C_OUT + cols[None, :],
            acc,
            mask=in_pair[:, None] & in_col[None, :],
        )

    _triton, _kernel = triton, gather_mm_scatter
    return _kernel


def _block(n: int, smallest: int, largest: int) -> int:
    """The power of two >= n within [smallest, largest] (tl.dot needs tiles >= 16)."""
    size = smallest
    while size < n and size < largest:
        size *= 2
    return size


def gather_mm_scatter(
    out: torch.Tensor,
    source: torch.Tensor,
    weight: torch.Tensor,
    src_rows: torch.Tensor,
    dst_rows: torch.Tensor,
    counts: torch.Tensor,
) -> None:
    """``out[dst_rows[g, p]] += source[src_rows[g, p]] @ weight[g]`` for ``p < counts[g]``.

    Args:
        out: (M_dst + 1, C_out) float32 contiguous accumulator, updated in place.
        source: (M_src, C_in) contiguous float16/bfloat16/float32 operands.
        weight: (G, C_in, C_out) weights in ``source``'s dtype (any strides: a transposed view
            serves the input gradient).
        src_rows: (G, P) int32/int64 contiguous source rows (padding beyond ``counts``).
        dst_rows: (G, P) destination rows, same layout.
        counts: (G,) int32 pairs of each offset, on the same device.
    """
    kernel = _load()
    g, p = src_rows.shape
    c_in, c_out = weight.shape[1], weight.shape[2]
    if g == 0 or p == 0 or c_out == 0:
        return
    block_m = 64
    block_n = _block(c_out, 16, 64)
    block_k = _block(c_in, 16, 32)
    grid = (_triton.cdiv(p, block_m), _triton.cdiv(c_out, block_n), g)
    kernel[grid](
        source,
        weight,
        out,
        src_rows,
        dst_rows,
        counts,
        p,
        c_in,
        c_out,
        weight.stride(0),
        weight.stride(1),
        weight.stride(2),
        BLOCK_M=block_m,
        BLOCK_N=block_n,
        BLOCK_K=block_k,
        IEEE=source.dtype == torch.float32,
    )


__all__ = ["available", "gather_mm_scatter"]
