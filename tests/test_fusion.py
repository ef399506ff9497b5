"""ggsd.fusion against a naive per-view, per-point mean."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from ggsd import fusion, geom
from ggsd.errors import DataError, GeomError, ShapeError
from poses import random_pose

K = geom.intrinsics_matrix(60.0, 60.0, 31.5, 23.5)
SIZE = (48, 64)


def random_views(rng, count, channels=5, feature_size=(24, 32), depth=True):
    views = []
    for _ in range(count):
        raw = rng.integers(1500, 4500, size=SIZE).astype(np.uint16) if depth else None
        views.append(
            fusion.View(
                features=rng.normal(size=(channels, *feature_size)).astype(np.float32),
                intrinsics=K,
                world_to_camera=random_pose(rng, jitter=0.5),
                depth=raw,
                image_size=SIZE,
            )
        )
    return views


def naive_fuse(points, views, border=0, bilinear=False, weighting=None):
    """Per view: the projection, then per point the feature sample, summed in float64."""
    n = len(points)
    channels = views[0].features.shape[0]
    sums = np.zeros((n, channels))
    weight_sums = np.zeros(n)
    counts = np.zeros(n, np.int64)
    for view in views:
        p = geom.project_points(
            points,
            view.intrinsics,
            view.world_to_camera,
            view.image_size,
            depth=view.depth,
            border=border,
        )
        weights = np.ones(n) if weighting is None else weighting(p, view)
        features = torch.from_numpy(np.asarray(view.features, np.float32))
        h_big, w_big = view.image_size
        _, h, w = features.shape
        for i in np.flatnonzero(p.visible):
            r, c = p.pixels[i]
            if bilinear:
                # grid_sample (align_corners=False, border padding): an independent sampler.
                gx = (c + 0.5) / w_big * 2 - 1
                gy = (r + 0.5) / h_big * 2 - 1
                grid = torch.tensor([[[[gx, gy]]]], dtype=torch.float32)
                value = torch.nn.functional.grid_sample(
                    features[None],
                    grid,
                    mode="bilinear",
                    padding_mode="border",
                    align_corners=False,
                )[0, :, 0, 0].numpy()
            else:
                fr = min(int(np.floor((r + 0.5) * h / h_big)), h - 1)
                fc = min(int(np.floor((c + 0.5) * w / w_big)), w - 1)
                value = features[:, fr, fc].numpy()
            if weights[i] > 0:
                sums[i] += weights[i] * value.astype(np.float64)
                weight_sums[i] += weights[i]
                counts[i] += 1
    mask = weight_sums > 0
    return sums[mask] / weight_sums[mask, None], mask, counts


def naive_view_weights(points, normals, view, visible, weighting):
    """Per point, in float64: |cos| of normal vs viewing ray and/or 1 / distance; 0 if unseen."""
    pose = np.asarray(view.world_to_camera, np.float64)
    centre = -np.linalg.inv(pose[:3, :3]) @ pose[:3, 3]
    weights = np.zeros(len(points))
    for i in np.flatnonzero(visible):
        ray = points[i] - centre
        distance = np.linalg.norm(ray)
        weight = 1.0
        if weighting != "inverse_distance":
            length = np.linalg.norm(normals[i])
            if length > 0:
                weight *= abs(np.dot(normals[i], ray)) / (length * distance)
        if weighting != "viewing_angle":
            weight /= max(distance, 1e-3)
        weights[i] = weight
    return weights


@pytest.fixture
def scene(rng):
    points = rng.uniform(-1.5, 1.5, size=(3000, 3))
    # 18×24 features on 48×64 images: a non-integer ratio, so the pixel-centre mapping matters.
    return points, random_views(rng, 6, feature_size=(18, 24))


class TestFuse:
    def test_matches_naive_mean_float32(self, scene):
        points, views = scene
        got = fusion.fuse(points, views, dtype=np.float32, border=2)
        mean, mask, counts = naive_fuse(points, views, border=2)
        np.testing.assert_array_equal(got.feature_mask, mask)
        np.testing.assert_array_equal(got.counts, counts)
        assert got.features.dtype == np.float32 and got.features.shape == (mask.sum(), 5)
        np.testing.assert_allclose(got.features, mean, rtol=1e-5, atol=1e-6)
        assert 0.1 < mask.mean() < 1.0 and counts.max() >= 2 and got.num_views == 6

    def test_nearest_is_bitwise_the_float32_sum_in_view_order(self, rng):
        # 37 channels: two full 16-channel groups and a narrow one. The reference adds each
        # view's float32 samples to float32 sums in view order (the documented order), then
        # divides by the count in float32: any change of the order of additions shows up here.
        points = rng.uniform(-1.5, 1.5, size=(4000, 3))
        views = random_views(rng, 7, channels=37, feature_size=(18, 24))
        got = fusion.fuse(points, views, dtype=np.float32, border=1)
        sums = np.zeros((len(points), 37), np.float32)
        counts = np.zeros(len(points), np.int64)
        for view in views:
            p = geom.project_points(
                points, K, view.world_to_camera, SIZE, depth=view.depth, border=1
            )
            idx = np.flatnonzero(p.visible)
            rows = np.minimum(((p.pixels[idx, 0] + 0.5) * 18 / SIZE[0]).astype(np.int64), 17)
            cols = np.minimum(((p.pixels[idx, 1] + 0.5) * 24 / SIZE[1]).astype(np.int64), 23)
            sums[idx] += view.features[:, rows, cols].T
            counts[idx] += 1
        mask = counts > 0
        want = sums[mask] / counts[mask, None].astype(np.float32)
        np.testing.assert_array_equal(got.feature_mask, mask)
        np.testing.assert_array_equal(got.features.view(np.uint32), want.view(np.uint32))
        assert counts.max() >= 3

    @pytest.mark.parametrize("sampling", ["nearest", "bilinear"])
    def test_channels_last_maps_are_bitwise_the_same(self, rng, sampling):
        points = rng.uniform(-1.5, 1.5, size=(3000, 3))
        views = random_views(rng, 5, channels=37, feature_size=(18, 24))
        want = fusion.fuse(points, views, dtype=np.float32, sampling=sampling)
        last = []
        for index, view in enumerate(views):
            hwc = np.ascontiguousarray(view.features.transpose(1, 2, 0))
            features = hwc.transpose(2, 0, 1)  # (C, h, w) with channels-last strides
            if index % 2:
                # [0] of a (1, C, h, w) model output in torch.channels_last memory format.
                batch = torch.from_numpy(view.features)[None]
                features = batch.contiguous(memory_format=torch.channels_last)[0]
            last.append(dataclasses.replace(view, features=features))
        got = fusion.fuse(points, last, dtype=np.float32, sampling=sampling)
        np.testing.assert_array_equal(got.features.view(np.uint32), want.features.view(np.uint32))
        np.testing.assert_array_equal(got.counts, want.counts)
        # The two-step path (with weights) takes channels-last maps too.
        weighted = fusion.fuse(
            points,
            last,
            dtype=np.float32,
            sampling=sampling,
            weighting=lambda p, v: p.visible * 1.0,
        )
        np.testing.assert_array_equal(weighted.features, want.features)

    def test_channels_last_non_finite_sample_leaves_the_accumulator_unchanged(self, scene):
        points, views = scene
        acc = fusion.FusionAccumulator(len(points), 5)
        p = geom.project_points(points, K, views[0].world_to_camera, SIZE, depth=views[0].depth)
        acc.add_view(p, views[0].features)
        before = acc.means(np.float32)
        hwc = np.ascontiguousarray(views[0].features.transpose(1, 2, 0))
        hwc[..., 3] = np.nan
        with pytest.raises(GeomError, match="channel 3"):
            acc.add_view(p, hwc.transpose(2, 0, 1))
        with pytest.raises(GeomError, match="channel 3"):
            acc.add_view_from_camera(
                points,
                K,
                views[0].world_to_camera,
                SIZE,
                hwc.transpose(2, 0, 1),
                depth=views[0].depth,
            )
        after = acc.means(np.float32)
        assert acc.num_views == 1
        np.testing.assert_array_equal(after.features, before.features)
        np.testing.assert_array_equal(after.counts, before.counts)

    def test_float16_within_rounding(self, scene):
        points, views = scene
        half = fusion.fuse(points, views)
        full = fusion.fuse(points, views, dtype=np.float32)
        assert half.features.dtype == np.float16
        np.testing.assert_array_equal(half.features, full.features.astype(np.float16))
        mean, _, _ = naive_fuse(points, views)
        np.testing.assert_allclose(half.features, mean, rtol=2**-10, atol=2**-14)

    def test_float16_rounding_edge_cases_match_numpy(self):
        values = np.array(
            [
                65519,
                65520,
                1e5,
                -1e5,
                2**-25,
                1.5 * 2**-25,
                2**-24,
                1 + 2**-11,
                1 + 3 * 2**-11,
                -3e-5,  # (-0.0 would average to +0.0: 0.0 + -0.0 = +0.0)
                6e-8,
                0.1,
                1 / 3,
                2**-14,
                2**-14 - 2**-25,
            ],
            dtype=np.float32,
        )
        maps = np.broadcast_to(values[:, None, None], (len(values), 6, 8)).copy()
        view = fusion.View(maps, geom.intrinsics_matrix(10, 10, 3.5, 2.5), np.eye(4), None, (6, 8))
        got = fusion.fuse(np.array([[0.0, 0.0, 1.0]]), [view])
        with np.errstate(over="ignore"):  # ±1e5 overflow to ±inf, as intended
            want = values.astype(np.float16)
        np.testing.assert_array_equal(got.features[0].view(np.uint16), want.view(np.uint16))

    def test_bilinear_matches_grid_sample(self, rng):
        points = rng.uniform(-1.5, 1.5, size=(400, 3))
        views = random_views(rng, 3, channels=3, feature_size=(17, 23), depth=False)
        # Aspect 17/48 vs 23/64 differs by 1.4%: still accepted (≤ 2%).
        got = fusion.fuse(points, views, sampling="bilinear", dtype=np.float32)
        mean, mask, _ = naive_fuse(points, views, bilinear=True)
        np.testing.assert_array_equal(got.feature_mask, mask)
        np.testing.assert_allclose(got.features, mean, rtol=1e-5, atol=1e-5)

    def test_same_resolution_features_and_generator_input(self, rng):
        points = rng.uniform(-1.5, 1.5, size=(1000, 3))
        views = random_views(rng, 4, feature_size=SIZE)
        got = fusion.fuse(points, (v for v in views), dtype=np.float32)
        mean, mask, _ = naive_fuse(points, views)
        np.testing.assert_array_equal(got.feature_mask, mask)
        np.testing.assert_allclose(got.features, mean, rtol=1e-5, atol=1e-6)
        dense = got.dense(fill=np.nan)
        assert dense.shape == (1000, 5) and np.isnan(dense[~mask]).all()

    def test_weighting_is_a_weighted_mean(self, scene):
        points, views = scene

        def weighting(p, view):
            return 1.0 / np.maximum(p.depth, 0.1) ** 2

        got = fusion.fuse(points, views, dtype=np.float32, weighting=weighting)
        mean, mask, _ = naive_fuse(points, views, weighting=weighting)
        np.testing.assert_array_equal(got.feature_mask, mask)
        np.testing.assert_allclose(got.features, mean, rtol=1e-5, atol=1e-6)
        plain = fusion.fuse(points, views, dtype=np.float32)
        assert not np.allclose(plain.features, got.features)

    @pytest.mark.parametrize(
        "weighting", ["viewing_angle", "inverse_distance", "viewing_angle_over_distance"]
    )
    def test_builtin_weighting_is_the_naive_weighted_mean(self, scene, rng, weighting):
        points, views = scene
        # Unnormalised, randomly signed normals; a few zero normals (no orientation: weight 1).
        normals = rng.normal(size=points.shape) * rng.uniform(0.1, 3.0, size=(len(points), 1))
        normals[:50] = 0.0
        got = fusion.fuse(
            points, views, dtype=np.float32, border=2, weighting=weighting, normals=normals
        )

        def want(p, view):
            return naive_view_weights(points, normals, view, p.visible, weighting)

        mean, mask, counts = naive_fuse(points, views, border=2, weighting=want)
        np.testing.assert_array_equal(got.feature_mask, mask)
        np.testing.assert_array_equal(got.counts, counts)
        np.testing.assert_allclose(got.features, mean, rtol=1e-4, atol=1e-5)
        plain = fusion.fuse(points, views, dtype=np.float32, border=2)
        np.testing.assert_array_equal(plain.feature_mask, mask)
        assert not np.allclose(plain.features, got.features)

    def test_view_weights_match_numpy(self, scene, rng):
        points, views = scene
        normals = rng.normal(size=points.shape)
        view = views[0]
        p = geom.project_points(points, K, view.world_to_camera, SIZE, depth=view.depth)
        for weighting in geom.VIEW_WEIGHTINGS:
            got = geom.view_weights(
                points,
                K,
                view.world_to_camera,
                SIZE,
                p.visible,
                weighting=weighting,
                normals=normals,
            )
            assert got.dtype == np.float32 and got.shape == (len(points),)
            want = naive_view_weights(points, normals, view, p.visible, weighting)
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
            assert (got[~p.visible] == 0).all() and (got[p.visible] > 0).all()

    def test_weighting_bad_inputs(self, scene):
        points, views = scene
        with pytest.raises(GeomError, match="weighting must be one of"):
            fusion.fuse(points, views, weighting="cosine")
        with pytest.raises(GeomError, match="needs normals"):
            fusion.fuse(points, views, weighting="viewing_angle")
        with pytest.raises(ShapeError, match="normals"):
            fusion.fuse(points, views, weighting="viewing_angle", normals=np.ones((3, 3)))
        bad = np.ones(points.shape)
        bad[7] = np.nan
        with pytest.raises(GeomError, match="normals must be finite"):
            fusion.fuse(points, views, weighting="viewing_angle", normals=bad)
        with pytest.raises(TypeError, match="weighting"):
            fusion.fuse(points, views, weighting=3)
        with pytest.raises(GeomError, match="weighting must be"):
            geom.view_weights(points, K, np.eye(4), SIZE, np.ones(len(points), bool), weighting="x")
        with pytest.raises(ShapeError, match="visible"):
            geom.view_weights(
                points, K, np.eye(4), SIZE, np.ones(3, bool), weighting="inverse_distance"
            )

    def test_torch_float16_features(self, scene):
        points, views = scene
        halves = [
            fusion.View(
                torch.from_numpy(v.features).half(), v.intrinsics, v.world_to_camera, v.depth
            )
            for v in views
        ]
        got = fusion.fuse(points, halves, dtype=np.float32)
        mean, mask, _ = naive_fuse(
            points,
            [
                fusion.View(
                    v.features.numpy().astype(np.float32),
                    v.intrinsics,
                    v.world_to_camera,
                    v.depth,
                    SIZE,
                )
                for v in halves
            ],
        )
        np.testing.assert_array_equal(got.feature_mask, mask)
        np.testing.assert_allclose(got.features, mean, rtol=1e-5, atol=1e-6)

    def test_bad_inputs(self, scene):
        points, views = scene
        with pytest.raises(GeomError, match="at least one view"):
            fusion.fuse(points, [])
        mixed = [
            views[0],
            fusion.View(np.zeros((4, 24, 32), np.float32), K, np.eye(4), views[0].depth),
        ]
        with pytest.raises(ShapeError, match="features"):
            fusion.fuse(points, mixed)
        with pytest.raises(ShapeError, match="aspect ratio"):
            fusion.fuse(
                points,
                [fusion.View(np.zeros((5, 24, 24), np.float32), K, np.eye(4), views[0].depth)],
            )
        with pytest.raises(ShapeError, match="depth must have shape"):
            fusion.fuse(
                points,
                [fusion.View(views[0].features, K, np.eye(4), np.ones((24, 32), np.uint16), SIZE)],
            )
        singular = np.eye(4)
        singular[1, 1] = 0
        with pytest.raises(GeomError, match="invertible"):
            fusion.fuse(points, [fusion.View(views[0].features, K, singular, views[0].depth)])
        nan = views[0].features.copy()
        nan[3] = np.nan
        with pytest.raises(GeomError, match=r"features must be finite.*channel 3"):
            fusion.fuse(points, [fusion.View(nan, K, np.eye(4), views[0].depth)])
        with pytest.raises(GeomError, match="neither depth nor image_size"):
            fusion.fuse(points, [fusion.View(views[0].features, K, np.eye(4))])
        with pytest.raises(GeomError, match="weights must be >= 0"):
            fusion.fuse(points, views, weighting=lambda p, v: -np.ones(len(points)))
        with pytest.raises(TypeError, match="dtype"):
            fusion.fuse(points, views, dtype=np.float64)
        with pytest.raises(ValueError, match="sampling"):
            fusion.fuse(points, views, sampling="cubic")
        with pytest.raises(ShapeError):
            fusion.fuse(points, [fusion.View(np.zeros((5, 24)), K, np.eye(4), views[0].depth)])


def box_room():
    """A 4 × 4 × 3 m box (12 triangles, normals irrelevant: two-sided) and points on its walls."""
    corners = np.array([[x, y, z] for x in (-2, 2) for y in (-2, 2) for z in (0, 3)], np.float64)
    faces = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return corners, faces


class TestFuseScene:
    def make_frames(self, rng, tmp_path, count=6):
        vertices, faces = box_room()
        mesh = geom.MeshRaycaster(vertices, faces)
        folder = tmp_path / "features"
        folder.mkdir()
        frames = []
        for i in range(count):
            angle = 2 * np.pi * i / count
            # Camera at the room centre looking horizontally (camera +Z = world direction).
            forward = np.array([np.cos(angle), np.sin(angle), 0.0])
            down = np.array([0.0, 0.0, -1.0])
            right = np.cross(down, forward)
            camera_to_world = np.eye(4)
            camera_to_world[:3, :3] = np.stack([right, down, forward], axis=1)
            camera_to_world[:3, 3] = [0.1, -0.2, 1.5]
            render = mesh.render_depth(K, geom.invert_pose(camera_to_world), SIZE)
            depth = np.round(render.depth * 1000).astype(np.uint16)
            features = rng.normal(size=(8, 24, 32)).astype(np.float32)
            if i % 2:
                np.save(folder / f"{i:04d}.npy", features)
            else:
                torch.save(torch.from_numpy(features).half(), folder / f"{i:04d}.pt")
            frames.append(
                fusion.Frame(f"{i:04d}", np.zeros((*SIZE, 3), np.uint8), depth, camera_to_world, K)
            )
        return frames, folder

    def test_writes_openscene_file_and_matches_fuse(self, rng, tmp_path):
        frames, folder = self.make_frames(rng, tmp_path)
        bad = frames[2].camera_to_world.copy()
        bad[0, 0] = -np.inf
        frames[2] = fusion.Frame(frames[2].name, frames[2].color, frames[2].depth, bad, K)
        g = np.linspace(-1.9, 1.9, 30)
        wall_points = [
            np.stack([np.full(g.size, s * 2.0), g, np.full(g.size, 1.5)], 1) for s in (-1, 1)
        ]
        points = np.concatenate([*wall_points, rng.uniform(-1.9, 1.9, (200, 3)) * [1, 1, 0]])
        extractor = fusion.PrecomputedFeatures(folder)
        assert extractor.channels == 8
        out = tmp_path / "scene0000_00_0.pt"
        fused = fusion.fuse_scene(points, frames, extractor, out, frame_step=1, border=1)
        assert fused.skipped == ("0002",) and fused.num_views == 5
        views = [
            fusion.View(extractor(f), f.intrinsics, geom.invert_pose(f.camera_to_world), f.depth)
            for i, f in enumerate(frames)
            if i != 2
        ]
        direct = fusion.fuse(points, views, border=1)
        np.testing.assert_array_equal(fused.features, direct.features)
        np.testing.assert_array_equal(fused.feature_mask, direct.feature_mask)
        # Wall points at the camera height are seen; points inside the room's floor plane z = 0
        # lie on the floor surface and are seen from above too.
        assert fused.feature_mask[:60].mean() > 0.5
        stored = torch.load(out, weights_only=True)
        assert {"feat", "mask_full"} <= set(stored)
        assert stored["feat"].dtype == torch.float16 and stored["mask_full"].dtype == torch.bool
        assert stored["feat"].shape == (int(fused.feature_mask.sum()), 8)
        np.testing.assert_array_equal(stored["feat"].numpy(), fused.features)
        np.testing.assert_array_equal(stored["mask_full"].numpy(), fused.feature_mask)
        assert not list(tmp_path.glob(".*.tmp"))

    def test_frame_step_and_image_extractor(self, rng, tmp_path):
        frames, _ = self.make_frames(rng, tmp_path)
        seen = []

        def model(color):
            seen.append(color.shape)
            return np.ones((3, 12, 16), np.float32) * len(seen)

        extractor = fusion.ImageFeatureExtractor(model, channels=3)
        # Points on the four walls (x or y = ±2 m), between 0.5 and 2.5 m high.
        points = rng.uniform(-1.9, 1.9, (500, 3)) * [1, 1, 0] + [0, 0, 1.5]
        points[:, 2] += rng.uniform(-1, 1, 500)
        axis = rng.integers(0, 2, 500)
        points[np.arange(500), axis] = rng.choice([-2.0, 2.0], 500)
        fused = fusion.fuse_scene(points, frames, extractor, frame_step=2, dtype=np.float32)
        assert fused.feature_mask.sum() > 30  # 3 views of 56° × 44° each
        assert fused.num_views == 3 and seen == [(*SIZE, 3)] * 3
        assert np.all((fused.features >= 1) & (fused.features <= 3))

    def test_missing_feature_map(self, rng, tmp_path):
        frames, folder = self.make_frames(rng, tmp_path, count=2)
        (folder / "0001.npy").unlink()
        with pytest.raises(DataError, match="no feature map for frame '0001'"):
            fusion.fuse_scene(
                np.zeros((5, 3)), frames, fusion.PrecomputedFeatures(folder), frame_step=1
            )
        with pytest.raises(DataError, match=r"no \.npy or \.pt"):
            fusion.PrecomputedFeatures(tmp_path / "nothing")


_HUGE_ACCUMULATOR = """
import sys
from ggsd import fusion
try:
    fusion.FusionAccumulator(int(sys.argv[1]), 1)
except Exception as err:  # MemoryError expected; a PanicException would escape this
    print(type(err).__name__, err)
"""


class TestFusionAccumulator:
    @pytest.mark.parametrize("num_points", [2**36, 2**40, 2**61])
    def test_impossible_sizes_raise_memory_error(self, num_points):
        # In a subprocess: a regression (an abort on the failed allocation) must not kill pytest.
        run = subprocess.run(
            [sys.executable, "-c", _HUGE_ACCUMULATOR, str(num_points)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert run.returncode == 0, run.stderr[-2000:]
        assert run.stdout.startswith("MemoryError num_points: cannot allocate"), run.stdout

    def test_add_honours_visible_and_refuses_visible_pixels_outside(self, scene):
        points, views = scene
        view = views[0]
        p = geom.project_points(
            points, view.intrinsics, view.world_to_camera, view.image_size, depth=view.depth
        )
        assert p.num_visible > 10
        acc = fusion.FusionAccumulator(len(points), 5)
        acc.add_view(dataclasses.replace(p, visible=np.zeros(len(points), bool)), view.features)
        assert acc.num_views == 1 and not acc.means(np.float32).feature_mask.any()
        # Half of the visible points hidden: exactly those are not fused; their pixels (still
        # inside the image) do not matter.
        hidden = p.visible.copy()
        hidden[np.flatnonzero(p.visible)[::2]] = False
        acc = fusion.FusionAccumulator(len(points), 5)
        acc.add_view(dataclasses.replace(p, visible=hidden), view.features)
        np.testing.assert_array_equal(acc.means(np.float32).feature_mask, hidden)
        # A visible point at a pixel outside the image is an error naming it.
        first = int(np.flatnonzero(p.visible)[0])
        for pixel in [(-5, 3), (3, -1), (SIZE[0], 0), (0, SIZE[1])]:
            pixels = p.pixels.copy()
            pixels[first] = pixel
            bad = dataclasses.replace(p, pixels=pixels)
            with pytest.raises(GeomError, match=rf"row {first} = \({pixel[0]}, {pixel[1]}\)"):
                acc.add_view(bad, view.features)
        assert acc.num_views == 1
        with pytest.raises(TypeError, match="visible must be a bool array"):
            acc.add_view(dataclasses.replace(p, visible=p.visible.astype(np.int8)), view.features)
        with pytest.raises(ShapeError, match="visible"):
            acc.add_view(dataclasses.replace(p, visible=p.visible[:-1]), view.features)

    def test_options_are_type_checked(self, scene):
        points, _ = scene
        with pytest.raises(TypeError, match="channels must be an int"):
            fusion.FusionAccumulator(len(points), True)
        # fuse checks its options before reading any view.
        for name, value, error in [
            ("relative_depth_tolerance", "abc", TypeError),
            ("absolute_depth_tolerance", None, TypeError),
            ("depth_scale", True, TypeError),
            ("relative_depth_tolerance", float("nan"), GeomError),
            ("border", 1.0, TypeError),
        ]:
            with pytest.raises(error, match=name):
                fusion.fuse(points, iter(()), **{name: value})

    def test_streaming_equals_fuse_and_errors_leave_it_unchanged(self, scene):
        points, views = scene
        acc = fusion.FusionAccumulator(len(points), 5)
        with pytest.raises(GeomError, match="at least one view"):
            acc.means()
        for view in views:
            p = geom.project_points(
                points, view.intrinsics, view.world_to_camera, view.image_size, depth=view.depth
            )
            acc.add_view(p, view.features)
            with pytest.raises(ShapeError):
                acc.add_view(p, view.features[:4])
        assert acc.num_views == len(views)
        got = acc.means(np.float32)
        want = fusion.fuse(points, views, dtype=np.float32)
        np.testing.assert_array_equal(got.features, want.features)
        np.testing.assert_array_equal(got.feature_mask, want.feature_mask)
        np.testing.assert_array_equal(got.counts, want.counts)

    @pytest.mark.parametrize("dtype", [np.float16, np.float32])
    def test_taken_means_are_bitwise_the_means_and_use_it_up(self, scene, dtype):
        points, views = scene
        acc = fusion.FusionAccumulator(len(points), 5)  # odd C: halves straddle words
        for view in views:
            acc.add_view_from_camera(
                points, view.intrinsics, view.world_to_camera, SIZE, view.features, depth=view.depth
            )
        want = acc.means(dtype)
        assert acc.means(dtype).features.tobytes() == want.features.tobytes()  # goes on
        got = acc.take_means(dtype)
        assert got.features.dtype == dtype and got.features.shape == want.features.shape
        bits = np.uint16 if dtype == np.float16 else np.uint32
        np.testing.assert_array_equal(got.features.view(bits), want.features.view(bits))
        np.testing.assert_array_equal(got.feature_mask, want.feature_mask)
        np.testing.assert_array_equal(got.counts, want.counts)
        assert got.num_views == len(views)
        view = views[0]
        with pytest.raises(GeomError, match="create a new accumulator"):
            acc.add_view_from_camera(
                points, view.intrinsics, view.world_to_camera, SIZE, view.features
            )
        for again in (acc.means, acc.take_means):
            with pytest.raises(GeomError, match="create a new accumulator"):
                again(dtype)

    @pytest.mark.parametrize("sampling", ["nearest", "bilinear"])
    def test_add_view_from_camera_is_bitwise_add_view_of_the_projection(self, scene, sampling):
        points, views = scene
        one_call = fusion.FusionAccumulator(len(points), 5)
        two_steps = fusion.FusionAccumulator(len(points), 5)
        options = {"depth_scale": 1200.0, "relative_depth_tolerance": 0.3, "border": 3}
        for index, view in enumerate(views):
            depth = view.depth if index % 2 else None  # with and without the occlusion test
            one_call.add_view_from_camera(
                points.tolist() if index == 0 else points,  # coerced like project_points
                view.intrinsics,
                view.world_to_camera,
                SIZE,
                torch.from_numpy(view.features),
                depth=depth,
                sampling=sampling,
                **options,
            )
            p = geom.project_points(
                points, view.intrinsics, view.world_to_camera, SIZE, depth=depth, **options
            )
            two_steps.add_view(p, view.features, sampling=sampling)
        got, want = one_call.means(np.float32), two_steps.means(np.float32)
        np.testing.assert_array_equal(got.features.view(np.uint32), want.features.view(np.uint32))
        np.testing.assert_array_equal(got.feature_mask, want.feature_mask)
        np.testing.assert_array_equal(got.counts, want.counts)

    def test_a_non_finite_channels_first_feature_closes_it(self, scene):
        points, views = scene
        acc = fusion.FusionAccumulator(len(points), 5)
        acc.add_view_from_camera(points, K, views[0].world_to_camera, SIZE, views[0].features)
        bad = views[0].features.copy()
        bad[2] = np.nan
        with pytest.raises(GeomError, match="channel 2"):
            acc.add_view_from_camera(points, K, views[0].world_to_camera, SIZE, bad)
        with pytest.raises(GeomError, match="partly added"):
            acc.means()
        with pytest.raises(GeomError, match="partly added"):
            acc.add_view_from_camera(points, K, views[0].world_to_camera, SIZE, views[0].features)
        with pytest.raises(TypeError):
            fusion.FusionAccumulator(len(points), 5, staged=False)  # the option is gone

    def test_point_blocks_give_the_array_result(self, scene):
        points, views = scene
        blocks = geom.PointBlocks(points)
        assert blocks.num_points == len(points) and blocks.num_blocks == -(-len(points) // 256)
        plain = fusion.FusionAccumulator(len(points), 5)
        culled = fusion.FusionAccumulator(len(points), 5)
        for view in views:
            for acc, p in ((plain, points), (culled, blocks)):
                acc.add_view_from_camera(
                    p, K, view.world_to_camera, SIZE, view.features, depth=view.depth, border=2
                )
        want, got = plain.means(np.float32), culled.means(np.float32)
        np.testing.assert_array_equal(got.features.view(np.uint32), want.features.view(np.uint32))
        np.testing.assert_array_equal(got.counts, want.counts)
        # fuse() culls from its second view on: the same as the plain accumulator.
        fused = fusion.fuse(points, views, border=2, dtype=np.float32)
        np.testing.assert_array_equal(fused.features.view(np.uint32), want.features.view(np.uint32))
        with pytest.raises(ShapeError, match="points"):
            plain.add_view_from_camera(
                geom.PointBlocks(points[:-1]), K, views[0].world_to_camera, SIZE, views[0].features
            )
        bad = points.copy()
        bad[3, 2] = np.inf
        with pytest.raises(GeomError, match="points must be finite"):
            geom.PointBlocks(bad)
        with pytest.raises(ShapeError, match="points"):
            geom.PointBlocks(points[:, :2])

    def test_add_view_from_camera_bad_inputs_leave_it_unchanged(self, scene):
        points, views = scene
        view = views[0]
        acc = fusion.FusionAccumulator(len(points), 5)
        acc.add_view_from_camera(points, K, view.world_to_camera, SIZE, view.features)
        before = acc.means(np.float32)
        bad_points = points.copy()
        bad_points[7, 1] = np.nan
        # (A non-finite channels-first feature closes it instead: see the test above.)
        cases = [
            (GeomError, "points", {"points": bad_points}),
            (ShapeError, "points", {"points": points[:-1]}),
            (ShapeError, "features", {"features": view.features[:4]}),
            (ShapeError, "depth", {"depth": view.depth[:-1]}),
            (GeomError, "depth_scale", {"depth": view.depth, "depth_scale": 0.0}),
            (GeomError, "focal", {"intrinsics": np.diag([0.0, 1.0, 1.0])}),
        ]
        for error, match, change in cases:
            arguments = {
                "points": points,
                "intrinsics": K,
                "world_to_camera": view.world_to_camera,
                "image_size": SIZE,
                "features": view.features,
            }
            options = {k: change.pop(k) for k in ("depth", "depth_scale") if k in change}
            arguments.update(change)
            with pytest.raises(error, match=match):
                acc.add_view_from_camera(**arguments, **options)
        with pytest.raises(ValueError, match="sampling"):
            acc.add_view_from_camera(
                points, K, view.world_to_camera, SIZE, view.features, sampling="x"
            )
        after = acc.means(np.float32)
        assert acc.num_views == 1
        np.testing.assert_array_equal(after.features, before.features)
        np.testing.assert_array_equal(after.counts, before.counts)

    def test_pickles_its_result_not_itself(self, scene):
        import pickle

        points, views = scene
        fused = fusion.fuse(points, views[:2])
        again = pickle.loads(pickle.dumps(fused))
        np.testing.assert_array_equal(again.features, fused.features)
        with pytest.raises(TypeError):
            pickle.dumps(fusion.FusionAccumulator(3, 2))
