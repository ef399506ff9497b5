"""Scene validation and helpers."""

from __future__ import annotations

import numpy as np
import pytest

from ggsd.data.scene import Scene, mesh_vertex_normals
from ggsd.errors import DataError, ShapeError


def test_coercion_and_fields(rng: np.random.Generator) -> None:
    s = Scene(rng.normal(size=(10, 3)), labels=np.arange(10, dtype=np.int32), name="a")
    assert s.points.dtype == np.float32 and s.labels.dtype == np.int64
    assert s.num_points == 10 and s.feature_dim is None


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"colors": np.zeros((9, 3))}, ShapeError, r"colors must have shape \(10, 3\)"),
        ({"normals": np.zeros((10, 2))}, ShapeError, "normals must have shape"),
        ({"labels": np.zeros(11, np.int64)}, ShapeError, r"labels must have shape \(10,\)"),
        ({"labels": np.zeros(10)}, TypeError, "labels must be an integer array"),
        ({"superpoint_ids": np.zeros(3, np.int64)}, ShapeError, "superpoint_ids"),
        ({"colors": np.full((10, 3), 2.0)}, DataError, r"colors must be in \[0, 1\]"),
        ({"features": np.zeros((2, 4))}, DataError, "given together"),
        (
            {"features": np.zeros((2, 4)), "feature_mask": np.ones(10, bool)},
            ShapeError,
            "one row per true feature_mask entry",
        ),
        ({"features": np.zeros((10, 4)), "feature_mask": np.ones(10)}, TypeError, "bool"),
    ],
)
def test_validation_errors(kwargs, error, message: str) -> None:
    with pytest.raises(error, match=message):
        Scene(np.zeros((10, 3)), **kwargs)


def test_points_validation() -> None:
    with pytest.raises(ShapeError, match="points"):
        Scene(np.zeros((10, 2)))
    bad = np.zeros((4, 3))
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="points must be finite"):
        Scene(bad)


def test_select_keeps_features_aligned(rng: np.random.Generator) -> None:
    n = 50
    mask = rng.random(n) < 0.5
    dense = rng.normal(size=(n, 3)).astype(np.float32)
    s = Scene(
        rng.normal(size=(n, 3)),
        features=dense[mask],
        feature_mask=mask,
        superpoint_ids=np.arange(n),
        labels=np.arange(n),
    )
    np.testing.assert_array_equal(s.dense_features()[mask], dense[mask])
    idx = rng.permutation(n)[:20]
    sub = s.select(idx)
    np.testing.assert_array_equal(sub.labels, idx)
    np.testing.assert_array_equal(sub.feature_mask, mask[idx])
    np.testing.assert_array_equal(sub.features, dense[idx][mask[idx]])
    keep = rng.random(n) < 0.3
    np.testing.assert_array_equal(s.select(keep).superpoint_ids, np.flatnonzero(keep))
    with pytest.raises(DataError, match="index"):
        s.select(np.array([n]))


def test_mesh_vertex_normals() -> None:
    # A unit square in z = 0 (counter-clockwise from above) plus a tilted triangle.
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 5, 5]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    n = mesh_vertex_normals(v, f)
    np.testing.assert_allclose(n[:4], np.tile([0, 0, 1], (4, 1)), atol=1e-7)
    np.testing.assert_allclose(n[4], [0, 0, 1])  # unreferenced vertex
    with pytest.raises(DataError, match="faces index"):
        mesh_vertex_normals(v, np.array([[0, 1, 7]]))


def test_estimate_normals_plane_and_sphere(rng: np.random.Generator) -> None:
    from ggsd.data.scene import estimate_normals

    plane = np.c_[rng.uniform(0, 2, (4000, 2)), np.zeros(4000)]
    n = estimate_normals(plane, 0.1)
    np.testing.assert_allclose(n, np.tile([0, 0, 1], (4000, 1)), atol=1e-6)  # faces +z (up)
    # A 1 m sphere seen from its centre: the analytic normal is -p / |p|.
    d = rng.normal(size=(20000, 3))
    sphere = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = estimate_normals(sphere, 0.08, viewpoint=np.zeros(3))
    cos = (n * -sphere).sum(1)
    assert np.quantile(cos, 0.01) > 0.99
    with pytest.raises(ValueError, match="radius"):
        estimate_normals(plane, 0)
    assert estimate_normals(np.zeros((0, 3))).shape == (0, 3)
    s = Scene(plane).with_normals(0.1)
    assert s.normals is not None and s.with_normals() is s


def test_estimate_normals_agree_with_open3d(o3d) -> None:
    from ggsd.data.scene import estimate_normals
    from ggsd.synthetic.rooms import generate_indoor_scene

    s = generate_indoor_scene(5, 30_000)
    ours = estimate_normals(s.points, 0.1)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s.points.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.15, max_nn=30))
    theirs = np.asarray(pc.normals)
    # Unsigned agreement with Open3D and with the mesh's true normals on most points (edges of
    # objects differ by construction: both methods smooth across them).
    assert np.mean(np.abs((ours * theirs).sum(1)) > 0.9) > 0.8
    assert np.mean(np.abs((ours * s.normals).sum(1)) > 0.9) > 0.8
