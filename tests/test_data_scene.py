"""Scene validation and helpers."""

from __future__ import annotations

import numpy as np
import pytest

from ggsd import geom
from ggsd.data.scene import Scene, mesh_vertex_normals
from ggsd.errors import DataError, ShapeError
from ggsd.synthetic.rooms import generate_indoor_scene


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


def test_with_normals_estimates_oriented_normals_once() -> None:
    room = generate_indoor_scene(5, 5_000)
    s = Scene(room.points).with_normals(0.1)
    assert s.normals is not None and s.with_normals() is s
    # Oriented towards a point above the centroid (walls face inwards), not the canonical sign.
    oriented = geom.estimate_normals(room.points, radius=0.1, orient_towards=geom.ABOVE_CENTROID)
    np.testing.assert_array_equal(s.normals, oriented)
    assert not np.array_equal(s.normals, geom.estimate_normals(room.points, radius=0.1))
