"""ggsd.geom superpoints against brute-force references, Open3D and planted ground truth."""

from __future__ import annotations

import dataclasses
import inspect
import os
import subprocess
import sys

import numpy as np
import pytest

from ggsd import geom
from ggsd.errors import GeomError, ShapeError
from ggsd.synthetic.rooms import FLOOR, furnished_room_cloud
from ggsd.synthetic.streets import box_street_sweep


def canonical(ids):
    """Relabels ids by first appearance: equal partitions give equal arrays."""
    _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return order[inverse.reshape(-1)]


def brute_clusters(points, radius):
    points = np.asarray(points, np.float64)
    n = len(points)
    parent = np.arange(n)

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    for i, j in zip(*np.nonzero(np.triu(d2 < radius * radius, 1))):
        a, b = find(i), find(j)
        parent[max(a, b)] = min(a, b)
    return canonical(np.array([find(i) for i in range(n)]))


def purity(ids, labels):
    table = np.zeros((ids.max() + 1, labels.max() + 1), np.int64)
    np.add.at(table, (ids, labels), 1)
    return table.max(axis=1).sum() / len(ids)


@pytest.fixture(scope="module")
def big_room():
    return furnished_room_cloud(200_000, seed=0)


@pytest.fixture(scope="module")
def small_room():
    return furnished_room_cloud(40_000, size=(3.0, 2.5, 2.4), seed=1)


class TestEuclideanClusters:
    @pytest.mark.parametrize("radius", [0.05, 0.15, 0.4])
    def test_matches_brute_force(self, rng, radius):
        points = rng.uniform(-1, 1, size=(800, 3))
        ids = geom.euclidean_clusters(points, radius=radius)
        np.testing.assert_array_equal(ids, brute_clusters(points, radius))
        assert ids.dtype == np.int64

    def test_matches_open3d_dbscan(self, o3d, rng):
        points = rng.uniform(0, 4, size=(20_000, 3)).astype(np.float64)
        points[:, 2] *= 0.1
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        reference = np.asarray(cloud.cluster_dbscan(eps=0.05, min_points=1))
        ids = geom.euclidean_clusters(points, radius=0.05)
        np.testing.assert_array_equal(canonical(ids), canonical(reference))
        assert ids.max() > 50

    def test_min_size_and_empty(self):
        points = np.array([[0, 0, 0], [0.1, 0, 0], [3, 0, 0]], np.float32)
        np.testing.assert_array_equal(
            geom.euclidean_clusters(points, radius=0.2, min_size=2), [0, 0, -1]
        )
        assert geom.euclidean_clusters(np.zeros((0, 3)), radius=0.2).shape == (0,)

    def test_bad_input(self):
        with pytest.raises(GeomError, match="radius"):
            geom.euclidean_clusters(np.zeros((3, 3)), radius=0.0)
        with pytest.raises(GeomError, match="finite"):
            geom.euclidean_clusters(np.full((3, 3), np.nan), radius=0.2)
        with pytest.raises(ShapeError):
            geom.euclidean_clusters(np.zeros((3, 2)), radius=0.2)


def planted_plane(rng, n_plane=5000, n_out=2000):
    normal = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    u = np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    ab = rng.uniform(-10, 10, size=(n_plane, 2))
    plane = 2.0 * normal + ab[:, :1] * u + ab[:, 1:] * v
    plane += normal * rng.normal(0, 0.03, size=(n_plane, 1))
    outliers = rng.uniform(-10, 10, size=(n_out, 3))
    return np.concatenate([plane, outliers]), normal


class TestRansacPlane:
    def test_planted_plane(self, rng):
        points, normal = planted_plane(rng)
        fit = geom.ransac_plane(points, threshold=0.1, iterations=500)
        assert abs(float(fit.normal @ normal)) > 0.999
        assert abs(np.linalg.norm(fit.normal) - 1) < 1e-5
        assert fit.inliers[:5000].mean() > 0.99
        distance = np.abs(points @ fit.plane[:3] + fit.plane[3])
        np.testing.assert_array_equal(fit.inliers, distance < 0.1)

    def test_at_least_open3d_inliers(self, o3d, rng):
        points, _ = planted_plane(rng)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        o3d.utility.random.seed(0)
        model, inliers = cloud.segment_plane(0.1, 3, 200)
        fit = geom.ransac_plane(points, threshold=0.1, iterations=200)
        assert fit.num_inliers >= len(inliers)
        assert abs(float(fit.normal @ np.asarray(model[:3]))) > 0.999

    def test_early_termination_keeps_the_plane(self, rng):
        points, normal = planted_plane(rng)
        early = geom.ransac_plane(points, threshold=0.1)
        full = geom.ransac_plane(points, threshold=0.1, probability=1.0)
        assert abs(float(early.normal @ normal)) > 0.999
        assert early.num_inliers >= 0.999 * full.num_inliers

    def test_deterministic_for_a_seed(self, rng):
        points, _ = planted_plane(rng)
        a = geom.ransac_plane(points, seed=3)
        b = geom.ransac_plane(points, seed=3)
        np.testing.assert_array_equal(a.plane, b.plane)
        np.testing.assert_array_equal(a.inliers, b.inliers)

    def test_bad_input(self):
        with pytest.raises(GeomError, match="at least 3"):
            geom.ransac_plane(np.zeros((2, 3)))
        line = np.stack([np.arange(20.0), 2 * np.arange(20.0), np.zeros(20)], axis=1)
        with pytest.raises(GeomError, match="collinear"):
            geom.ransac_plane(line, iterations=50)
        with pytest.raises(GeomError, match="threshold"):
            geom.ransac_plane(np.eye(3), threshold=-1)
        with pytest.raises(GeomError, match="iterations"):
            geom.ransac_plane(np.eye(3), iterations=0)
        for probability in (0.0, 1.5, float("nan")):
            with pytest.raises(GeomError, match="probability"):
                geom.ransac_plane(np.eye(3), probability=probability)
        with pytest.raises(GeomError, match="finite"):
            geom.ransac_plane(np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]]))


class TestEstimateNormals:
    def test_matches_open3d(self, o3d, small_room):
        points = small_room.points.astype(np.float64)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.08, max_nn=30))
        reference = np.asarray(cloud.normals)
        normals = geom.estimate_normals(points, radius=0.08, max_neighbors=30)
        agreement = np.abs((normals * reference).sum(1))
        # Identical neighbourhoods give identical normals up to sign; float32 vs float64
        # ties at the radius can swap a neighbour in rare cases.
        assert np.quantile(agreement, 0.99) > 0.9999
        assert agreement.mean() > 0.999

    def test_plane_normals_match_truth(self, small_room):
        normals = geom.estimate_normals(small_room.points, radius=0.1)
        agreement = np.abs((normals * small_room.normals).sum(1))
        assert np.median(agreement) > 0.99

    def test_empty_and_isolated(self):
        assert geom.estimate_normals(np.zeros((0, 3)), radius=0.1).shape == (0, 3)
        empty = geom.estimate_normals(np.zeros((0, 3)), radius=0.1, orient_towards="above_centroid")
        assert empty.shape == (0, 3)
        # Fewer than 3 neighbours: (0, 0, 1), as Open3D.
        far = np.array([[0, 0, 0], [5, 0, 0]], np.float32)
        np.testing.assert_array_equal(geom.estimate_normals(far, radius=0.1), [[0, 0, 1]] * 2)

    def test_oriented_agree_with_unoriented_up_to_sign(self, small_room):
        plain = geom.estimate_normals(small_room.points, radius=0.1)
        for towards in (geom.ABOVE_CENTROID, np.array([0.5, -3.0, 1.0])):
            oriented = geom.estimate_normals(small_room.points, radius=0.1, orient_towards=towards)
            same = (oriented == plain).all(1)
            flipped = (oriented == -plain).all(1)
            assert (same | flipped).all()
            assert flipped.any() and same.any()  # the room's walls face both ways unoriented

    def test_orientation_faces_the_point(self, rng):
        # A 1 m sphere seen from its centre: the analytic oriented normal is -p / |p|.
        d = rng.normal(size=(20000, 3))
        sphere = d / np.linalg.norm(d, axis=1, keepdims=True)
        centre = geom.estimate_normals(sphere, radius=0.08, orient_towards=np.zeros(3))
        assert np.quantile((centre * -sphere).sum(1), 0.01) > 0.99
        # From far outside, every normal points out (its dot product with the view ray ≥ 0).
        eye = np.array([0.0, 0.0, 50.0])
        outward = geom.estimate_normals(sphere, radius=0.08, orient_towards=eye)
        assert (((eye - sphere) * outward).sum(1) >= 0).all()
        # Two walls x = 0 and x = 2 seen from above their centroid face each other (unoriented,
        # both would be +x).
        grid = np.stack(np.meshgrid(np.linspace(0, 2, 41), np.linspace(0, 2, 41)), -1)
        walls = np.c_[np.repeat([0.0, 2.0], 1681), np.tile(grid.reshape(-1, 2), (2, 1))]
        inward = geom.estimate_normals(walls, radius=0.1, orient_towards=geom.ABOVE_CENTROID)
        expected = np.repeat([[1.0, 0, 0], [-1.0, 0, 0]], 1681, axis=0)
        np.testing.assert_allclose(inward, expected, atol=1e-6)
        far = np.array([[0, 0, 0], [5, 0, 0]], np.float32)
        below = geom.estimate_normals(far, radius=0.1, orient_towards=np.array([0, 0, -1.0]))
        np.testing.assert_array_equal(below, [[0, 0, -1]] * 2)

    def test_bad_input(self):
        with pytest.raises(GeomError, match="radius"):
            geom.estimate_normals(np.zeros((3, 3)), radius=0)
        with pytest.raises(ValueError, match="orient_towards"):
            geom.estimate_normals(np.zeros((3, 3)), radius=1, orient_towards="up")
        with pytest.raises(ShapeError, match="orient_towards"):
            geom.estimate_normals(np.eye(3), radius=1, orient_towards=np.zeros(2))
        with pytest.raises(GeomError, match="max_neighbors"):
            geom.estimate_normals(np.zeros((3, 3)), radius=1, max_neighbors=2)
        with pytest.raises(TypeError):
            geom.estimate_normals(np.zeros((3, 3), bool), radius=1)


class TestColors:
    def test_ranges_agree(self, rng):
        rgb = rng.integers(0, 256, size=(100, 3)).astype(np.uint8)
        unit = geom.normalize_colors(rgb, 100)
        np.testing.assert_allclose(unit, rgb / 255.0, atol=1e-7)
        np.testing.assert_allclose(geom.normalize_colors(rgb / 255.0, 100), unit, atol=1e-7)
        signed = rgb / 127.5 - 1.0
        np.testing.assert_allclose(geom.normalize_colors(signed, 100), unit, atol=1e-6)
        floats255 = rgb.astype(np.float64)
        np.testing.assert_allclose(geom.normalize_colors(floats255, 100, "uint8"), unit, atol=1e-7)

    def test_auto_refuses_to_guess(self, rng):
        with pytest.raises(GeomError, match="uint8"):
            geom.normalize_colors(rng.uniform(0, 255, size=(10, 3)), 10)
        with pytest.raises(GeomError, match="range"):
            geom.normalize_colors(rng.uniform(-3, 3, size=(10, 3)), 10)

    @pytest.mark.parametrize(
        ("values", "color_range"),
        [(300, "uint8"), (-1, "uint8"), (1.5, "unit"), (-0.5, "unit"), (1.2, "signed")],
    )
    def test_out_of_range(self, values, color_range):
        colors = np.full((4, 3), values, np.float64)
        with pytest.raises(GeomError, match="colors must be in"):
            geom.normalize_colors(colors, 4, color_range)

    def test_unknown_range(self):
        with pytest.raises(ValueError, match="color_range"):
            geom.normalize_colors(np.zeros((2, 3)), 2, "rgb")


class TestVccs:
    def test_purity_on_clean_room(self, big_room):
        sv = geom.supervoxels(big_room.points, big_room.colors)
        ids = sv.superpoint_ids
        assert ids.shape == (200_000,) and ids.dtype == np.int64
        assert ids.min() == 0 and ids.max() == sv.num_superpoints - 1
        assert len(np.unique(ids)) == sv.num_superpoints
        assert purity(ids, big_room.labels) >= 0.95
        assert sv.num_superpoints > 100

    def test_normal_radius_estimates_on_centroids(self, small_room):
        # normal_radius given: PCA over the centroids within it instead of the voxel 2-ring.
        args = (small_room.points, small_room.colors)
        ring = geom.supervoxels(*args, voxel_size=0.04)
        radius = geom.supervoxels(*args, voxel_size=0.04, normal_radius=0.12)
        assert radius.params["normal_radius"] == pytest.approx(0.12)
        for sv in (ring, radius):
            assert len(np.unique(sv.superpoint_ids)) == sv.num_superpoints
            assert purity(sv.superpoint_ids, small_room.labels) > 0.9

    def test_superpoints_are_compact(self, big_room):
        ids = geom.vccs(big_room.points, big_room.colors, big_room.normals)
        points = big_room.points.astype(np.float64)
        k = ids.max() + 1
        centroid = np.zeros((k, 3))
        np.add.at(centroid, ids, points)
        centroid /= np.bincount(ids, minlength=k)[:, None]
        radius = np.linalg.norm(points - centroid[ids], axis=1)
        # Claims are limited to search_radius (0.5 m) around a centroid.
        assert np.quantile(radius, 0.99) < 0.5
        assert np.median(radius) < 0.3

    def test_parameters_move_results_as_expected(self, small_room):
        args = (small_room.points, small_room.colors, small_room.normals)
        counts = [
            geom.supervoxels(*args, voxel_size=0.04, seed_spacing=s).num_superpoints
            for s in (0.3, 0.5, 0.8)
        ]
        assert counts[0] > counts[1] > counts[2]
        # More spatial weight: rounder, more compact superpoints.
        points = small_room.points.astype(np.float64)

        def spread(ids):
            k = ids.max() + 1
            c = np.zeros((k, 3))
            np.add.at(c, ids, points)
            c /= np.bincount(ids, minlength=k)[:, None]
            return np.linalg.norm(points - c[ids], axis=1).mean()

        loose = geom.vccs(*args, voxel_size=0.04, w_spatial=0.0)
        tight = geom.vccs(*args, voxel_size=0.04, w_spatial=4.0)
        assert spread(tight) < spread(loose)

    def test_every_point_labelled_on_sparse_scan(self, small_room):
        # 40k points over ~55 m² at 2 cm voxels: most voxels hold one point, many are isolated.
        sv = geom.supervoxels(small_room.points, small_room.colors)
        assert sv.num_attached > sv.num_voxels // 2
        assert sv.superpoint_ids.min() == 0
        assert len(np.unique(sv.superpoint_ids)) == sv.num_superpoints
        grid_purity = purity(sv.superpoint_ids, small_room.labels)
        assert grid_purity > 0.85
        # Radius adjacency grows supervoxels across the gaps: fewer attached, purer.
        linked = geom.supervoxels(small_room.points, small_room.colors, adjacency_radius=0.06)
        assert linked.num_attached < sv.num_attached // 10
        assert purity(linked.superpoint_ids, small_room.labels) > max(0.93, grid_purity)

    def test_points_at_z_zero_are_labelled(self, small_room):
        # PCL silently drops points with z == 0. Here floor points put at z == 0 share the
        # supervoxel of the other points of their voxel, mostly a floor one (0.84 of these
        # points before they were flattened: at 4 cm, supervoxels at the walls mix classes).
        points = small_room.points.copy()
        flat = np.zeros(len(points), bool)
        flat[np.flatnonzero(small_room.labels == FLOOR)[:500]] = True
        points[flat, 2] = 0.0
        ids = geom.vccs(points, small_room.colors, voxel_size=0.04)
        voxel = geom.voxelize(points, 0.04).inverse
        shared = np.isin(voxel, voxel[flat])
        assert (shared & ~flat).sum() > 100  # the z == 0 points have voxel-mates off the plane
        pairs = np.unique(np.stack([voxel[shared], ids[shared]], axis=1), axis=0)
        assert len(pairs) == len(np.unique(voxel[shared]))  # one id per voxel
        table = np.zeros((ids.max() + 1, small_room.labels.max() + 1), np.int64)
        np.add.at(table, (ids, small_room.labels), 1)
        assert (table.argmax(axis=1)[ids[flat]] == FLOOR).mean() > 0.75

    def test_color_ranges_give_the_same_result(self, small_room):
        rgb = small_room.colors
        a = geom.vccs(small_room.points, rgb, voxel_size=0.04)
        b = geom.vccs(small_room.points, rgb / 255.0, voxel_size=0.04)
        c = geom.vccs(small_room.points, rgb / 127.5 - 1.0, voxel_size=0.04)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)

    def test_deterministic_across_thread_counts(self, small_room, tmp_path):
        ids = geom.vccs(small_room.points, small_room.colors, voxel_size=0.04)
        np.testing.assert_array_equal(
            ids, geom.vccs(small_room.points, small_room.colors, voxel_size=0.04)
        )
        np.save(tmp_path / "points.npy", small_room.points)
        np.save(tmp_path / "colors.npy", small_room.colors)
        script = (
            "import numpy as np, sys; from ggsd import geom; d = sys.argv[1]; "
            "np.save(d + '/ids.npy', geom.vccs(np.load(d + '/points.npy'), "
            "np.load(d + '/colors.npy'), voxel_size=0.04))"
        )
        env = dict(os.environ, GGSD_NUM_THREADS="1")
        subprocess.run([sys.executable, "-c", script, str(tmp_path)], check=True, env=env)
        np.testing.assert_array_equal(ids, np.load(tmp_path / "ids.npy"))

    def test_accepts_torch_and_strided_input(self, small_room):
        torch = pytest.importorskip("torch")
        points = np.asfortranarray(small_room.points.astype(np.float64))
        a = geom.vccs(torch.from_numpy(small_room.points), small_room.colors, voxel_size=0.04)
        b = geom.vccs(points, small_room.colors, voxel_size=0.04)
        np.testing.assert_array_equal(a, b)

    def test_bad_input(self):
        points = np.zeros((4, 3))
        colors = np.zeros((4, 3))
        with pytest.raises(GeomError, match="empty"):
            geom.vccs(np.zeros((0, 3)), np.zeros((0, 3)))
        with pytest.raises(ShapeError, match="colors"):
            geom.vccs(points, np.zeros((3, 3)))
        with pytest.raises(ShapeError, match="normals"):
            geom.vccs(points, colors, np.ones((5, 3)))
        with pytest.raises(GeomError, match="non-zero"):
            geom.vccs(points, colors, np.zeros((4, 3)))
        with pytest.raises(GeomError, match="finite"):
            geom.vccs(np.full((4, 3), np.nan), colors)
        with pytest.raises(GeomError, match="voxel_size"):
            geom.vccs(points, colors, voxel_size=0)
        with pytest.raises(GeomError, match="w_color"):
            geom.vccs(points, colors, w_color=-1)
        with pytest.raises(GeomError, match="colors must be in"):
            geom.vccs(points, np.full((4, 3), 2.0), color_range="unit")

    def test_native_errors_are_value_errors(self):
        from ggsd import _geom

        points = np.zeros((2, 3), np.float32)
        with pytest.raises(GeomError, match="colors"):
            _geom.supervoxels(
                points,
                np.full((2, 3), 5.0, np.float32),
                **dataclasses.asdict(geom.VCCS_DEFAULTS),
            )


def test_defaults_are_the_papers_and_written_once():
    # The paper's VCCS parameters (supplement) and the outdoor ones, pinned here ...
    assert dataclasses.asdict(geom.VCCS_DEFAULTS) == {
        "voxel_size": 0.02,
        "seed_spacing": 0.5,
        "search_radius": 0.5,
        "w_color": 0.2,
        "w_spatial": 0.4,
        "w_normal": 1.0,
        "normal_radius": None,
        "adjacency_radius": None,
    }
    outdoor = geom.OUTDOOR_DEFAULTS
    assert (outdoor.plane_threshold, outdoor.cluster_radius) == (0.2, 0.2)
    assert (outdoor.iterations, outdoor.seed) == (1000, 0)
    # ... and every signature takes its defaults from them.
    for function in (geom.supervoxels, geom.vccs):
        parameters = inspect.signature(function).parameters
        for key, value in dataclasses.asdict(geom.VCCS_DEFAULTS).items():
            assert parameters[key].default == value, (function.__name__, key)
    expected = {
        geom.outdoor_superpoints: dataclasses.asdict(outdoor),
        geom.ransac_plane: {
            "threshold": outdoor.plane_threshold,
            "iterations": outdoor.iterations,
            "probability": outdoor.probability,
            "seed": outdoor.seed,
        },
        geom.euclidean_clusters: {"radius": outdoor.cluster_radius},
    }
    for function, defaults in expected.items():
        parameters = inspect.signature(function).parameters
        for key, value in defaults.items():
            assert parameters[key].default == value, (function.__name__, key)


class TestOutdoorSuperpoints:
    def test_matches_plane_plus_clusters(self):
        scene = box_street_sweep(20_000, seed=2)
        ids = geom.outdoor_superpoints(scene.points)
        fit = geom.ransac_plane(scene.points)
        assert (ids[fit.inliers] == 0).all()
        rest = geom.euclidean_clusters(scene.points[~fit.inliers], radius=0.2)
        np.testing.assert_array_equal(ids[~fit.inliers], rest + 1)
        assert len(np.unique(ids)) == ids.max() + 1
        # The ground is found: almost all ground-labelled points are in superpoint 0.
        assert (ids[scene.labels == 0] == 0).mean() > 0.98

    def test_bad_input(self):
        with pytest.raises(GeomError, match="cluster_radius"):
            geom.outdoor_superpoints(np.eye(3), cluster_radius=0)
        with pytest.raises(GeomError, match="at least 3"):
            geom.outdoor_superpoints(np.zeros((1, 3)))
