"""ggsd.geom projection and mesh depth rendering against independent NumPy references."""

from __future__ import annotations

import numpy as np
import pytest

from ggsd import geom
from ggsd.errors import GeomError, ShapeError
from poses import random_pose


def reference_project(
    points,
    intrinsics,
    world_to_camera,
    image_size,
    depth=None,
    scale=1000.0,
    rel=0.25,
    tol=0.0,
    border=0,
):
    """OpenScene's projection, float64, elementwise (the documented formulas, written anew)."""
    p = np.asarray(points, np.float64)
    m = np.asarray(world_to_camera, np.float64)
    k = np.asarray(intrinsics, np.float64)
    x = m[0, 0] * p[:, 0] + m[0, 1] * p[:, 1] + m[0, 2] * p[:, 2] + m[0, 3]
    y = m[1, 0] * p[:, 0] + m[1, 1] * p[:, 1] + m[1, 2] * p[:, 2] + m[1, 3]
    z = m[2, 0] * p[:, 0] + m[2, 1] * p[:, 1] + m[2, 2] * p[:, 2] + m[2, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (k[0, 0] * x + k[0, 1] * y) / z + k[0, 2]
        v = (k[1, 1] * y) / z + k[1, 2]
    col, row = np.round(u), np.round(v)  # half to even, as np.round in OpenScene
    h, w = image_size
    visible = (z > 0) & (col >= border) & (col < w - border) & (row >= border) & (row < h - border)
    rows = np.where(visible, row, -1).astype(np.int64)
    cols = np.where(visible, col, -1).astype(np.int64)
    if depth is not None:
        if np.issubdtype(depth.dtype, np.integer):
            d_image = depth.astype(np.float64) / scale
        else:
            d_image = depth.astype(np.float64)
        d = np.zeros(len(p))
        d[visible] = d_image[rows[visible], cols[visible]]
        ok = np.isfinite(d) & (d > 0)
        with np.errstate(invalid="ignore"):
            ok &= np.abs(z - d) <= rel * d + tol
        visible &= ok
    pixels = np.stack([np.where(visible, rows, -1), np.where(visible, cols, -1)], axis=1)
    return pixels, visible


def assert_same(points, k, pose, size, **kwargs):
    got = geom.project_points(points, k, pose, size, **kwargs)
    names = {
        "depth_scale": "scale",
        "relative_depth_tolerance": "rel",
        "absolute_depth_tolerance": "tol",
    }
    ref_kwargs = {names.get(key, key): value for key, value in kwargs.items()}
    pixels, visible = reference_project(points, k, pose, size, **ref_kwargs)
    np.testing.assert_array_equal(got.visible, visible)
    np.testing.assert_array_equal(got.pixels, pixels)
    assert got.pixels.dtype == np.int64 and got.visible.dtype == np.bool_
    assert_compact_matches_full(got, geom.project_visible_points(points, k, pose, size, **kwargs))
    return got


def assert_compact_matches_full(full, compact):
    """The compact form lists exactly the full form's visible points, with their pixels."""
    assert compact.indices.dtype == np.int64 and compact.pixels.dtype == np.int32
    np.testing.assert_array_equal(compact.indices, np.flatnonzero(full.visible))
    np.testing.assert_array_equal(compact.pixels, full.pixels[full.visible])
    assert compact.pixels.shape == (compact.num_visible, 2)
    assert compact.image_size == full.image_size


K_SCANNET = geom.intrinsics_matrix(577.870605, 577.870605, 319.5, 239.5)


class TestProjectPoints:
    @pytest.mark.parametrize("seed", range(5))
    def test_random_cameras_match_reference(self, seed):
        rng = np.random.default_rng(seed)
        points = rng.uniform(-3, 3, size=(20_000, 3))
        pose = random_pose(rng)
        k = geom.scale_intrinsics(K_SCANNET, (480, 640), (240, 320))
        got = assert_same(points, k, pose, (240, 320), border=int(rng.integers(0, 12)))
        assert 0 < got.num_visible < len(points)

    @pytest.mark.parametrize("seed", range(4))
    def test_random_depth_occlusion_matches_reference(self, seed):
        rng = np.random.default_rng(100 + seed)
        points = rng.uniform(-2, 2, size=(20_000, 3))
        pose = random_pose(rng)
        raw = rng.integers(500, 6000, size=(240, 320)).astype(np.uint16)
        raw[rng.random(raw.shape) < 0.1] = 0
        k = geom.scale_intrinsics(K_SCANNET, (480, 640), (240, 320))
        got = assert_same(points, k, pose, (240, 320), depth=raw, border=10)
        assert got.num_visible > 100
        metres = raw.astype(np.float32) / 1000
        metres[rng.random(raw.shape) < 0.05] = 0.0  # 0 = no depth (NaN is refused)
        assert_same(
            points,
            k,
            pose,
            (240, 320),
            depth=metres,
            relative_depth_tolerance=0.02,
            absolute_depth_tolerance=0.05,
        )
        # Any integer dtype is raw depth; Matterport's scale.
        assert_same(points, k, pose, (240, 320), depth=raw.astype(np.int32), depth_scale=4000.0)

    def test_depth_pixels_must_be_finite_and_non_negative(self):
        points = np.array([[0.0, 0.0, 1.0]])
        k = (2.0, 2.0, 2.0, 2.0)
        for bad in (-1.0, -1e-30, np.nan, np.inf, -np.inf):
            depth = np.ones((4, 5), np.float32)
            depth[2, 1] = bad
            depth[3, 4] = -1.0  # a later bad pixel: the first one is named
            with pytest.raises(GeomError, match=r"depth must be finite and >= 0.*row 2, col 1"):
                geom.project_points(points, k, np.eye(4), (4, 5), depth=depth)
        # 0 is "no depth", not an error; float64 and integer images go through the same checks.
        depth = np.zeros((4, 5))
        assert not geom.project_points(points, k, np.eye(4), (4, 5), depth=depth).visible.any()
        with pytest.raises(GeomError, match="depth values must fit uint16"):
            geom.project_points(points, k, np.eye(4), (4, 5), depth=np.full((4, 5), -1))

    def test_scalar_options_are_numbers(self):
        points = np.zeros((1, 3))
        for name, value, error in [
            ("relative_depth_tolerance", "abc", TypeError),
            ("relative_depth_tolerance", np.nan, GeomError),
            ("absolute_depth_tolerance", None, TypeError),
            ("absolute_depth_tolerance", np.inf, GeomError),
            ("depth_scale", True, TypeError),
            ("border", True, TypeError),
            ("border", 1.5, TypeError),
        ]:
            with pytest.raises(error, match=name):
                geom.project_points(points, K_SCANNET, np.eye(4), (480, 640), **{name: value})
        for name, value, error, message in [
            ("cx", np.nan, GeomError, "cx must be finite"),
            ("cy", np.inf, GeomError, "cy must be finite"),
            ("cx", None, TypeError, "cx must be a number, got NoneType"),
            ("cy", "1", TypeError, "cy must be a number, got str"),
            ("fx", True, TypeError, "fx must be a number, got bool"),
            ("fy", np.nan, GeomError, "fy must be finite"),
        ]:
            values = {"fx": 1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0, name: value}
            with pytest.raises(error, match=message):
                geom.intrinsics_matrix(**values)
        assert geom.intrinsics_matrix(np.float32(2), 3, np.int64(1), 0.5)[0, 2] == 1.0

    def test_points_exactly_on_the_border(self):
        # fx = fy = 1, c = 0, z = 1, identity pose: u = x, v = y exactly.
        k = geom.intrinsics_matrix(1.0, 1.0, 0.0, 0.0)
        xs = np.array(
            [-0.5, -0.5000001, 0.5, 9.5, 10.5, 9.4999, 629.5, 630.5, 638.5, 639.5, 639.49, 640.0]
        )
        points = np.stack([xs, np.full_like(xs, 240.0), np.ones_like(xs)], axis=1)
        got = assert_same(points, k, np.eye(4), (480, 640))
        # round half to even: -0.5 → 0 (in), 639.5 → 640 (out), 638.5 → 638 (in).
        expected = [True, False, True, True, True, True, True, True, True, False, True, False]
        np.testing.assert_array_equal(got.visible, expected)
        assert got.pixels[0].tolist() == [240, 0] and got.pixels[8].tolist() == [240, 638]
        cut = assert_same(points, k, np.eye(4), (480, 640), border=10)
        # 9.5 → 10 (kept), 9.4999 → 9 (cut), 629.5 → 630 (cut: last kept column is 629).
        np.testing.assert_array_equal(
            cut.visible,
            [False, False, False, True, True, False, False, False, False, False, False, False],
        )
        rows = np.stack([np.full_like(xs, 320.0), xs, np.ones_like(xs)], axis=1)
        assert_same(rows, k, np.eye(4), (640, 480), border=10)

    def test_points_behind_or_on_the_camera_plane(self):
        k = geom.intrinsics_matrix(10.0, 10.0, 4.0, 4.0)
        points = np.array([[0, 0, 1.0], [0, 0, 0.0], [0, 0, -1.0], [0, 0, 1e-300], [0.1, 0, -0.1]])
        got = assert_same(points, k, np.eye(4), (8, 8))
        np.testing.assert_array_equal(got.visible, [True, False, False, True, False])
        assert got.depth.tolist() == [1.0, 0.0, -1.0, 0.0, -0.10000000149011612]
        depth = np.full((8, 8), 1.0, np.float32)
        got = assert_same(points, k, np.eye(4), (8, 8), depth=depth)
        np.testing.assert_array_equal(got.visible, [True, False, False, False, False])

    def test_occlusion_threshold_is_inclusive(self):
        k = geom.intrinsics_matrix(1.0, 1.0, 0.0, 0.0)
        # D = 2 m, tolerance 0.25·D = 0.5 m: z in [1.5, 2.5] visible, one ulp beyond not.
        z = np.array([1.5, 2.5, np.nextafter(1.5, 0), np.nextafter(2.5, 3), 2.0])
        points = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
        raw = np.full((4, 4), 2000, np.uint16)
        for depth in (raw, raw.astype(np.float32) / 1000):
            got = assert_same(points, k, np.eye(4), (4, 4), depth=depth)
            np.testing.assert_array_equal(got.visible, [True, True, False, False, True])
        # Absolute tolerance adds to the relative one: 0.1·2 + 0.3 = 0.5.
        got = assert_same(
            points,
            k,
            np.eye(4),
            (4, 4),
            depth=raw,
            relative_depth_tolerance=0.1,
            absolute_depth_tolerance=0.3,
        )
        np.testing.assert_array_equal(got.visible, [True, True, False, False, True])
        raw[0, 0] = 0  # invalid depth projects nothing
        got = geom.project_points(points, k, np.eye(4), (4, 4), depth=raw)
        assert not got.visible.any()

    def test_fx_fy_cx_cy_and_torch_and_float32(self, rng):
        import torch

        points = rng.uniform(-2, 2, size=(500, 3))
        pose = random_pose(rng)
        a = geom.project_points(points, (500.0, 510.0, 320.0, 240.0), pose, (480, 640))
        b = geom.project_points(
            torch.from_numpy(points),
            geom.intrinsics_matrix(500, 510, 320, 240),
            torch.from_numpy(pose),
            (480, 640),
        )
        np.testing.assert_array_equal(a.pixels, b.pixels)
        wide = np.asfortranarray(points.astype(np.float32))
        assert_same(wide, geom.intrinsics_matrix(500, 510, 320, 240), pose, (480, 640))

    def test_empty_points(self):
        got = geom.project_points(np.zeros((0, 3)), K_SCANNET, np.eye(4), (480, 640))
        assert got.pixels.shape == (0, 2) and got.visible.shape == (0,)
        compact = geom.project_visible_points(np.zeros((0, 3)), K_SCANNET, np.eye(4), (480, 640))
        assert compact.indices.shape == (0,) and compact.pixels.shape == (0, 2)

    def test_compact_form_over_many_chunks_and_its_errors(self, rng):
        # Many parallel chunks, most points invisible; float32 and torch-free sequences coerce.
        points = rng.uniform(-4, 4, size=(50_000, 3)).astype(np.float32)
        pose = random_pose(rng)
        full = geom.project_points(points, K_SCANNET, pose, (480, 640), border=10)
        compact = geom.project_visible_points(points, K_SCANNET, pose, (480, 640), border=10)
        assert 0 < compact.num_visible < len(points)
        assert_compact_matches_full(full, compact)
        with pytest.raises(GeomError, match="points must be finite"):
            geom.project_visible_points(
                np.array([[0, 0, 1.0], [0, np.inf, 1.0]]), K_SCANNET, np.eye(4), (480, 640)
            )
        with pytest.raises(ShapeError, match="points"):
            geom.project_visible_points(np.zeros((3, 2)), K_SCANNET, np.eye(4), (480, 640))
        with pytest.raises(ShapeError, match="depth must have shape image_size"):
            geom.project_visible_points(
                np.zeros((3, 3)), K_SCANNET, np.eye(4), (480, 640), depth=np.ones((2, 2))
            )

    def test_bad_inputs(self):
        points = np.zeros((3, 3))
        good = dict(intrinsics=K_SCANNET, world_to_camera=np.eye(4), image_size=(480, 640))

        def call(**kwargs):
            args = {**good, **kwargs}
            return geom.project_points(
                kwargs.pop("points", points),
                args["intrinsics"],
                args["world_to_camera"],
                args["image_size"],
                **{k: v for k, v in kwargs.items() if k not in good},
            )

        singular = np.eye(4)
        singular[2, 2] = 0
        with pytest.raises(GeomError, match="invertible"):
            call(world_to_camera=singular)
        with pytest.raises(GeomError, match="world_to_camera must be finite"):
            call(world_to_camera=np.full((4, 4), np.nan))
        with pytest.raises(GeomError, match="last row"):
            call(world_to_camera=np.ones((4, 4)))
        with pytest.raises(GeomError, match="points must be finite"):
            call(points=np.array([[0, np.nan, 1.0]]))
        with pytest.raises(GeomError, match="focal"):
            call(intrinsics=geom.intrinsics_matrix(1, 1, 0, 0) * [[0], [1], [1]])
        with pytest.raises(GeomError, match="fx must be > 0"):
            call(intrinsics=(0.0, 500.0, 320.0, 240.0))
        with pytest.raises(ShapeError, match="depth must have shape image_size"):
            call(depth=np.ones((240, 320), np.uint16))
        with pytest.raises(ShapeError, match="intrinsics"):
            call(intrinsics=np.eye(4))
        with pytest.raises(ShapeError, match="points"):
            call(points=np.zeros((3, 2)))
        with pytest.raises(GeomError, match="depth_scale"):
            call(depth=np.ones((480, 640), np.uint16), depth_scale=0.0)
        with pytest.raises(GeomError, match="relative_depth_tolerance"):
            call(depth=np.ones((480, 640), np.uint16), relative_depth_tolerance=-0.1)
        with pytest.raises(GeomError, match="depth values must fit uint16"):
            call(depth=np.full((480, 640), 70_000))
        with pytest.raises(GeomError, match="image_size"):
            call(image_size=(0, 640))
        with pytest.raises(TypeError, match="image_size"):
            call(image_size=480)
        with pytest.raises(GeomError, match="border"):
            call(border=-1)
        with pytest.raises(GeomError, match="pinhole"):
            bad = K_SCANNET.copy()
            bad[2, 2] = 2
            call(intrinsics=bad)


class TestCameraHelpers:
    def test_scale_intrinsics_matches_openscene_for_scannet(self):
        k = geom.scale_intrinsics(K_SCANNET, (480, 640), (240, 320))
        # OpenScene's adjust_intrinsic: fx·W'/W, cx·(W'−1)/(W−1).
        assert k[0, 0] == pytest.approx(577.870605 / 2) and k[1, 1] == pytest.approx(288.9353025)
        assert k[0, 2] == pytest.approx(319.5 * 319 / 639) and k[1, 2] == pytest.approx(119.5)
        back = geom.scale_intrinsics(k, (240, 320), (480, 640))
        np.testing.assert_allclose(back, K_SCANNET)

    def test_scaled_projection_lands_on_the_same_pixel_area(self, rng):
        points = rng.uniform(-2, 2, size=(2000, 3))
        pose = random_pose(rng)
        full = geom.project_points(points, K_SCANNET, pose, (480, 640))
        k = geom.scale_intrinsics(K_SCANNET, (480, 640), (240, 320))
        half = geom.project_points(points, k, pose, (240, 320))
        both = full.visible & half.visible
        assert both.sum() > 100
        assert np.abs(full.pixels[both] // 2 - half.pixels[both]).max() <= 1

    def test_invert_pose(self, rng):
        pose = random_pose(rng)
        np.testing.assert_allclose(geom.invert_pose(pose), np.linalg.inv(pose), atol=1e-12)
        bad = pose.copy()
        bad[0, 0] = -np.inf  # ScanNet's lost-tracking poses
        with pytest.raises(GeomError, match="finite"):
            geom.invert_pose(bad)
        assert not geom.is_valid_pose(bad) and geom.is_valid_pose(pose)
        assert not geom.is_valid_pose(np.zeros((4, 4)))

    def test_resize_depth_is_nearest(self, rng):
        depth = rng.integers(0, 5000, size=(480, 640)).astype(np.uint16)
        small = geom.resize_depth(depth, (240, 320))
        np.testing.assert_array_equal(small, depth[1::2, 1::2])
        assert small.dtype == np.uint16
        big = geom.resize_depth(small, (480, 640))
        np.testing.assert_array_equal(big, np.repeat(np.repeat(small, 2, 0), 2, 1))
        with pytest.raises(ShapeError):
            geom.resize_depth(np.zeros((0, 4)), (2, 2))


def reference_render(vertices, faces, k, pose, size):
    """Brute-force depth and triangle ids: one :func:`reference_cast` ray per pixel centre."""
    h, w = size
    inv = np.linalg.inv(pose)
    rows, cols = np.mgrid[0:h, 0:w]
    y = (rows.ravel() - k[1, 2]) / k[1, 1]
    x = (cols.ravel() - k[0, 2] - k[0, 1] * y) / k[0, 0]
    d = np.stack([x, y, np.ones_like(x)], 1) @ inv[:3, :3].T
    best, ids = reference_cast(vertices, faces, np.broadcast_to(inv[:3, 3], d.shape), d)
    depth = np.where(np.isfinite(best), best, 0.0)
    return depth.reshape(h, w), ids.reshape(h, w)


def two_planes():
    """A 1×1 m square at z = 2 in front of a 10×10 m square at z = 4 (camera at the origin)."""
    square = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
    front = square * [0.5, 0.5, 1] + [0, 0, 2]
    back = square * [5, 5, 1] + [0, 0, 4]
    vertices = np.concatenate([front, back])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return vertices, faces


class TestRenderDepth:
    def test_matches_brute_force_ray_casting(self, rng):
        vertices = rng.uniform(-1.5, 1.5, size=(60, 3))
        faces = rng.integers(0, 60, size=(40, 3))
        pose = random_pose(rng, distance=4.0)
        k = geom.intrinsics_matrix(30.0, 30.0, 15.5, 11.5)
        got = geom.render_depth(vertices, faces, k, pose, (24, 32))
        depth, ids = reference_render(vertices, faces, k, pose, (24, 32))
        assert got.hit.sum() > 50
        # Hit/miss agree except on silhouette edges (float32 vs float64 rays).
        assert (got.hit != (ids >= 0)).sum() <= 3
        both = got.hit & (ids >= 0)
        np.testing.assert_allclose(got.depth[both], depth[both], rtol=1e-4, atol=1e-4)
        assert (got.triangle_ids[both] == ids[both]).mean() > 0.97
        assert np.all(got.depth[~got.hit] == 0) and got.depth.dtype == np.float32

    def test_front_visible_and_hidden_surface_not(self):
        vertices, faces = two_planes()
        k = geom.intrinsics_matrix(40.0, 40.0, 39.5, 29.5)
        render = geom.render_depth(vertices, faces, k, np.eye(4), (60, 80))
        assert render.hit.all()
        front = np.isin(render.triangle_ids, [0, 1])
        assert 0.05 < front.mean() < 0.5
        np.testing.assert_allclose(render.depth[front], 2.0, atol=1e-5)
        np.testing.assert_allclose(render.depth[~front], 4.0, atol=1e-5)

        g = np.linspace(-0.95, 0.95, 40)
        gx, gy = np.meshgrid(g, g)
        on_front = np.stack([gx.ravel() * 0.5, gy.ravel() * 0.5, np.full(gx.size, 2.0)], 1)
        behind = on_front * [2, 2, 2]  # on the back plane, in the front square's shadow
        beside = np.stack([gx.ravel() * 1.5, gy.ravel() * 0.2 + 0.7, np.full(gx.size, 4.0)], 1)
        beside = beside[np.abs(beside[:, 0]) > 1.1]  # outside the shadow (|x| ≤ 1), in the image
        points = np.concatenate([on_front, behind, beside])
        p = geom.project_points(
            points, k, np.eye(4), (60, 80), depth=render.depth, relative_depth_tolerance=0.05
        )
        n = len(on_front)
        assert p.visible[:n].all()
        assert not p.visible[n : 2 * n].any()
        in_image = geom.project_points(beside, k, np.eye(4), (60, 80)).visible
        assert in_image.sum() > 50
        np.testing.assert_array_equal(p.visible[2 * n :], in_image)
        # Without depth there is no occlusion test: the hidden points are "visible".
        assert geom.project_points(behind, k, np.eye(4), (60, 80)).visible.all()

    def test_rendered_surface_projects_back_to_its_pixel(self, rng):
        vertices, faces = two_planes()
        pose = random_pose(rng, distance=0.0)
        pose[:3, :3] = np.eye(3) + 0.05 * rng.normal(size=(3, 3))
        pose[:3, :3], _ = np.linalg.qr(pose[:3, :3])
        pose[:3, :3] *= np.sign(np.diag(_))[None, :]
        pose[:3, 3] = [0.1, -0.1, 0.0]
        k = geom.intrinsics_matrix(40.0, 42.0, 39.5, 29.5)
        render = geom.MeshRaycaster(vertices, faces).render_depth(k, pose, (60, 80))
        rows, cols = np.nonzero(render.hit)
        z = render.depth[rows, cols].astype(np.float64)
        cam = np.stack([(cols - 39.5) / 40.0 * z, (rows - 29.5) / 42.0 * z, z], 1)
        world = (cam - pose[:3, 3]) @ pose[:3, :3]
        p = geom.project_points(
            world, k, pose, (60, 80), depth=render.depth, relative_depth_tolerance=1e-4
        )
        assert p.visible.all()
        np.testing.assert_array_equal(p.pixels, np.stack([rows, cols], 1))

    def test_raycaster_reuses_its_bvh(self, rng):
        vertices, faces = two_planes()
        mesh = geom.MeshRaycaster(vertices, faces)
        assert mesh.num_triangles == 4
        k = (20.0, 20.0, 9.5, 9.5)
        a = mesh.render_depth(k, np.eye(4), (20, 20))
        b = geom.render_depth(vertices, faces, k, np.eye(4), (20, 20))
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.triangle_ids, b.triangle_ids)

    def test_bad_inputs(self):
        vertices, faces = two_planes()
        k = (20.0, 20.0, 9.5, 9.5)
        with pytest.raises(GeomError, match="faces"):
            geom.render_depth(vertices, faces + 10, k, np.eye(4), (8, 8))
        with pytest.raises(GeomError, match="at least one triangle"):
            geom.render_depth(vertices, np.zeros((0, 3), np.int64), k, np.eye(4), (8, 8))
        bad = vertices.copy()
        bad[0, 0] = np.nan
        with pytest.raises(GeomError, match="vertices must be finite"):
            geom.render_depth(bad, faces, k, np.eye(4), (8, 8))
        with pytest.raises(ShapeError):
            geom.render_depth(vertices, faces[:, :2], k, np.eye(4), (8, 8))
        with pytest.raises(TypeError):
            geom.render_depth(vertices, faces.astype(np.float64), k, np.eye(4), (8, 8))
        with pytest.raises(GeomError, match="invertible"):
            geom.render_depth(vertices, faces, k, np.zeros((4, 4)) + np.eye(4)[3], (8, 8))
        # An image too large to allocate is a MemoryError naming image_size, not an abort.
        with pytest.raises(MemoryError, match="image_size"):
            geom.render_depth(vertices, faces, k, np.eye(4), (2**31 - 1, 2**31 - 1))
        # float32 ray casting squares coordinates: vertices beyond 1e18 are refused (a triangle
        # of half-width 1e20 was silently never hit).
        huge = np.array([[-1e20, -1e20, 3], [1e20, -1e20, 3], [0, 1e20, 3]], np.float32)
        with pytest.raises(GeomError, match=r"vertices must have \|values\| <= 1e\+?18.*row 0"):
            geom.MeshRaycaster(huge, [[0, 1, 2]])
        edge = np.float32(1e18)  # the largest half-width accepted: hit
        limit = np.array([[-edge, -edge, 3], [edge, -edge, 3], [0, edge, 3]], np.float32)
        wide = geom.MeshRaycaster(limit, [[0, 1, 2]])
        assert wide.cast_rays(np.zeros(3), [[0, 0, 1]]).distances[0] == pytest.approx(3.0)


def reference_cast(vertices, faces, origins, directions):
    """Brute-force first hit of each ray (Möller–Trumbore over all triangles, float64)."""
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    v0, v1, v2 = (np.asarray(vertices, np.float64)[faces[:, i]] for i in range(3))
    e1, e2 = v1 - v0, v2 - v0
    best = np.full(len(d), np.inf)
    ids = np.full(len(d), -1)
    for f in range(len(faces)):
        p = np.cross(d, e2[f])
        det = p @ e1[f]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_det = 1.0 / det
            s = o - v0[f]
            a = (p * s).sum(1) * inv_det
            q = np.cross(s, e1[f])
            b = (d * q).sum(1) * inv_det
            t = (q @ e2[f]) * inv_det
        hit = (np.abs(det) > 1e-12) & (a >= 0) & (b >= 0) & (a + b <= 1) & (t > 0) & (t < best)
        best[hit] = t[hit]
        ids[hit] = f
    return best, ids


class TestCastRays:
    def test_matches_brute_force(self, rng):
        vertices = rng.uniform(-1.5, 1.5, size=(60, 3))
        faces = rng.integers(0, 60, size=(40, 3))
        origins = rng.uniform(-3, 3, size=(2000, 3))
        directions = rng.normal(size=(2000, 3))
        got = geom.MeshRaycaster(vertices, faces).cast_rays(origins, directions)
        t, ids = reference_cast(vertices, faces, origins, directions)
        assert got.hit.sum() > 200 and got.distances.dtype == np.float32
        assert (got.hit != (ids >= 0)).sum() <= 5  # silhouette edges (float32 vs float64)
        both = got.hit & (ids >= 0)
        assert (got.triangle_ids[both] == ids[both]).mean() > 0.99
        same = both & (got.triangle_ids == ids)
        np.testing.assert_allclose(got.distances[same], t[same], rtol=1e-4, atol=1e-4)
        assert np.isinf(got.distances[~got.hit]).all()

    def test_one_origin_max_distance_and_coercion(self):
        vertices, faces = two_planes()
        mesh = geom.MeshRaycaster(vertices, faces)
        directions = np.array([[0, 0, 1], [0.45, 0, 2], [0, 0, -1], [2, 0, 4]], np.int64)
        hits = mesh.cast_rays([0, 0, 0], directions)  # int directions, one list origin
        np.testing.assert_array_equal(hits.hit, [True, True, False, True])
        np.testing.assert_allclose(hits.distances[:2], [2.0, 1.0], rtol=1e-6)
        assert hits.triangle_ids[0] in (0, 1) and hits.triangle_ids[3] in (2, 3)
        near = mesh.cast_rays(np.zeros((4, 3)), directions.astype(np.float64), max_distance=1.5)
        np.testing.assert_array_equal(near.hit, [False, True, False, True])  # t in |direction|s
        # Non-contiguous and torch inputs give the same answer.
        strided = np.zeros((4, 6))
        strided[:, ::2] = directions
        again = mesh.cast_rays(np.zeros(3), strided[:, ::2])
        np.testing.assert_array_equal(again.triangle_ids, hits.triangle_ids)
        torch = pytest.importorskip("torch")
        tensor = mesh.cast_rays(torch.zeros(3), torch.from_numpy(directions).float())
        np.testing.assert_array_equal(tensor.triangle_ids, hits.triangle_ids)
        empty = mesh.cast_rays(np.zeros(3), np.zeros((0, 3)))
        assert empty.distances.shape == (0,) and empty.triangle_ids.dtype == np.int64

    def test_bad_inputs(self):
        vertices, faces = two_planes()
        mesh = geom.MeshRaycaster(vertices, faces)
        d = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
        with pytest.raises(ShapeError, match="origins"):
            mesh.cast_rays(np.zeros((3, 3)), d)
        with pytest.raises(ShapeError, match="origins"):
            mesh.cast_rays(np.zeros(2), d)
        with pytest.raises(ShapeError, match="directions"):
            mesh.cast_rays(np.zeros(3), d[:, :2])
        with pytest.raises(GeomError, match="directions must be non-zero"):
            mesh.cast_rays(np.zeros(3), np.zeros((2, 3)))
        with pytest.raises(GeomError, match="origins must be finite"):
            mesh.cast_rays([np.nan, 0, 0], d)
        with pytest.raises(GeomError, match="directions must be finite"):
            mesh.cast_rays(np.zeros(3), d + np.array([np.inf, 0, 0]))
        for bad in (0.0, -1.0, float("nan")):
            with pytest.raises(GeomError, match="max_distance"):
                mesh.cast_rays(np.zeros(3), d, max_distance=bad)
        with pytest.raises(TypeError):
            mesh.cast_rays(np.zeros(3), d.astype(bool))
        for bad in ("x", None, True):
            with pytest.raises(TypeError, match="max_distance must be a number"):
                mesh.cast_rays(np.zeros(3), d, max_distance=bad)
        with pytest.raises(GeomError, match="origins must have"):
            mesh.cast_rays([0, 0, 1e19], d)

    def test_any_finite_direction_length(self):
        # Directions are normalised in float64: tiny and huge norms hit like unit ones, and t
        # stays in units of the given direction.
        vertices, faces = two_planes()
        mesh = geom.MeshRaycaster(vertices, faces)
        unit = mesh.cast_rays(np.zeros(3), [[0, 0, 1]])
        assert unit.hit[0] and unit.distances[0] == pytest.approx(2.0)
        for norm in (1e-7, 1e-30, 1e30, 1e38, 3e38):
            hits = mesh.cast_rays(np.zeros(3), np.array([[0, 0, norm]], np.float32))
            assert hits.triangle_ids[0] == unit.triangle_ids[0], norm
            assert hits.distances[0] == pytest.approx(2.0 / np.float32(norm), rel=1e-6), norm
            # max_distance is in the same units.
            limit = float(hits.distances[0]) * 0.9
            assert not mesh.cast_rays(np.zeros(3), [[0, 0, norm]], max_distance=limit).hit[0]
