"""ggsd.geom voxel hashing and kernel maps against NumPy / brute-force references."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from ggsd import geom
from ggsd.errors import GeomError, ShapeError
from ggsd.geom.voxel import BATCH_MAX, COORD_MAX, COORD_MIN


def reference_voxelize(points, voxel_size, batch=None):
    cells = np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)
    b = np.zeros(len(cells), np.int64) if batch is None else np.asarray(batch, np.int64)
    rows = np.concatenate([b[:, None], cells], axis=1)
    unique, inverse, counts = np.unique(rows, axis=0, return_inverse=True, return_counts=True)
    return unique, inverse.reshape(-1), counts


def assert_matches_reference(points, voxel_size, batch=None):
    got = geom.voxelize(points, voxel_size, batch=batch)
    unique, inverse, counts = reference_voxelize(points, voxel_size, batch)
    np.testing.assert_array_equal(got.batch_coords, unique)
    np.testing.assert_array_equal(got.inverse, inverse)
    np.testing.assert_array_equal(got.counts, counts)
    assert got.batch_coords.dtype == np.int32
    assert got.inverse.dtype == np.int64 and got.counts.dtype == np.int64


class TestVoxelize:
    def test_random_cloud(self, rng):
        assert_matches_reference(rng.uniform(-3, 5, size=(20_000, 3)), 0.05)

    def test_float32_input(self, rng):
        points = rng.uniform(-1, 1, size=(5000, 3)).astype(np.float32)
        assert_matches_reference(points, 0.02)

    def test_points_on_voxel_boundaries(self):
        grid = np.arange(-5, 6) * 0.25
        points = np.stack(np.meshgrid(grid, grid, grid), axis=-1).reshape(-1, 3)
        assert_matches_reference(points, 0.25)
        assert_matches_reference(np.nextafter(points, -np.inf), 0.25)

    def test_duplicates_and_negative(self, rng):
        base = rng.uniform(-10, -9, size=(50, 3))
        points = np.repeat(base, 7, axis=0)
        assert_matches_reference(points, 0.01)
        assert geom.voxelize(points, 0.01).counts.min() >= 7

    def test_huge_coordinates_within_range(self):
        # 2,000 km at 20 m voxels (±100k voxels): still exact.
        points = np.array([[2.0e6, -2.0e6, 0.0], [2.0e6 + 19.9, -2.0e6, 1.0], [-1e6, 3.3, 7.7]])
        assert_matches_reference(points, 20.0)

    def test_room_and_adversarial_clouds(self, rng):
        # A room at 2 cm (radix-sorted compact keys), all points in one voxel, one point, and the
        # corners of the packable range in two far-apart batches (no room for compact keys).
        assert_matches_reference(rng.uniform([-1, -2, 0], [5.5, 3.2, 2.8], (60_000, 3)), 0.02)
        assert_matches_reference(np.full((3000, 3), -0.013), 0.02)
        assert_matches_reference(np.array([[-7.5, 0.0, 1e-9]]), 0.02)
        size = 0.01
        lo, hi = COORD_MIN * size + 1e-4, COORD_MAX * size + 1e-4
        corners = np.array(np.meshgrid([lo, hi], [lo, hi], [lo, hi])).reshape(3, -1).T
        corners = np.concatenate([corners, corners[::-1]])
        assert_matches_reference(corners, size)
        assert_matches_reference(corners, size, batch=np.repeat([BATCH_MAX, 0], 8))

    def test_float32_is_binned_without_a_float64_copy(self, rng):
        points = rng.uniform(-3, 3, size=(20_000, 3)).astype(np.float32)
        a, b = geom.voxelize(points, 0.02), geom.voxelize(points.astype(np.float64), 0.02)
        np.testing.assert_array_equal(a.batch_coords, b.batch_coords)
        np.testing.assert_array_equal(a.inverse, b.inverse)
        np.testing.assert_array_equal(a.counts, b.counts)
        with pytest.raises(GeomError, match="finite"):
            geom.voxelize(np.array([[0.0, np.nan, 0.0]], np.float32), 0.1)

    def test_batches_never_collide(self, rng):
        points = rng.uniform(0, 1, size=(3000, 3))
        batch = rng.integers(0, 4, size=3000)
        assert_matches_reference(points, 0.1, batch)
        merged = geom.voxelize(points, 0.1).num_voxels
        assert geom.voxelize(points, 0.1, batch=batch).num_voxels > merged

    def test_empty(self):
        v = geom.voxelize(np.zeros((0, 3)), 0.1)
        assert v.batch_coords.shape == (0, 4) and v.inverse.shape == (0,) and v.num_voxels == 0

    def test_non_contiguous_and_torch(self, rng):
        import torch

        wide = rng.uniform(0, 2, size=(1000, 6))
        view = wide[:, ::2]
        assert not view.flags.c_contiguous
        assert_matches_reference(view, 0.1)
        tensor = torch.from_numpy(np.ascontiguousarray(view))
        np.testing.assert_array_equal(
            geom.voxelize(tensor, 0.1).inverse, geom.voxelize(view, 0.1).inverse
        )

    @pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
    def test_one_thread_means_one_thread(self):
        # GGSD_NUM_THREADS=1: one pool thread, and no rayon global pool beside it (it would
        # ignore the setting and the fork guard).
        script = (
            "import os, numpy as np; from ggsd import geom; "
            "count = lambda: len(os.listdir('/proc/self/task')); before = count(); "
            "points = np.random.default_rng(0).uniform(0, 2, (50_000, 3)); "
            "geom.voxelize(points, 0.02); geom.vccs(points, np.full_like(points, 0.5)); "
            "names = [open(f'/proc/self/task/{t}/comm').read().strip() "
            "for t in os.listdir('/proc/self/task')]; "
            "print(count() - before, sorted(n for n in names if n.startswith('ggsd')))"
        )
        env = dict(os.environ, GGSD_NUM_THREADS="1")
        out = subprocess.run(
            [sys.executable, "-c", script], check=True, env=env, capture_output=True, text=True
        )
        assert out.stdout.split(maxsplit=1) == ["1", "['ggsd-geom-0']\n"]

    def test_deterministic_across_thread_counts(self, rng, monkeypatch):
        points = rng.uniform(0, 3, size=(50_000, 3))
        first = geom.voxelize(points, 0.02)
        monkeypatch.setenv("GGSD_NUM_THREADS", "1")
        second = geom.voxelize(points, 0.02)
        np.testing.assert_array_equal(first.batch_coords, second.batch_coords)
        np.testing.assert_array_equal(first.inverse, second.inverse)

    @given(
        hnp.arrays(
            np.float64,
            st.tuples(st.integers(0, 200), st.just(3)),
            elements=st.floats(-50, 50, allow_nan=False, width=64),
        ),
        st.sampled_from([0.01, 0.02, 0.05, 0.3, 1.0]),
    )
    def test_property_matches_numpy(self, points, voxel_size):
        assert_matches_reference(points, voxel_size)

    @pytest.mark.parametrize(
        ("points", "voxel_size", "error", "match"),
        [
            (np.zeros((4, 2)), 0.1, ShapeError, r"points must have shape \(N, 3\), got \(4, 2\)"),
            (np.zeros(3), 0.1, ShapeError, "points"),
            (np.array([[0.0, np.nan, 0.0]]), 0.1, GeomError, "finite"),
            (np.array([[0.0, np.inf, 0.0]]), 0.1, GeomError, "finite"),
            (np.zeros((2, 3)), 0.0, GeomError, "voxel_size must be > 0"),
            (np.zeros((2, 3)), -0.02, GeomError, "voxel_size must be > 0, got -0.02"),
            (np.zeros((2, 3)), float("nan"), GeomError, "voxel_size"),
            (np.array([[1e9, 0.0, 0.0]]), 0.01, GeomError, "packable"),
            (np.array([["a", "b", "c"]]), 0.1, TypeError, "points must be a real"),
            (np.zeros((2, 3), dtype=bool), 0.1, TypeError, "points"),
        ],
    )
    def test_bad_input(self, points, voxel_size, error, match):
        with pytest.raises(error, match=match):
            geom.voxelize(points, voxel_size)

    def test_bad_batch(self):
        with pytest.raises(ShapeError, match="batch"):
            geom.voxelize(np.zeros((3, 3)), 0.1, batch=np.zeros(2, np.int64))
        with pytest.raises(GeomError, match="batch"):
            geom.voxelize(np.zeros((2, 3)), 0.1, batch=np.array([0, 5000]))
        with pytest.raises(TypeError, match="batch"):
            geom.voxelize(np.zeros((2, 3)), 0.1, batch=np.array([0.0, 1.0]))

    def test_options_and_sequences(self):
        for bad in (True, False, np.bool_(True), "0.1", None):
            with pytest.raises(TypeError, match="voxel_size must be a number"):
                geom.voxelize(np.zeros((2, 3)), bad)
        with pytest.raises(ShapeError, match=r"points must be an \(N, 3\) array, got a ragged"):
            geom.voxelize([[0, 0, 0], [1, 2]], 0.1)
        with pytest.raises(ShapeError, match=r"batch must be an \(2,\) array, got a ragged"):
            geom.voxelize(np.zeros((2, 3)), 0.1, batch=[0, [1]])
        for name in ("tensor_stride", "stride"):
            with pytest.raises(TypeError, match=f"{name} must be an int"):
                geom.downsample(np.zeros((1, 4), np.int32), **{name: True})
        with pytest.raises(TypeError, match="kernel_size must be an int"):
            geom.kernel_map(np.zeros((1, 4), np.int32), kernel_size=3.0)

    def test_errors_are_value_errors_not_panics(self):
        with pytest.raises(ValueError):
            geom.voxelize(np.full((1, 3), 1e300), 1e-300)


def brute_force_map(in_coords, out_coords, offsets):
    """For every output site and offset, look the neighbour up in a dict of the input set."""
    lookup = {tuple(r): i for i, r in enumerate(np.asarray(in_coords).tolist())}
    pairs = []
    for k, off in enumerate(np.asarray(offsets).tolist()):
        for o, row in enumerate(np.asarray(out_coords).tolist()):
            q = (row[0], row[1] + off[0], row[2] + off[1], row[3] + off[2])
            if q in lookup:
                pairs.append((k, lookup[q], o))
    return sorted(pairs)


def map_pairs(m):
    ks = np.repeat(np.arange(m.volume), np.diff(m.starts))
    return sorted(zip(ks.tolist(), m.in_rows.tolist(), m.out_rows.tolist()))


def random_sites(rng, n, extent, batches=1, tensor_stride=1):
    cells = rng.integers(-extent, extent, size=(n, 3)) * tensor_stride
    b = rng.integers(0, batches, size=(n, 1))
    return np.unique(np.concatenate([b, cells], axis=1), axis=0).astype(np.int32)


class TestKernelMap:
    @pytest.mark.parametrize("kernel_size", [2, 3, 5])
    @pytest.mark.parametrize("dilation", [1, 2])
    @pytest.mark.parametrize("tensor_stride", [1, 4])
    def test_submanifold_matches_brute_force(self, rng, kernel_size, dilation, tensor_stride):
        coords = random_sites(rng, 400, 6, batches=3, tensor_stride=tensor_stride)
        m = geom.kernel_map(
            coords, kernel_size=kernel_size, dilation=dilation, tensor_stride=tensor_stride
        )
        offsets = geom.kernel_offsets(kernel_size, tensor_stride * dilation)
        np.testing.assert_array_equal(m.offsets, offsets)
        assert map_pairs(m) == brute_force_map(coords, coords, offsets)
        np.testing.assert_array_equal(m.out_coords, coords)

    @pytest.mark.parametrize("kernel_size", [2, 3])
    @pytest.mark.parametrize("tensor_stride", [1, 2, 8])
    def test_strided_matches_brute_force(self, rng, kernel_size, tensor_stride):
        coords = random_sites(rng, 500, 8, batches=2, tensor_stride=tensor_stride)
        m = geom.kernel_map(coords, kernel_size=kernel_size, stride=2, tensor_stride=tensor_stride)
        assert m.out_tensor_stride == 2 * tensor_stride
        step = 2 * tensor_stride
        expected_out = np.unique(
            np.concatenate([coords[:, :1], (coords[:, 1:] // step) * step], axis=1), axis=0
        )
        np.testing.assert_array_equal(m.out_coords, expected_out)
        offsets = geom.kernel_offsets(kernel_size, tensor_stride)
        assert map_pairs(m) == brute_force_map(coords, m.out_coords, offsets)

    def test_stride2_kernel2_partitions_inputs(self, rng):
        coords = random_sites(rng, 2000, 20, batches=2)
        m = geom.kernel_map(coords, kernel_size=2, stride=2)
        np.testing.assert_array_equal(np.sort(m.in_rows), np.arange(len(coords)))

    @pytest.mark.parametrize("tensor_stride", [2, 4])
    def test_transposed_is_the_adjoint(self, rng, tensor_stride):
        fine_stride = tensor_stride // 2
        fine = random_sites(rng, 600, 10, batches=2, tensor_stride=fine_stride)
        down = geom.kernel_map(fine, kernel_size=2, stride=2, tensor_stride=fine_stride)
        up = geom.transposed_kernel_map(
            down.out_coords, fine, kernel_size=2, stride=2, tensor_stride=tensor_stride
        )
        assert up.transposed and up.out_tensor_stride == fine_stride
        forward = {(k, i, o) for k, i, o in map_pairs(down)}
        assert {(k, o, i) for k, i, o in map_pairs(up)} == forward
        # Brute force: coarse input q reaches fine output p when q == p - δ for a kernel offset δ.
        offsets = geom.kernel_offsets(2, fine_stride)
        expected = sorted((k, o, i) for k, i, o in brute_force_map(fine, down.out_coords, offsets))
        assert map_pairs(up) == expected

    def test_empty_and_disjoint_batches(self):
        empty = np.zeros((0, 4), np.int32)
        assert geom.kernel_map(empty).num_pairs == 0
        a = np.array([[0, 0, 0, 0]], np.int32)
        b = np.array([[1, 1, 0, 0]], np.int32)
        assert geom.kernel_map(a, b).num_pairs == 0

    def test_deterministic_order(self, rng, monkeypatch):
        coords = random_sites(rng, 20_000, 30)
        first = geom.kernel_map(coords)
        monkeypatch.setenv("GGSD_NUM_THREADS", "1")
        second = geom.kernel_map(coords)
        np.testing.assert_array_equal(first.in_rows, second.in_rows)
        np.testing.assert_array_equal(first.out_rows, second.out_rows)

    def test_duplicate_rows_are_refused(self, rng):
        # With repeated rows no map is right (a brute-force map pairs every copy; a hash lookup
        # finds one): refused, naming the first repeat, for either side of either map.
        coords = random_sites(rng, 100, 4)
        repeated = np.concatenate([coords, coords[[7, 3, 7]]])
        first = len(coords)  # row 100 repeats row 7
        for call in (
            lambda: geom.kernel_map(repeated),
            lambda: geom.kernel_map(repeated, coords),
            lambda: geom.kernel_map(repeated, kernel_size=2),
        ):
            with pytest.raises(
                GeomError, match=rf"in_coords .*duplicate rows, row {first} .* row 7"
            ):
                call()
        with pytest.raises(GeomError, match=rf"out_coords .*duplicate rows, row {first} "):
            geom.kernel_map(coords, repeated)
        fine = random_sites(rng, 200, 6)
        coarse = geom.downsample(fine)
        with pytest.raises(GeomError, match=r"out_coords .*duplicate rows"):
            geom.transposed_kernel_map(coarse, np.concatenate([fine, fine[:1]]))
        with pytest.raises(GeomError, match=r"in_coords .*duplicate rows"):
            geom.transposed_kernel_map(np.concatenate([coarse, coarse[:1]]), fine)

    def test_bad_input(self):
        coords = np.zeros((2, 4), np.int32)
        with pytest.raises(ShapeError, match=r"in_coords must have shape \(N, 4\)"):
            geom.kernel_map(np.zeros((2, 3), np.int32))
        with pytest.raises(TypeError, match="in_coords must be an integer"):
            geom.kernel_map(coords.astype(np.float32))
        with pytest.raises(GeomError, match="kernel_size"):
            geom.kernel_map(coords, kernel_size=0)
        with pytest.raises(GeomError, match="tensor_stride 2 grid"):
            geom.kernel_map(np.array([[0, 1, 0, 0]], np.int32), tensor_stride=2)
        with pytest.raises(GeomError, match="packable"):
            geom.kernel_map(np.array([[0, 10**6, 0, 0]], np.int32))
        with pytest.raises(GeomError, match="must divide"):
            geom.transposed_kernel_map(coords, coords, stride=2, tensor_stride=3)
        with pytest.raises(GeomError, match="dilation"):
            geom.kernel_map(coords, dilation=0)
