"""Torch kernel maps (ggsd.nn.kernel_map) against the Rust maps, and the lean TorchKernelMap."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from ggsd import geom
from ggsd.errors import GeomError, ShapeError
from ggsd.nn import MapKey, SparseContext, SparseTensor, TorchKernelMap, build_backbone
from ggsd.nn.kernel_map import (
    BATCH_MAX,
    COORD_MAX,
    COORD_MIN,
    build_kernel_map,
    build_transposed_kernel_map,
    downsample,
    pack_coords,
    unpack_keys,
)


def logical(kmap):
    """(in_rows, out_rows, starts) int64 of every logical pair, in order (the Rust layout)."""
    ins, outs, starts = [], [], [0]
    for k in range(kmap.volume):
        i, o = kmap.pairs(k)
        ins.append(np.asarray(i.cpu(), np.int64))
        outs.append(np.asarray(o.cpu(), np.int64))
        starts.append(starts[-1] + len(ins[-1]))
    return np.concatenate(ins), np.concatenate(outs), np.array(starts)


def assert_same_map(torch_map, rust_map):
    """Exactly the Rust map's pairs, in its order."""
    in_rows, out_rows, starts = logical(torch_map)
    np.testing.assert_array_equal(starts, rust_map.starts)
    np.testing.assert_array_equal(in_rows, rust_map.in_rows)
    np.testing.assert_array_equal(out_rows, rust_map.out_rows)
    assert torch_map.num_pairs == rust_map.num_pairs
    assert torch_map.num_out == rust_map.out_coords.shape[0]


def random_sites(rng, n, extent, batches, tensor_stride=1):
    """Unique sites in ``batches`` scenes, multiples of ``tensor_stride``, in random row order."""
    raw = np.concatenate(
        [rng.integers(0, batches, (n, 1)), rng.integers(-extent, extent, (n, 3)) * tensor_stride],
        axis=1,
    )
    unique = np.unique(raw, axis=0).astype(np.int32)
    return unique[rng.permutation(len(unique))]


def both(coords, **kw):
    return build_kernel_map(torch.from_numpy(coords), **kw), geom.kernel_map(coords, **kw)


PARAMS = [
    # (kernel_size, stride, dilation, tensor_stride)
    (1, 1, 1, 1),
    (2, 1, 1, 1),
    (2, 2, 1, 1),
    (2, 2, 1, 4),
    (3, 1, 1, 1),
    (3, 1, 1, 2),
    (3, 1, 2, 1),
    (3, 2, 1, 1),
    (5, 1, 1, 1),
    (5, 1, 2, 1),
    (5, 1, 3, 2),
    (4, 1, 1, 1),
]


@pytest.mark.parametrize("params", PARAMS)
@pytest.mark.parametrize("sorted_rows", [True, False])
def test_random_clouds_equal_rust(params, sorted_rows):
    k, s, d, ts = params
    rng = np.random.default_rng(k * 100 + s * 10 + d + ts)
    coords = random_sites(rng, 400, 6, 3, ts)
    if sorted_rows:
        coords = coords[np.lexsort(coords.T[::-1])]
    got, want = both(coords, kernel_size=k, stride=s, dilation=d, tensor_stride=ts)
    assert_same_map(got, want)
    if s > 1:
        out = downsample(torch.from_numpy(coords), tensor_stride=ts, stride=s)
        np.testing.assert_array_equal(out.numpy(), want.out_coords)
        np.testing.assert_array_equal(
            out.numpy(), geom.downsample(coords, tensor_stride=ts, stride=s)
        )


@pytest.mark.parametrize("kernel_size", [2, 3])
def test_transposed_equals_rust_and_is_the_strided_map_swapped(kernel_size):
    rng = np.random.default_rng(kernel_size)
    fine = random_sites(rng, 500, 8, 2, 2)
    coarse = geom.downsample(fine, tensor_stride=2, stride=2)
    args = dict(kernel_size=kernel_size, stride=2, tensor_stride=4)
    want = geom.transposed_kernel_map(coarse, fine, **args)
    got = build_transposed_kernel_map(torch.from_numpy(coarse), torch.from_numpy(fine), **args)
    assert_same_map(got, want)
    forward = build_kernel_map(
        torch.from_numpy(fine), torch.from_numpy(coarse), kernel_size=kernel_size, tensor_stride=2
    )
    swapped = forward.transposed()
    assert swapped.in_rows is forward.out_rows and swapped.out_rows is forward.in_rows
    assert_same_map(swapped, want)


def adversarial_clouds():
    lim_lo, lim_hi = COORD_MIN, COORD_MAX
    return {
        "negative": np.array([[0, -3, -2, -1], [0, -2, -2, -1], [0, -3, -1, -1], [1, -1, -1, -1]]),
        # A shift of +2 in x from x = COORD_MAX carries into y: it must not find (MIN, y + 1).
        "x_carry": np.array([[0, lim_hi, 0, 0], [0, lim_lo, 1, 0], [0, lim_hi - 1, 0, 0]]),
        "z_carry": np.array([[0, 0, 0, lim_hi], [0, 0, 1, lim_lo], [0, 0, 0, lim_hi - 2]]),
        "y_carry": np.array([[0, 0, lim_hi, 5], [0, 1, lim_lo, 5], [0, 0, lim_lo, 5]]),
        "batch_carry": np.array([[0, lim_hi, lim_hi, lim_hi], [1, lim_lo, lim_lo, lim_lo]]),
        "corners": np.array(
            [
                [b, x, y, z]
                for b in (0, 1)
                for x in (lim_lo, lim_hi)
                for y in (lim_lo, 0)
                for z in (lim_hi, lim_lo)
            ]
        ),
        "single": np.array([[0, 4, 5, 6]]),
        "one_per_batch": np.array([[b, 0, 0, 0] for b in range(7)]),
        "many_batches": np.array(
            [[b, x, 0, 0] for b in (0, 1, 510, 511, 512, 513, BATCH_MAX) for x in (0, 1, 2)]
        ),
        "isolated": np.array([[0, 0, 0, 0], [0, 50, 0, 0], [0, 0, 50, 0]]),  # empty offsets
    }


@pytest.mark.parametrize("name", sorted(adversarial_clouds()))
@pytest.mark.parametrize("params", [(1, 1, 1, 1), (2, 2, 1, 1), (3, 1, 1, 1), (5, 1, 1, 1)])
def test_adversarial_clouds_equal_rust(name, params):
    coords = adversarial_clouds()[name].astype(np.int32)
    k, s, d, ts = params
    got, want = both(coords, kernel_size=k, stride=s, dilation=d, tensor_stride=ts)
    assert_same_map(got, want)
    if s > 1:
        out = downsample(torch.from_numpy(coords), stride=s)
        np.testing.assert_array_equal(out.numpy(), want.out_coords)


@st.composite
def small_clouds(draw):
    ts = draw(st.sampled_from([1, 2]))
    n = draw(st.integers(1, 40))
    rows = draw(
        st.lists(st.tuples(st.integers(0, 2), *[st.integers(-4, 4)] * 3), min_size=n, max_size=n)
    )
    coords = np.unique(np.array(rows, np.int64), axis=0)
    coords[:, 1:] *= ts
    order = draw(st.permutations(range(len(coords))))
    return coords[list(order)].astype(np.int32), ts


@given(
    small_clouds(),
    st.integers(1, 5),
    st.sampled_from([1, 2]),
    st.integers(1, 2),
)
def test_hypothesis_equal_rust(cloud, kernel_size, stride, dilation):
    coords, ts = cloud
    args = dict(kernel_size=kernel_size, stride=stride, dilation=dilation, tensor_stride=ts)
    got, want = both(coords, **args)
    assert_same_map(got, want)


@pytest.mark.parametrize("name", ["MinkUNet14A", "MinkUNet18A"])
def test_every_minkunet_map_equals_rust(name):
    rng = np.random.default_rng(7)
    coords = random_sites(rng, 3000, 12, 2)
    coords = coords[np.lexsort(coords.T[::-1])]
    keys = build_backbone(name, 3, 4).kernel_map_keys()
    rust = SparseTensor(torch.zeros(len(coords), 1), coords)
    rust.context.map_backend = "rust"
    rust.precompute(keys)
    lean = SparseTensor(torch.zeros(len(coords), 1), coords)
    lean.context.map_backend = "torch"
    lean.precompute(keys)
    assert set(lean.context.coords) == set(rust.context.coords) == {1, 2, 4, 8, 16}
    for stride, c in rust.context.coords.items():
        assert torch.equal(lean.context.coords[stride], c)
    for key in keys:
        a, b = lean.context.maps[key], rust.context.maps[key]
        for field in ("starts", "num_in", "num_out", "identity_offset", "symmetric"):
            assert getattr(a, field) == getattr(b, field), (key, field)
        assert torch.equal(a.in_rows, b.in_rows) and torch.equal(a.out_rows, b.out_rows), key
        s = key.stride if not key.transposed else 1
        fine = coords if key.tensor_stride == 1 else rust.context.coords[key.tensor_stride]
        if key.transposed:
            want = geom.transposed_kernel_map(
                fine,
                rust.context.coords[key.out_tensor_stride].numpy(),
                kernel_size=key.kernel_size,
                stride=key.stride,
                tensor_stride=key.tensor_stride,
            )
        else:
            want = geom.kernel_map(
                np.asarray(fine),
                kernel_size=key.kernel_size,
                stride=s,
                tensor_stride=key.tensor_stride,
            )
        assert_same_map(a, want)


class TestLeanFormat:
    def test_submanifold_map_stores_half_without_identity(self):
        coords = random_sites(np.random.default_rng(3), 300, 5, 2)
        kmap = build_kernel_map(torch.from_numpy(coords), kernel_size=3)
        assert kmap.symmetric and kmap.identity_offset == 13
        assert kmap.in_rows.dtype == kmap.out_rows.dtype == torch.int32
        for k in range(13, 27):
            assert kmap.starts[k + 1] == kmap.starts[k]  # identity and mirrored: nothing stored
        mirrored = sum(kmap.pair_count(k) for k in range(14, 27))
        assert kmap.stored_pairs == mirrored
        assert kmap.num_pairs == 2 * kmap.stored_pairs + len(coords)
        rows, same = kmap.pairs(13)
        assert rows is same and torch.equal(rows, torch.arange(len(coords), dtype=torch.int32))
        i, o = kmap.pairs(0)
        mi, mo = kmap.pairs(26)
        assert torch.equal(i, mo) and torch.equal(o, mi)

    def test_from_geom_is_the_same_lean_map(self):
        coords = random_sites(np.random.default_rng(4), 300, 5, 2)
        for k, s in [(3, 1), (5, 1), (2, 2), (1, 1)]:
            rust = geom.kernel_map(coords, kernel_size=k, stride=s)
            a = TorchKernelMap.from_geom(rust, len(coords), submanifold=s == 1)
            b = build_kernel_map(torch.from_numpy(coords), kernel_size=k, stride=s)
            assert a.starts == b.starts and a.symmetric == b.symmetric
            assert a.identity_offset == b.identity_offset
            assert torch.equal(a.in_rows, b.in_rows) and torch.equal(a.out_rows, b.out_rows)
            assert_same_map(a, rust)

    def test_inconsistent_format_is_refused(self):
        rows = torch.zeros(2, dtype=torch.int32)
        with pytest.raises(TypeError, match="int32"):
            TorchKernelMap(rows.long(), rows.long(), (0, 2), 2, 2)
        with pytest.raises(GeomError, match="implicit"):
            TorchKernelMap(rows, rows, (0, 2), 2, 2, identity_offset=0)
        with pytest.raises(GeomError, match="symmetric"):
            TorchKernelMap(rows, rows, (0, 1, 2), 2, 2, identity_offset=0, symmetric=True)
        with pytest.raises(ShapeError, match="starts"):
            TorchKernelMap(rows, rows, (0, 1), 2, 2)
        kmap = TorchKernelMap(rows, rows, (0, 2), 2, 2)
        with pytest.raises(IndexError):
            kmap.pairs(1)


class TestPacking:
    def test_keys_follow_row_order_and_round_trip(self):
        rows = np.array(
            [
                [0, COORD_MIN, 0, 5],
                [0, -1, 7, 3],
                [0, 0, 0, 0],
                [1, COORD_MIN, COORD_MIN, COORD_MIN],
                [511, 0, 0, 0],
                [512, COORD_MIN, 0, 0],
                [BATCH_MAX, COORD_MAX, COORD_MAX, COORD_MAX],
            ],
            np.int32,
        )
        keys = pack_coords(torch.from_numpy(rows))
        assert keys.dtype == torch.int64 and bool((keys[1:] > keys[:-1]).all())
        assert torch.equal(unpack_keys(keys), torch.from_numpy(rows))

    @pytest.mark.parametrize(
        "row",
        [
            [-1, 0, 0, 0],
            [BATCH_MAX + 1, 0, 0, 0],
            [0, COORD_MAX + 1, 0, 0],
            [0, 0, 0, COORD_MIN - 1],
        ],
    )
    def test_unpackable_rows_are_refused_like_rust(self, row):
        coords = np.array([[0, 0, 0, 0], row], np.int32)
        with pytest.raises(GeomError, match="row 1"):
            geom.kernel_map(coords)
        with pytest.raises(GeomError, match=r"in_coords row 1 .* packable"):
            build_kernel_map(torch.from_numpy(coords))


class TestBadInput:
    def test_off_grid(self):
        coords = np.array([[0, 0, 0, 0], [0, 1, 0, 0]], np.int32)
        with pytest.raises(GeomError, match="tensor_stride 2 grid"):
            geom.kernel_map(coords, tensor_stride=2)
        with pytest.raises(GeomError, match=r"in_coords row 1 .* tensor_stride 2 grid"):
            build_kernel_map(torch.from_numpy(coords), tensor_stride=2)
        with pytest.raises(GeomError, match="grid"):
            downsample(torch.from_numpy(coords), tensor_stride=2)

    def test_shape_and_dtype(self):
        with pytest.raises(ShapeError):
            geom.kernel_map(np.zeros((2, 3), np.int32))
        with pytest.raises(ShapeError, match=r"in_coords must have shape \(N, 4\)"):
            build_kernel_map(torch.zeros(2, 3, dtype=torch.int32))
        with pytest.raises(ShapeError, match="out_coords"):
            build_kernel_map(
                torch.zeros(1, 4, dtype=torch.int32), torch.zeros(1, 5, dtype=torch.int32)
            )
        with pytest.raises(TypeError, match="integer"):
            build_kernel_map(torch.zeros(2, 4))
        with pytest.raises(GeomError, match="kernel_size"):
            build_kernel_map(torch.zeros(1, 4, dtype=torch.int32), kernel_size=10)
        with pytest.raises(GeomError, match="must divide"):
            build_transposed_kernel_map(
                torch.zeros(1, 4, dtype=torch.int32),
                torch.zeros(1, 4, dtype=torch.int32),
                stride=2,
                tensor_stride=3,
            )

    def test_duplicate_rows_are_refused(self):
        coords = torch.tensor([[0, 1, 2, 3], [0, 5, 5, 5], [0, 1, 2, 3]], dtype=torch.int32)
        with pytest.raises(GeomError, match=r"rows 0 and 2 are the same site \[0, 1, 2, 3\]"):
            build_kernel_map(coords)
        with pytest.raises(GeomError, match="unique"):
            build_kernel_map(coords, kernel_size=2, stride=2)
        fine = torch.tensor([[0, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.int32)
        with pytest.raises(GeomError, match="out_coords rows 0 and 1"):
            build_transposed_kernel_map(fine[:1], fine, tensor_stride=2)

    def test_unpackable_outputs(self):
        coords = torch.tensor([[0, 0, 0, 0]], dtype=torch.int32)
        out = torch.tensor([[0, COORD_MAX + 1, 0, 0]], dtype=torch.int32)
        with pytest.raises(GeomError, match="out_coords row 0"):
            build_kernel_map(coords, out, kernel_size=2)

    def test_empty(self):
        empty = torch.zeros(0, 4, dtype=torch.int32)
        kmap = build_kernel_map(empty)
        assert kmap.num_pairs == 0 and kmap.volume == 27
        assert build_kernel_map(empty, kernel_size=2, stride=2).num_out == 0


class TestContext:
    def test_backend_choice(self):
        coords = random_sites(np.random.default_rng(5), 200, 4, 1)
        coords = coords[np.lexsort(coords.T[::-1])]
        x = SparseTensor(torch.zeros(len(coords), 1), coords)
        assert x.context.map_backend == "auto" and not x.context.uses_torch_maps()
        x.context.map_backend = "torch"
        assert x.context.uses_torch_maps()
        with pytest.raises(ValueError, match="map_backend"):
            SparseContext(x.coords, 1, map_backend="cuda")

    def test_transposed_map_shares_the_strided_rows_through_to_and_pickle(self):
        coords = random_sites(np.random.default_rng(6), 300, 6, 2)
        coords = coords[np.lexsort(coords.T[::-1])]
        for backend in ("rust", "torch"):
            x = SparseTensor(torch.zeros(len(coords), 1), coords)
            x.context.map_backend = backend
            x.context.time_maps = True
            down = x.context.kernel_map(MapKey(1, 2, 2))
            up = x.context.kernel_map(MapKey(2, 2, 2, 1, True))
            assert up.in_rows is down.out_rows and up.out_rows is down.in_rows
            assert x.context.map_seconds > 0
            for moved in (x.to("cpu").context, pickle.loads(pickle.dumps(x.context))):
                a = moved.maps[MapKey(1, 2, 2)]
                b = moved.maps[MapKey(2, 2, 2, 1, True)]
                assert b.in_rows is a.out_rows  # converted once, still shared

    def test_context_without_maps_moves(self):
        x = SparseTensor.from_points(
            np.random.default_rng(0).uniform(0, 1, (100, 3)), voxel_size=0.1
        )
        assert not x.context.maps
        y = x.to("cpu")
        assert not y.context.maps and torch.equal(y.coords, x.coords)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_maps_equal_rust():
    coords = random_sites(np.random.default_rng(8), 5000, 15, 3)
    coords = coords[np.lexsort(coords.T[::-1])]
    keys = build_backbone("MinkUNet18A", 3, 4).kernel_map_keys()
    cpu = SparseTensor(torch.zeros(len(coords), 1), coords).precompute(keys)
    gpu = SparseTensor(torch.zeros(len(coords), 1), coords).to("cuda")
    assert gpu.context.uses_torch_maps()
    gpu.precompute(keys)
    for key in keys:
        a, b = gpu.context.maps[key], cpu.context.maps[key]
        assert a.in_rows.device.type == "cuda" and a.starts == b.starts
        assert torch.equal(a.in_rows.cpu(), b.in_rows) and torch.equal(a.out_rows.cpu(), b.out_rows)
