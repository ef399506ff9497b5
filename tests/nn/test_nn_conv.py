"""Sparse convolution against dense torch conv3d / conv_transpose3d at the occupied sites."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ggsd import geom
from ggsd.nn import (
    MapKey,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    count_flops,
    sparse_conv,
)


def random_sites(rng, n, extent, batches, tensor_stride=1):
    """Unique sorted [b, x, y, z] in 0..extent (units of tensor_stride)."""
    cells = rng.integers(0, extent, size=(n, 3)) * tensor_stride
    b = rng.integers(0, batches, size=(n, 1))
    return np.unique(np.concatenate([b, cells], axis=1), axis=0).astype(np.int32)


def dense_grid(coords, features, batches, size, tensor_stride):
    grid = torch.zeros(batches, features.shape[1], size, size, size, dtype=features.dtype)
    c = torch.from_numpy(coords.astype(np.int64))
    x, y, z = (c[:, 1:] // tensor_stride).unbind(1)
    grid[c[:, 0], :, x, y, z] = features
    return grid


def torch_weight(weight, k, transposed=False):
    # ggsd (K, Cin, Cout) with offset index x + k·y + k²·z → torch (Cout, Cin, kx, ky, kz)
    # (conv_transpose3d: (Cin, Cout, kx, ky, kz)).
    w = weight.reshape(k, k, k, weight.shape[1], weight.shape[2])  # [z, y, x, in, out]
    return w.permute(3, 4, 2, 1, 0) if transposed else w.permute(4, 3, 2, 1, 0)


def at_sites(dense, coords, tensor_stride):
    c = torch.from_numpy(coords.astype(np.int64))
    x, y, z = (c[:, 1:] // tensor_stride).unbind(1)
    return dense[c[:, 0], :, x, y, z]


@pytest.mark.parametrize(
    ("kernel_size", "stride", "dilation", "tensor_stride"),
    [
        (3, 1, 1, 1),
        (3, 1, 2, 1),
        (2, 1, 1, 1),
        (5, 1, 1, 1),
        (2, 2, 1, 1),
        (3, 2, 1, 1),
        (2, 2, 1, 2),
        (3, 1, 1, 4),
        (1, 2, 1, 1),
    ],
)
def test_conv_equals_dense(rng, kernel_size, stride, dilation, tensor_stride):
    torch.manual_seed(0)
    size, batches, c_in, c_out = 12, 3, 5, 7
    coords = random_sites(rng, 500, size, batches, tensor_stride)
    features = torch.randn(len(coords), c_in, dtype=torch.float64)
    conv = SparseConv3d(c_in, c_out, kernel_size, stride=stride, dilation=dilation, bias=True)
    conv = conv.double()
    ctx_x = SparseTensor(features, coords) if tensor_stride == 1 else None
    if ctx_x is None:
        # Build a context at tensor stride 1, then register the coarse coords by hand.
        base = SparseTensor(torch.zeros(len(coords), 1, dtype=torch.float64), coords)
        base.context.coords[tensor_stride] = base.context.coords.pop(1)
        base.context.coords[1] = torch.zeros(0, 4, dtype=torch.int32)
        ctx_x = SparseTensor(features, tensor_stride=tensor_stride, context=base.context)
    out = conv(ctx_x)
    assert out.tensor_stride == tensor_stride * stride
    k, d = kernel_size, dilation
    pad = d * (k - 1) // 2 if k % 2 else 0
    margin = d * (k - 1)
    grid = dense_grid(coords, features, batches, size + margin, tensor_stride)
    dense = F.conv3d(
        grid, torch_weight(conv.weight, k), conv.bias, stride=stride, padding=pad, dilation=d
    )
    out_coords = out.coords.numpy()
    expected_coords = geom.downsample(coords, tensor_stride=tensor_stride, stride=stride)
    np.testing.assert_array_equal(out_coords, expected_coords if stride > 1 else coords)
    expected = at_sites(dense, out_coords, tensor_stride * stride)
    torch.testing.assert_close(out.features, expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("tensor_stride", [2, 4])
def test_transposed_equals_dense(rng, tensor_stride):
    torch.manual_seed(1)
    fine_stride = tensor_stride // 2
    size, batches, c_in, c_out = 16, 2, 6, 3
    fine = random_sites(rng, 700, size // fine_stride, batches, fine_stride)
    x = SparseTensor(torch.zeros(len(fine), 1, dtype=torch.float64), fine)
    ctx = x.context
    if fine_stride != 1:
        ctx.coords[fine_stride] = ctx.coords.pop(1)
        ctx.coords[1] = torch.zeros(0, 4, dtype=torch.int32)
    coarse = geom.downsample(fine, tensor_stride=fine_stride, stride=2)
    ctx.coords[tensor_stride] = torch.from_numpy(coarse)
    features = torch.randn(len(coarse), c_in, dtype=torch.float64)
    up = SparseConvTranspose3d(c_in, c_out, 2, stride=2).double()
    out = up(SparseTensor(features, tensor_stride=tensor_stride, context=ctx))
    assert out.tensor_stride == fine_stride and out.num_sites == len(fine)
    grid = dense_grid(coarse, features, batches, size // tensor_stride, tensor_stride)
    dense = F.conv_transpose3d(grid, torch_weight(up.weight, 2, transposed=True), stride=2)
    expected = at_sites(dense, fine, fine_stride)
    torch.testing.assert_close(out.features, expected, rtol=1e-10, atol=1e-10)


def test_stride2_then_transposed_roundtrip_shapes(rng):
    coords = random_sites(rng, 2000, 30, 2)
    x = SparseTensor(torch.randn(len(coords), 9), coords)
    down = SparseConv3d(9, 11, 2, stride=2)(x)
    up = SparseConvTranspose3d(11, 4)(down)
    assert up.num_sites == x.num_sites and up.features.shape == (len(coords), 4)
    assert up.context is x.context and set(x.context.coords) == {1, 2}


@pytest.mark.parametrize("transposed", [False, True])
@pytest.mark.parametrize("kernel_size", [2, 3])
def test_gradcheck(rng, transposed, kernel_size):
    coords = random_sites(rng, 40, 4, 2)
    x = SparseTensor(torch.zeros(len(coords), 1, dtype=torch.float64), coords)
    if transposed:
        key_down = MapKey(1, kernel_size, 2)
        x.context.kernel_map(key_down)  # defines the stride-2 coordinates
        kmap = x.context.kernel_map(MapKey(2, kernel_size, 2, 1, True))
    else:
        kmap = x.context.kernel_map(MapKey(1, kernel_size, 1 if kernel_size == 3 else 2))
    features = torch.randn(kmap.num_in, 3, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(kernel_size**3, 3, 2, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda f, w, b: sparse_conv(f, w, kmap, b), (features, weight, bias)
    )


def test_identity_offset_is_used_and_correct(rng):
    coords = random_sites(rng, 300, 8, 2)
    x = SparseTensor(torch.zeros(len(coords), 1), coords)
    kmap = x.context.kernel_map(MapKey(1, 3))
    assert kmap.identity_offset == 13
    kmap2 = x.context.kernel_map(MapKey(1, 3, 1, 2))
    assert kmap2.identity_offset == 13
    assert x.context.kernel_map(MapKey(1, 2)).identity_offset == -1


def test_flop_count(rng):
    coords = random_sites(rng, 300, 8, 1)
    x = SparseTensor(torch.randn(len(coords), 4), coords)
    conv = SparseConv3d(4, 6, 3)
    with count_flops() as flops:
        conv(x)
    kmap = x.context.kernel_map(MapKey(1, 3))
    assert flops.flops == 2 * kmap.num_pairs * 4 * 6
    assert sum(m[0] for m in flops.matmuls) == kmap.num_pairs


def test_conv_reuses_cached_map(rng):
    coords = random_sites(rng, 300, 8, 1)
    x = SparseTensor(torch.randn(len(coords), 4), coords)
    SparseConv3d(4, 4)(x)
    first = x.context.maps[MapKey(1, 3)]
    SparseConv3d(4, 4)(x)
    assert x.context.maps[MapKey(1, 3)] is first and len(x.context.maps) == 1


def test_autocast_cpu_bfloat16(rng):
    coords = random_sites(rng, 300, 8, 2)
    x = SparseTensor(torch.randn(len(coords), 4), coords)
    conv = SparseConv3d(4, 6, 3)
    reference = conv(x).features
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(x).features
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), reference, rtol=0.05, atol=0.05)
    out.float().sum().backward()
    assert conv.weight.grad is not None and conv.weight.grad.dtype == torch.float32


def test_device(device, rng):
    coords = random_sites(rng, 300, 8, 2)
    x = SparseTensor(torch.randn(len(coords), 4), coords)
    conv = SparseConv3d(4, 6, 3)
    expected = conv(x).features
    moved = x.to(device)
    got = conv.to(device)(moved).features
    assert got.device.type == device
    torch.testing.assert_close(got.cpu(), expected, rtol=1e-4, atol=1e-4)
