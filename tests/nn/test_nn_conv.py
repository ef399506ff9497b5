"""Sparse convolution against dense torch conv3d / conv_transpose3d at the occupied sites."""

from __future__ import annotations

import gc
import os
import subprocess
import sys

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
    TorchKernelMap,
    count_flops,
    functional,
    sparse_conv,
)
from ggsd.synthetic.rooms import box_room_cloud


@pytest.fixture(params=["grouped", "loop", "stacked"])
def strategy(request):
    """Runs the test with each torch strategy as what ``backend="auto"`` (the modules') means."""
    with functional.use_implementation(request.param):
        yield request.param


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
def test_conv_equals_dense(rng, kernel_size, stride, dilation, tensor_stride, strategy):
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
def test_transposed_equals_dense(rng, tensor_stride, strategy):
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
def test_gradcheck(rng, transposed, kernel_size, strategy):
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


def test_autocast_cpu_bfloat16(rng, strategy):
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


# -- the grouped and loop strategies against a per-offset reference ------------------------------


class Int64Map:
    """A duck-typed kernel map in the full (every offset stored, int64) format.

    ``sparse_conv`` reads only ``volume``, ``identity_offset``, ``num_in``, ``num_out``,
    ``in_rows`` (its device) and ``pairs(k)``; this stands for any map whose indices are int64.
    """

    def __init__(self, kmap):
        offsets = [kmap.pairs(k) for k in range(kmap.volume)]
        self.identity_offset = kmap.identity_offset
        self.num_in, self.num_out = kmap.num_in, kmap.num_out
        self.in_rows = torch.cat([i for i, _ in offsets]).long()
        self.out_rows = torch.cat([o for _, o in offsets]).long()
        starts = [0]
        for i, _ in offsets:
            starts.append(starts[-1] + len(i))
        self.starts = tuple(starts)

    @property
    def volume(self):
        return len(self.starts) - 1

    def pairs(self, k):
        lo, hi = self.starts[k], self.starts[k + 1]
        return self.in_rows[lo:hi], self.out_rows[lo:hi]


def reference_conv(features, weight, kmap):
    """The per-offset loop: ``out[o] += features[i] @ W[k]`` over every logical pair."""
    out = features.new_zeros(kmap.num_out, weight.shape[2])
    for k in range(kmap.volume):
        in_rows, out_rows = kmap.pairs(k)
        out.index_add_(0, out_rows.long(), features[in_rows.long()] @ weight[k])
    return out


def assert_matches_reference(features, weight, kmap, backend, msg=None):
    """``sparse_conv`` on ``backend`` equals the per-offset loop, its output and the gradients
    of ``out.square().sum()`` with respect to ``features`` and ``weight``, to 1e-12."""
    out = sparse_conv(features, weight, kmap, backend=backend)
    expected = reference_conv(features, weight, kmap)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12, msg=msg)
    got = torch.autograd.grad(out.square().sum(), (features, weight))
    want = torch.autograd.grad(expected.square().sum(), (features, weight))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12, msg=msg)
    return want


def conv_maps(rng):
    """Maps of every convolution type on one small random cloud: name → map."""
    coords = random_sites(rng, 300, 7, 2)
    x = SparseTensor(torch.zeros(len(coords), 1), coords)
    ctx = x.context
    keys = {
        "submanifold k3": MapKey(1, 3),
        "submanifold k5": MapKey(1, 5),
        "dilated k3": MapKey(1, 3, 1, 2),
        "submanifold k2": MapKey(1, 2),
        "strided k2 s2": MapKey(1, 2, 2),
        "strided k3 s2": MapKey(1, 3, 2),
        "transposed k2 s2": MapKey(2, 2, 2, 1, True),
    }
    return {name: ctx.kernel_map(key) for name, key in keys.items()}


@pytest.fixture
def small_groups(monkeypatch):
    """Groups of at most 64 padded rows and no padding allowed: many groups per map; stacks
    of patterns shared by 2 rows and chunks of one row: stacks and rest in every small map."""
    monkeypatch.setattr(functional, "_MAX_GROUP_ROWS", 64)
    monkeypatch.setattr(functional, "_MAX_PADDING", 0.0)
    monkeypatch.setattr(functional, "_MIN_STACK_ROWS", 2)
    monkeypatch.setattr(functional, "_STACK_CHUNK", 1)


@pytest.fixture(params=[(2, 1), (2, 64), (3, 1 << 18)])
def small_stacks(request, monkeypatch):
    """Stacks of patterns shared by 2 or 3 rows, in chunks of 1 row, a few, or whole stacks;
    the 5³ kernel stacked too (two key words per pattern)."""
    rows, chunk = request.param
    monkeypatch.setattr(functional, "_MIN_STACK_ROWS", rows)
    monkeypatch.setattr(functional, "_STACK_CHUNK", chunk)
    monkeypatch.setattr(functional, "_MAX_STACK_VOLUME", 125)


@pytest.fixture(params=[False, True], ids=["exact", "padded-parallel"])
def any_stacks(request, small_stacks, monkeypatch):
    """small_stacks, and with ``True`` the large-map paths on these small maps too: padded
    stacks and parallel chunks on every map side, two threads. Yields that flag."""
    if not request.param:
        yield False
        return
    monkeypatch.setattr(functional, "_MIN_PADDED_ROWS", 1)
    monkeypatch.setattr(functional, "_MIN_PARALLEL_ROWS", 1)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield True
    torch.set_num_threads(threads)


@pytest.mark.parametrize("deterministic", [False, True])
@pytest.mark.parametrize("backend", ["grouped", "loop", "stacked"])
def test_backends_equal_reference(rng, backend, deterministic):
    torch.manual_seed(2)
    for name, kmap in conv_maps(rng).items():
        features = torch.randn(kmap.num_in, 4, dtype=torch.float64, requires_grad=True)
        weight = torch.randn(kmap.volume, 4, 3, dtype=torch.float64, requires_grad=True)
        grad = torch.randn(kmap.num_out, 3, dtype=torch.float64)
        out = sparse_conv(features, weight, kmap, backend=backend, deterministic=deterministic)
        expected = reference_conv(features, weight, kmap)
        torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12, msg=name)
        got = torch.autograd.grad(out, (features, weight), grad)
        want = torch.autograd.grad(expected, (features, weight), grad)
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12, msg=name)


def test_grouped_with_many_small_groups(rng, small_groups):
    torch.manual_seed(3)
    for name, kmap in conv_maps(rng).items():
        plan = functional._plan(kmap)
        groups = functional._groups(plan, kmap)
        if len(plan.pairs) > 1:
            assert len(groups) > 1, name
        assert sorted(k for g in groups for k in g.offsets) == [k for k, _, _ in plan.pairs]
        features = torch.randn(kmap.num_in, 2, dtype=torch.float64, requires_grad=True)
        weight = torch.randn(kmap.volume, 2, 5, dtype=torch.float64, requires_grad=True)
        assert_matches_reference(features, weight, kmap, "grouped", msg=name)


def stacked_pairs(stacking):
    """The (k, source, destination) triples a stacking sums, each once (stacks, then the rest)."""
    triples = []
    for stack in stacking.stacks:
        rows = stacking.order[stack.start : stack.start + stack.sources.shape[0]]
        real = torch.ones(stack.sources.numel(), dtype=torch.bool)
        if stack.padding is not None:
            assert torch.equal(
                stack.sources.view(-1)[stack.padding], torch.zeros_like(stack.padding)
            )
            real[stack.padding] = False
        real = real.view(stack.sources.shape)
        for j, k in enumerate(stack.offsets.tolist()):
            kept = real[:, j]
            sources, dst = stack.sources[kept, j].tolist(), rows[kept].tolist()
            triples += [(k, s, d) for s, d in zip(sources, dst)]
    for k, src, dst in stacking.pairs:
        triples += [(k, s, d) for s, d in zip(src.tolist(), dst.tolist())]
    return triples


def test_stacking_covers_every_pair_once(rng, any_stacks):
    padded = 0
    for name, kmap in conv_maps(rng).items():
        plan = functional._plan(kmap)
        for transpose in (False, True):
            stacking = functional._stacking(plan, kmap, transpose)
            assert functional._stacking(plan, kmap, transpose) is stacking  # built once
            num_dst = kmap.num_in if transpose else kmap.num_out
            assert sorted(stacking.order.tolist()) == list(range(num_dst)), name
            assert torch.equal(stacking.order[stacking.position], torch.arange(num_dst))
            expected = []
            for k in range(kmap.volume):
                in_rows, out_rows = kmap.pairs(k)
                src, dst = (out_rows, in_rows) if transpose else (in_rows, out_rows)
                expected += [(k, s, d) for s, d in zip(src.tolist(), dst.tolist())]
            got = stacked_pairs(stacking)
            assert len(got) == len(expected) and sorted(got) == sorted(expected), name
            # Stacks of distinct offsets, at least _MIN_STACK_ROWS rows each, before the rest.
            end = 0
            for stack in stacking.stacks:
                assert stack.start == end
                assert stack.sources.shape[0] >= functional._MIN_STACK_ROWS
                assert len(set(stack.offsets.tolist())) == stack.offsets.numel()
                end += stack.sources.shape[0]
                if stack.padding is not None:
                    # A row's padding entries: at most _MAX_STACK_PADDING of its own pairs.
                    is_pad = torch.zeros(stack.sources.numel(), dtype=torch.bool)
                    is_pad[stack.padding] = True
                    pads = is_pad.view(stack.sources.shape).sum(1)
                    real = stack.offsets.numel() - pads
                    assert bool((pads <= functional._MAX_STACK_PADDING * real).all()), name
                    padded += int(pads.sum())
            assert stacking.rest == end
            if name == "submanifold k3" and functional._MIN_STACK_ROWS == 2 and not any_stacks:
                assert stacking.stacks and stacking.pairs  # both paths run below
    assert bool(padded) == any_stacks  # padding on the large-map path only


@pytest.mark.parametrize("transposed_map", [False, True])
def test_stacked_equals_reference(rng, any_stacks, transposed_map, monkeypatch):
    parts = []
    run_parts = functional.cpu_threads.run_parts

    def spy(fn, items):
        results = run_parts(fn, items)
        parts.append(len(results))
        return results

    monkeypatch.setattr(functional.cpu_threads, "run_parts", spy)
    torch.manual_seed(7)
    for name, kmap in conv_maps(rng).items():
        if transposed_map:  # the adjoint: a non-symmetric map of another shape
            kmap = kmap.transposed() if not kmap.symmetric else kmap
        features = torch.randn(kmap.num_in, 3, dtype=torch.float64, requires_grad=True)
        weight = torch.randn(kmap.volume, 3, 4, dtype=torch.float64, requires_grad=True)
        want = assert_matches_reference(features, weight, kmap, "stacked", msg=name)
        # Only one of the gradients asked for (the first layer's input needs none).
        (grad_w,) = torch.autograd.grad(
            sparse_conv(features.detach(), weight, kmap, backend="stacked").square().sum(),
            (weight,),
        )
        torch.testing.assert_close(grad_w, want[1], rtol=1e-12, atol=1e-12, msg=name)
    # The large-map path splits the chunks in two parts, where an OpenMP runtime runs them.
    two = any_stacks and functional.cpu_threads.parallel_parts(2) == 2
    assert (2 in parts) == two


@pytest.mark.parametrize("batch", [1, 40, 1 << 22], ids=["offset-each", "few", "one"])
@pytest.mark.parametrize("backend", ["loop", "stacked"])
def test_offset_sums_in_batches_equal_the_reference(rng, monkeypatch, batch, backend):
    # The offset-by-offset sums (the loop's, the stacked rest's) in batches of offsets: one
    # offset per batch, a few, or all at once; the rest on every map (stacks of 2+ rows).
    monkeypatch.setattr(functional, "_PAIR_BATCH", batch)
    monkeypatch.setattr(functional, "_MIN_STACK_ROWS", 2)
    torch.manual_seed(3)
    for name, kmap in conv_maps(rng).items():
        run = functional._plan(kmap).pair_run()
        width = 5
        batches = list(run.batches(width))
        assert [k for *_, offsets, _ in batches for k in offsets] == list(run.offsets), name
        end = 0
        for a, b, offsets, sizes in batches:
            assert a == end and b - a == sum(sizes), name
            assert len(offsets) == 1 or (b - a) * width <= batch, name
            end = b
        assert end == run.first.shape[0] == sum(run.sizes), name
        features = torch.randn(kmap.num_in, 2, dtype=torch.float64, requires_grad=True)
        weight = torch.randn(kmap.volume, 2, 3, dtype=torch.float64, requires_grad=True)
        assert_matches_reference(features, weight, kmap, backend, msg=name)


@pytest.mark.parametrize("threads", [1, 2])
def test_cpu_index_add_adds_a_rows_entries_in_call_order(threads):
    # What one scatter-add per batch of offsets relies on (see functional._scatter_add): on a
    # CPU, one index_add_ of several blocks equals the blocks added one after another, bitwise.
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        generator = torch.Generator().manual_seed(5)
        for rows, per_block in ((100, 60), (5000, 3000), (40000, 30000)):
            blocks = [torch.randperm(rows, generator=generator)[:per_block] for _ in range(4)]
            values = [
                torch.randn(per_block, 8, generator=generator) * 10.0**scale
                for scale in (-6, 0, 3, 7)
            ]
            one_by_one = torch.randn(rows, 8, generator=generator)
            at_once = one_by_one.clone()
            for r, v in zip(blocks, values):
                one_by_one.index_add_(0, r, v)
            at_once.index_add_(0, torch.cat(blocks), torch.cat(values))
            assert torch.equal(at_once, one_by_one), rows
    finally:
        torch.set_num_threads(before)


def test_stacked_on_a_surface_with_the_default_constants():
    # A room's surfaces at 2 cm: most sites see a plane's 9 neighbours, so the default
    # thresholds stack the k3 map's rows, and the strided maps' too.
    room = box_room_cloud(40_000, size=(1.2, 1.0, 0.6), seed=4)
    x = SparseTensor.from_points(room.points, voxel_size=0.02)
    torch.manual_seed(10)
    for key in (MapKey(1, 3), MapKey(1, 2, 2), MapKey(2, 2, 2, 1, True)):
        kmap = x.context.kernel_map(key)
        plan = functional._plan(kmap)
        for transpose in (False, True):
            stacking = functional._stacked(plan, kmap, transpose)
            assert stacking is not None and stacking.stacks, (key, transpose)
        features = torch.randn(kmap.num_in, 5, dtype=torch.float64, requires_grad=True)
        weight = torch.randn(kmap.volume, 5, 3, dtype=torch.float64, requires_grad=True)
        assert_matches_reference(features, weight, kmap, "stacked", msg=str(key))
    k5 = x.context.kernel_map(MapKey(1, 5))
    assert functional._stacked(functional._plan(k5), k5, False) is None  # above 3³: the loop


@pytest.mark.parametrize("parallel_rows", [1, 1 << 30])
@pytest.mark.parametrize("chunk", [1, 5000, 1 << 18])
def test_stacked_sums_a_stem_kernel_densely(monkeypatch, chunk, parallel_rows):
    # The stem: 5³ offsets over 3 colour channels, whose input needs no gradient; its chunks
    # in parallel parts (rows >= 1) or one after another.
    monkeypatch.setattr(functional, "_STACK_CHUNK", chunk)
    monkeypatch.setattr(functional, "_MIN_PARALLEL_ROWS", parallel_rows)
    room = box_room_cloud(20_000, size=(1.0, 0.8, 0.5), seed=5)
    x = SparseTensor.from_points(room.points, voxel_size=0.02)
    kmap = x.context.kernel_map(MapKey(1, 5))
    plan = functional._plan(kmap)
    table = functional._dense_table(plan, kmap, 3)
    assert table is not None and table.shape == (kmap.num_out, 125)
    assert functional._dense_table(plan, kmap, 3) is table  # built once per map
    assert functional._dense_table(plan, kmap, 9) is None  # 125 · 9 > _MAX_DENSE_ROW: the loop
    for k in (0, kmap.identity_offset, 77):
        in_rows, out_rows = kmap.pairs(k)
        want = torch.full((kmap.num_out,), kmap.num_in, dtype=torch.int32)
        want[out_rows.long()] = in_rows.int()
        assert torch.equal(table[:, k], want), k
    used = []
    for name in ("_sum_dense", "_weight_grad_dense", "_sum_loop", "_backward_loop"):
        original = getattr(functional, name)
        monkeypatch.setattr(
            functional, name, lambda *a, _f=original, _n=name, **kw: used.append(_n) or _f(*a, **kw)
        )
    torch.manual_seed(11)
    colors = torch.rand(kmap.num_in, 3, dtype=torch.float64)
    weight = torch.randn(125, 3, 6, dtype=torch.float64, requires_grad=True)
    out = sparse_conv(colors, weight, kmap, backend="stacked")
    expected = reference_conv(colors, weight, kmap)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)
    grad = torch.randn_like(expected)
    (got,) = torch.autograd.grad(out, (weight,), grad)
    (want,) = torch.autograd.grad(expected, (weight,), grad)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert used == ["_sum_dense", "_weight_grad_dense"]
    # An input that needs a gradient: the loop's backward, both gradients right.
    used.clear()
    features = colors.clone().requires_grad_(True)
    out = sparse_conv(features, weight, kmap, backend="stacked")
    got = torch.autograd.grad(out, (features, weight), grad)
    want = torch.autograd.grad(reference_conv(features, weight, kmap), (features, weight), grad)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12)
    assert used == ["_sum_dense", "_backward_loop"]
    # Under bfloat16 autocast: float32 accumulation, the operands' dtype out.
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = sparse_conv(colors.float(), weight.detach().float(), kmap, backend="stacked")
    assert low.dtype == torch.bfloat16
    scale = float(expected.detach().abs().max())
    torch.testing.assert_close(low.double(), expected.detach(), rtol=0.02, atol=0.02 * scale)


def test_stacked_under_autocast_bfloat16(rng, small_stacks):
    kmap = conv_maps(rng)["submanifold k3"]
    torch.manual_seed(9)
    features = torch.randn(kmap.num_in, 8, requires_grad=True)
    weight = torch.randn(kmap.volume, 8, 4, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = sparse_conv(features, weight, kmap, backend="stacked")
    assert out.dtype == torch.bfloat16
    expected = reference_conv(features.double(), weight.double(), kmap)
    scale = float(expected.detach().abs().max())
    torch.testing.assert_close(out.double(), expected, rtol=0.02, atol=0.02 * scale)
    grads = torch.autograd.grad(out.float().square().sum(), (features, weight))
    assert [g.dtype for g in grads] == [torch.float32, torch.float32]
    want = torch.autograd.grad(expected.square().sum(), (features, weight))
    for g, w in zip(grads, want):
        w = w.float()
        torch.testing.assert_close(g, w, rtol=0.05, atol=0.05 * float(w.abs().max()))


def test_stacked_float32_is_deterministic_and_close_to_the_loop(rng, any_stacks):
    kmap = conv_maps(rng)["submanifold k3"]
    torch.manual_seed(8)
    features = torch.randn(kmap.num_in, 16, requires_grad=True)
    weight = torch.randn(kmap.volume, 16, 8, requires_grad=True)
    runs = []
    for backend in ("stacked", "stacked", "loop"):
        out = sparse_conv(features, weight, kmap, backend=backend)
        runs.append((out.detach(), *torch.autograd.grad(out.square().sum(), (features, weight))))
    for a, b, c in zip(*runs):
        assert torch.equal(a, b)
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-4)


def test_grouping_bounds_the_padding(rng):
    kmap = conv_maps(rng)["submanifold k5"]
    plan = functional._plan(kmap)
    groups = functional._groups(plan, kmap)
    for group in groups:
        padded = group.in_rows.numel()
        assert sum(group.counts) >= (1 - functional._MAX_PADDING) * padded
        assert list(group.offsets) == sorted(group.offsets)
        for i, (k, n) in enumerate(zip(group.offsets, group.counts)):
            in_rows, out_rows = kmap.pairs(k)
            assert torch.equal(group.in_rows[i, :n], in_rows)
            assert torch.equal(group.out_rows[i, :n], out_rows)
            assert bool((group.in_rows[i, n:] == kmap.num_in).all())
            assert bool((group.out_rows[i, n:] == kmap.num_out).all())
    assert functional._groups(plan, kmap) is groups  # built once per map
    assert functional._plan(kmap) is plan


@pytest.mark.parametrize("backend", ["grouped", "loop", "stacked"])
@pytest.mark.parametrize("kernel_size", [3, 5])
def test_gradcheck_submanifold_backends(rng, backend, kernel_size, small_groups):
    coords = random_sites(rng, 30, 4, 1)
    x = SparseTensor(torch.zeros(len(coords), 1, dtype=torch.float64), coords)
    kmap = x.context.kernel_map(MapKey(1, kernel_size))
    features = torch.randn(kmap.num_in, 2, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(kmap.volume, 2, 1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda f, w: sparse_conv(f, w, kmap, backend=backend), (features, weight)
    )


@pytest.mark.parametrize("backend", ["grouped", "loop", "stacked"])
def test_int32_and_int64_maps_agree(rng, backend):
    torch.manual_seed(4)
    for name, kmap in conv_maps(rng).items():
        wide = Int64Map(kmap)
        assert wide.in_rows.dtype == torch.int64
        features = torch.randn(kmap.num_in, 3, dtype=torch.float64, requires_grad=True)
        weight = torch.randn(kmap.volume, 3, 2, dtype=torch.float64, requires_grad=True)
        a = sparse_conv(features, weight, kmap, backend=backend)
        b = sparse_conv(features, weight, wide, backend=backend)
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, msg=name)
        ga = torch.autograd.grad(a.sum(), (features, weight))
        gb = torch.autograd.grad(b.sum(), (features, weight))
        for g, h in zip(ga, gb):
            torch.testing.assert_close(g, h, rtol=1e-12, atol=1e-12, msg=name)


def hand_map(pairs_per_offset, num_in, num_out):
    """A full int32 TorchKernelMap from per-offset lists of (in, out) pairs."""
    ins = [i for pairs in pairs_per_offset for i, _ in pairs]
    outs = [o for pairs in pairs_per_offset for _, o in pairs]
    starts = [0]
    for pairs in pairs_per_offset:
        starts.append(starts[-1] + len(pairs))
    return TorchKernelMap(
        torch.tensor(ins, dtype=torch.int32),
        torch.tensor(outs, dtype=torch.int32),
        tuple(starts),
        num_in,
        num_out,
    )


@pytest.mark.parametrize("backend", ["grouped", "loop", "stacked"])
def test_empty_offsets_and_empty_maps(backend):
    torch.manual_seed(5)
    # Offsets 0, 2, 3, 7 have no pairs; offset 5 has one.
    pairs = [[], [(0, 1), (2, 0), (3, 3)], [], [], [(1, 1), (3, 0)], [(2, 2)], [(0, 0)], []]
    maps = {"some empty": hand_map(pairs, 4, 5), "no pairs": hand_map([[]] * 8, 4, 5)}
    maps["no rows"] = hand_map([[]] * 8, 0, 0)
    for name, kmap in maps.items():
        features = torch.randn(kmap.num_in, 3, dtype=torch.float64, requires_grad=True)
        weight = torch.randn(8, 3, 2, dtype=torch.float64, requires_grad=True)
        bias = torch.randn(2, dtype=torch.float64, requires_grad=True)
        out = sparse_conv(features, weight, kmap, bias, backend=backend)
        expected = reference_conv(features, weight, kmap) + bias
        torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12, msg=name)
        grads = torch.autograd.grad(out.sum(), (features, weight, bias), allow_unused=True)
        wants = torch.autograd.grad(expected.sum(), (features, weight, bias), allow_unused=True)
        for g, w in zip(grads, wants):
            torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12, msg=name)
        with count_flops() as flops:
            sparse_conv(features, weight, kmap, backend=backend)
        logical = sum(len(p) for p in pairs) if name == "some empty" else 0
        assert flops.flops == 2 * logical * 3 * 2


@pytest.mark.parametrize("backend", ["grouped", "loop", "stacked"])
def test_autocast_bfloat16_accumulates_in_float32(backend, small_groups):
    # A dense 5³ block: its centre row sums 125 products (k5 submanifold). The identity's product
    # is 1; each of the 124 others is 2⁻⁹, below half a bfloat16 ulp of 1 (2⁻⁸): a bfloat16
    # accumulator starting from 1 would stay at 1, a float32 one reaches 1 + 124·2⁻⁹, which
    # bfloat16 represents exactly. Small groups: the CPU's index_add_ may sum one call's rows for
    # a destination in float32 before adding them, so each offset must be its own scatter.
    axis = np.arange(5)
    cells = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    coords = np.concatenate([np.zeros((125, 1), np.int32), cells.astype(np.int32)], axis=1)
    x = SparseTensor(torch.ones(125, 1), coords)
    kmap = x.context.kernel_map(MapKey(1, 5))
    assert kmap.identity_offset == 62
    weight = torch.full((125, 1, 1), 2.0**-9, requires_grad=True)
    with torch.no_grad():
        weight[62] = 1.0
    features = torch.ones(125, 1, requires_grad=True)
    centre = int(np.flatnonzero((cells == 2).all(axis=1))[0])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = sparse_conv(features, weight, kmap, backend=backend)
    assert out.dtype == torch.bfloat16
    assert float(out[centre].detach()) == 1 + 124 * 2.0**-9
    (grad,) = torch.autograd.grad(out.sum(), features)
    assert grad.dtype == torch.float32
    assert float(grad[centre]) == 1 + 124 * 2.0**-9  # the backward accumulates in float32 too


def test_deterministic_scatter_is_collision_free_and_repeatable(rng, monkeypatch):
    kmap = conv_maps(rng)["submanifold k3"]
    torch.manual_seed(6)
    features = torch.randn(kmap.num_in, 8, requires_grad=True)
    weight = torch.randn(kmap.volume, 8, 8, requires_grad=True)
    default = sparse_conv(features, weight, kmap, backend="grouped", deterministic=False)
    calls = []
    original = torch.Tensor.index_add_

    def spy(self, dim, index, source, **kwargs):
        calls.append(bool(torch.unique(index).numel() == index.numel()))
        return original(self, dim, index, source, **kwargs)

    monkeypatch.setattr(torch.Tensor, "index_add_", spy)
    runs = []
    for _ in range(2):
        out = sparse_conv(features, weight, kmap, backend="grouped", deterministic=True)
        grads = torch.autograd.grad(out.square().sum(), (features, weight))
        runs.append((out.detach(), *grads))
    assert calls and all(calls)  # every scatter had distinct destination rows
    for a, b in zip(*runs):
        assert torch.equal(a, b)
    torch.testing.assert_close(runs[0][0], default.detach(), rtol=1e-5, atol=1e-5)
    calls.clear()
    torch.use_deterministic_algorithms(True)
    try:
        follows = sparse_conv(features, weight, kmap, backend="grouped")
    finally:
        torch.use_deterministic_algorithms(False)
    assert calls and all(calls) and torch.equal(follows, runs[0][0])
    calls.clear()
    sparse_conv(features, weight, kmap, backend="grouped", deterministic=False)
    assert not all(calls)  # the default scatters a whole group at once


def test_plan_is_cached_per_map_and_dropped_with_it(rng):
    coords = random_sites(rng, 200, 6, 1)
    x = SparseTensor(torch.randn(len(coords), 4), coords)
    kmap = x.context.kernel_map(MapKey(1, 3))
    plan = functional._plan(kmap)
    assert functional._plan(kmap) is plan
    key = id(kmap)
    del x, kmap
    gc.collect()
    assert key not in functional._PLANS


def test_sparse_conv_rejects_bad_arguments(rng):
    kmap = conv_maps(rng)["submanifold k3"]
    features = torch.randn(kmap.num_in, 4)
    weight = torch.randn(27, 4, 2)
    with pytest.raises(ValueError, match="backend"):
        sparse_conv(features, weight, kmap, backend="cuda")
    with pytest.raises(ValueError, match="C_in = 3"):
        sparse_conv(features, torch.randn(27, 3, 2), kmap)
    with pytest.raises(ValueError, match="offsets"):
        sparse_conv(features, torch.randn(8, 4, 2), kmap)
    with pytest.raises(ValueError, match="rows"):
        sparse_conv(features[1:], weight, kmap)
    with pytest.raises(ValueError, match="bias"):
        sparse_conv(features, weight, kmap, torch.zeros(3))
    with pytest.raises(TypeError, match="floating-point"):
        sparse_conv(features.long(), weight, kmap)
    with pytest.raises(TypeError, match="dtype"):
        sparse_conv(features.double(), weight, kmap)


def test_use_implementation_selects_what_auto_runs(rng, monkeypatch):
    kmap = conv_maps(rng)["submanifold k3"]
    features, weight = torch.randn(kmap.num_in, 2), torch.randn(27, 2, 2)
    monkeypatch.setattr(functional, "_MIN_STACK_ROWS", 1)  # every row stacked
    used = []
    for name in ("_sum_loop", "_sum_grouped", "_sum_stacked"):
        original = getattr(functional, name)

        def spy(*args, _name=name, _original=original):
            used.append(_name)
            return _original(*args)

        monkeypatch.setattr(functional, name, spy)
    sparse_conv(features, weight, kmap)  # the CPU's default
    with functional.use_implementation("grouped"):
        sparse_conv(features, weight, kmap)
        sparse_conv(features, weight, kmap, backend="loop")  # an explicit choice wins
        with functional.use_implementation("auto"):  # keeps the enclosing choice
            sparse_conv(features, weight, kmap)
    sparse_conv(features, weight, kmap)
    assert used == ["_sum_stacked", "_sum_grouped", "_sum_loop", "_sum_grouped", "_sum_stacked"]
    assert functional._strategy("auto", "cuda") == "grouped"
    assert functional._strategy("auto", "cpu") == "stacked"
    with pytest.raises(ValueError, match="implementation"):
        with functional.use_implementation("fast"):
            pass


def test_matmul_out_dtype_falls_back_where_refused(monkeypatch):
    # The CPU has no out_dtype matmul: the first refusal clears the flag, the result is the cast.
    monkeypatch.setattr(functional, "_OUT_DTYPE_MATMUL", {"cpu": True})
    a, b = torch.randn(3, 5, 4).bfloat16(), torch.randn(3, 4, 2).bfloat16()
    got = functional._matmul(a, b, torch.float32)
    assert got.dtype == torch.float32 and torch.equal(got, torch.bmm(a, b).float())
    assert functional._OUT_DTYPE_MATMUL == {"cpu": False}
    got = functional._matmul(a[0], b[0], torch.float32)
    assert torch.equal(got, (a[0] @ b[0]).float())


TRITON_CHECK = """
import os
os.environ["TRITON_INTERPRET"] = "1"  # before Triton's first import: kernels run on CPU tensors
import numpy as np, torch
from ggsd.nn import MapKey, SparseTensor, sparse_conv
rng = np.random.default_rng(0)
coords = np.unique(
    np.concatenate([rng.integers(0, 2, (40, 1)), rng.integers(0, 4, (40, 3))], 1), axis=0
).astype(np.int32)
x = SparseTensor(torch.zeros(len(coords), 1), coords)
x.context.kernel_map(MapKey(1, 2, 2))
worst = 0.0
for key in (MapKey(1, 3), MapKey(2, 2, 2, 1, True)):
    kmap = x.context.kernel_map(key)
    cases = ((torch.float32, 3, 5), (torch.float32, 20, 40), (torch.float16, 16, 9))
    for dtype, c_in, c_out in cases:
        f = torch.randn(kmap.num_in, c_in, dtype=dtype, requires_grad=True)
        w = torch.randn(kmap.volume, c_in, c_out, dtype=dtype, requires_grad=True)
        g = torch.randn(kmap.num_out, c_out, dtype=dtype)
        out = sparse_conv(f, w, kmap, backend="triton")
        assert out.dtype == dtype
        got = [out, *torch.autograd.grad(out, (f, w), g)]
        f64, w64 = f.detach().double().requires_grad_(), w.detach().double().requires_grad_()
        ref = sparse_conv(f64, w64, kmap, backend="loop")
        want = [ref, *torch.autograd.grad(ref, (f64, w64), g.double())]
        for a, b in zip(got, want):
            error = float((a.detach().double() - b).abs().max() / (1 + b.abs().max()))
            worst = max(worst, error / (1e-3 if dtype == torch.float16 else 1e-5))
print("worst", worst)
"""


@pytest.mark.slow  # Triton's interpreter: about 40 s on two shared cores
def test_triton_backend_under_the_interpreter():
    pytest.importorskip("triton")
    run = subprocess.run(
        [sys.executable, "-c", TRITON_CHECK], capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stderr[-3000:]
    worst = float(run.stdout.split()[-1])
    # Errors in units of 1e-3 (float16 operands) / 1e-5 (float32) of the largest value.
    assert worst < 1.0


def test_triton_backend_refuses_what_it_cannot_run(rng):
    kmap = conv_maps(rng)["submanifold k3"]
    features, weight = torch.randn(kmap.num_in, 2), torch.randn(27, 2, 2)
    with pytest.raises(TypeError, match="triton"):
        sparse_conv(features.double(), weight.double(), kmap, backend="triton")
    if not torch.cuda.is_available() and os.environ.get("TRITON_INTERPRET") != "1":
        with pytest.raises(ValueError, match="CUDA"):
            sparse_conv(features, weight, kmap, backend="triton")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("backend", ["grouped", "triton"])
def test_cuda_backends_match_the_loop(rng, backend):
    if backend == "triton":
        pytest.importorskip("triton")
    torch.manual_seed(7)
    for name, cpu_map in conv_maps(rng).items():
        kmap = cpu_map.to("cuda")
        features = torch.randn(kmap.num_in, 32, device="cuda", requires_grad=True)
        weight = torch.randn(kmap.volume, 32, 16, device="cuda", requires_grad=True)
        for dtype, tolerance in (
            (torch.float32, 1e-4),
            (torch.bfloat16, 3e-2),
            (torch.float16, 5e-3),
        ):
            results = []
            for b in (backend, "loop"):
                with torch.autocast("cuda", dtype=dtype, enabled=dtype != torch.float32):
                    out = sparse_conv(features, weight, kmap, backend=b)
                assert out.dtype == dtype
                grads = torch.autograd.grad(out.float().square().sum(), (features, weight))
                results.append((out.float(), *grads))
            for got, want in zip(*results):
                scale = 1 + float(want.abs().max())
                assert float((got - want).abs().max()) <= tolerance * scale, (name, dtype)
        if backend == "grouped":
            runs = [
                sparse_conv(features, weight, kmap, backend=backend, deterministic=True)
                for _ in range(2)
            ]
            assert torch.equal(runs[0], runs[1]), name


@pytest.mark.parametrize("backend", ["grouped", "loop", "stacked"])
def test_backward_of_a_row_strided_gradient(rng, backend):
    # The gradient of one part of a concatenation arrives as a view with a row stride of the
    # whole: every strategy must read it as the values it holds.
    kmap = conv_maps(rng)["submanifold k3"]
    torch.manual_seed(12)
    features = torch.randn(kmap.num_in, 4, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(kmap.volume, 4, 3, dtype=torch.float64, requires_grad=True)
    other = torch.randn(kmap.num_out, 5, dtype=torch.float64)
    out = torch.cat([sparse_conv(features, weight, kmap, backend=backend), other], dim=1)
    expected = torch.cat([reference_conv(features, weight, kmap), other], dim=1)
    grad = torch.randn_like(expected)
    got = torch.autograd.grad(out, (features, weight), grad)
    want = torch.autograd.grad(expected, (features, weight), grad)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12)


def test_dense_sums_of_sparse_and_empty_stem_maps():
    # A 5³ map (no identity offset) with a few pairs, none, and no rows at all: the dense sums
    # and their weight gradient against the reference, every output row's absent offsets read
    # the zero row.
    torch.manual_seed(13)
    pairs = [[] for _ in range(125)]
    pairs[3], pairs[64], pairs[124] = [(0, 1), (2, 0)], [(1, 1)], [(2, 2), (0, 0)]
    maps = {"few": hand_map(pairs, 3, 4), "none": hand_map([[]] * 125, 3, 4)}
    maps["no rows"] = hand_map([[]] * 125, 0, 0)
    for name, kmap in maps.items():
        assert functional._dense_table(functional._plan(kmap), kmap, 3) is not None, name
        colors = torch.rand(kmap.num_in, 3, dtype=torch.float64)
        weight = torch.randn(125, 3, 2, dtype=torch.float64, requires_grad=True)
        out = sparse_conv(colors, weight, kmap, backend="stacked")
        expected = reference_conv(colors, weight, kmap)
        torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12, msg=name)
        (got,) = torch.autograd.grad(out.sum(), (weight,))
        (want,) = torch.autograd.grad(expected.sum(), (weight,))
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12, msg=name)
