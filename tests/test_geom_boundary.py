"""The validation every public geometry wrapper shares (``ggsd._validate``), tried as a user would.

Bools are not numbers, strings and None are a ``TypeError`` naming the argument, NaN/inf and
out-of-range values a ``GeomError`` naming it, ragged sequences a ``ShapeError`` that says so;
never NumPy's or ``float()``'s message, never a ``PanicException``.
"""

from __future__ import annotations

import numpy as np
import pytest

from ggsd import _validate, geom
from ggsd.errors import GeomError, ShapeError


@pytest.fixture
def cloud(rng):
    return rng.uniform(0, 1, (200, 3)).astype(np.float32)


class TestHelpers:
    def test_real_bounds_and_types(self):
        assert _validate.real("x", np.float32(0.5), low=0.0, high=1.0) == 0.5
        assert _validate.real("x", 3) == 3.0
        assert _validate.real("x", np.inf, low=0.0, low_open=True, infinite=True) == np.inf
        for value, message in [
            (0.0, r"x must be in \(0, 1\], got 0.0"),
            (1.5, r"x must be in \(0, 1\], got 1.5"),
            (np.nan, "x must be finite, got nan"),
            (np.inf, "x must be finite"),
        ]:
            with pytest.raises(GeomError, match=message):
                _validate.real("x", value, low=0.0, low_open=True, high=1.0)
        with pytest.raises(GeomError, match="x must be < 2, got 2"):
            _validate.real("x", 2, high=2.0, high_open=True)
        with pytest.raises(GeomError, match="x must be >= -1, got -2"):
            _validate.real("x", -2, low=-1.0)
        for value in (True, np.bool_(False), "1", None, [1.0], np.ones(1), 1j):
            with pytest.raises(TypeError, match="x must be a number"):
                _validate.real("x", value)

    def test_integer_boolean_and_tensor(self):
        assert _validate.integer("k", np.int16(3), minimum=0, maximum=5) == 3
        for value in (True, 3.0, "3", None):
            with pytest.raises(TypeError, match="k must be an int"):
                _validate.integer("k", value, minimum=0, maximum=5)
        with pytest.raises(GeomError, match=r"k must be in 0..5, got 6"):
            _validate.integer("k", 6, minimum=0, maximum=5)
        assert _validate.boolean("flag", np.bool_(True)) is True
        for value in (0, 1, "yes", None):
            with pytest.raises(TypeError, match="flag must be a bool"):
                _validate.boolean("flag", value)
        torch = pytest.importorskip("torch")
        _validate.check_finite_tensor("t", torch.ones(3))
        with pytest.raises(GeomError, match="t must be finite, found nan at flat index 4"):
            _validate.check_finite_tensor("t", torch.tensor([[0.0, 1, 2], [3, float("nan"), 5]]))
        with pytest.raises(GeomError, match="a must be finite, found inf at flat index 1"):
            _validate.check_finite_tensor("a", np.array([0.0, np.inf]))

    def test_arrays(self):
        with pytest.raises(ShapeError, match=r"p must be an \(N, 3\) array, got a ragged"):
            _validate.float_array("p", [[0, 0, 0], [0, 0]], (None, 3))
        with pytest.raises(ShapeError, match=r"i must be an \(N,\) array, got a ragged"):
            _validate.int_array("i", [0, [1, 2]], (None,))
        with pytest.raises(TypeError, match="p must be an"):
            _validate.float_array("p", np.array([None, None, None], dtype=object), (3,))


class TestSuperpointOptions:
    """Every scalar option of the superpoint routines: bools, strings, NaN/inf, ranges."""

    @pytest.mark.parametrize(
        ("name", "value", "error"),
        [
            ("voxel_size", True, TypeError),
            ("voxel_size", np.nan, GeomError),
            ("voxel_size", np.inf, GeomError),
            ("seed_spacing", "0.5", TypeError),
            ("seed_spacing", 0.0, GeomError),
            ("search_radius", None, TypeError),
            ("search_radius", -1.0, GeomError),
            ("w_color", True, TypeError),
            ("w_spatial", np.nan, GeomError),
            ("w_normal", -0.1, GeomError),
            ("normal_radius", False, TypeError),
            ("normal_radius", np.inf, GeomError),
            ("adjacency_radius", True, TypeError),
            ("adjacency_radius", 0.0, GeomError),
        ],
    )
    def test_vccs(self, cloud, name, value, error):
        with pytest.raises(error, match=name):
            geom.vccs(cloud, np.full_like(cloud, 0.5), **{name: value})

    def test_vccs_arrays(self, cloud):
        colors = np.full_like(cloud, 0.5)
        with pytest.raises(ShapeError, match=r"points must be an .* ragged"):
            geom.vccs([[0, 0, 0], [1, 1]], colors[:2])
        with pytest.raises(GeomError, match="points must not be empty"):
            geom.vccs(np.zeros((0, 3)), np.zeros((0, 3)))
        with pytest.raises(GeomError, match="colors must be finite"):
            geom.vccs(cloud, np.where(np.arange(len(cloud))[:, None] == 3, np.nan, colors))
        # A voxel far too small for the cloud is a GeomError, not a crash.
        with pytest.raises(GeomError, match="packable"):
            geom.vccs(cloud * 1e3, colors, voxel_size=1e-30)
        with pytest.raises(GeomError, match="search cells"):
            geom.vccs(cloud, colors, seed_spacing=1e-30)

    @pytest.mark.parametrize(
        ("kwargs", "error", "match"),
        [
            ({"threshold": True}, TypeError, "threshold must be a number"),
            ({"threshold": np.nan}, GeomError, "threshold must be finite"),
            ({"iterations": True}, TypeError, "iterations must be an int"),
            ({"iterations": 0}, GeomError, "iterations must be in"),
            ({"iterations": 10.0}, TypeError, "iterations"),
            ({"probability": True}, TypeError, "probability must be a number"),
            ({"probability": 0.0}, GeomError, r"probability must be in \(0, 1\]"),
            ({"probability": 1.5}, GeomError, r"probability must be in \(0, 1\]"),
            ({"seed": -1}, GeomError, "seed must be in"),
            ({"seed": 2**64}, GeomError, "seed must be in"),
            ({"seed": True}, TypeError, "seed must be an int"),
        ],
    )
    def test_ransac(self, cloud, kwargs, error, match):
        with pytest.raises(error, match=match):
            geom.ransac_plane(cloud, **kwargs)
        plane_args = {("plane_threshold" if k == "threshold" else k): v for k, v in kwargs.items()}
        with pytest.raises(error):
            geom.outdoor_superpoints(cloud, **plane_args)

    def test_ransac_points(self, cloud):
        with pytest.raises(GeomError, match="at least 3 rows"):
            geom.ransac_plane(cloud[:2])
        with pytest.raises(GeomError, match="points must be finite"):
            geom.ransac_plane(np.where(np.arange(200)[:, None] == 5, np.inf, cloud))

    def test_clusters_and_normals(self, cloud):
        for kwargs, error in [
            ({"radius": True}, TypeError),
            ({"radius": np.inf}, GeomError),
            ({"radius": 0.0}, GeomError),
            ({"min_size": True}, TypeError),
            ({"min_size": 0}, GeomError),
            ({"min_size": 2**31}, GeomError),
        ]:
            with pytest.raises(error, match=next(iter(kwargs))):
                geom.euclidean_clusters(cloud, **kwargs)
        assert geom.euclidean_clusters(np.zeros((0, 3))).shape == (0,)
        with pytest.raises(GeomError, match="search cells"):
            geom.euclidean_clusters(cloud * 1e3, radius=1e-30)
        with pytest.raises(TypeError, match="cluster_radius must be a number"):
            geom.outdoor_superpoints(cloud, cluster_radius=False)
        for kwargs, error in [
            ({"radius": True}, TypeError),
            ({"radius": np.nan}, GeomError),
            ({"radius": 0.1, "max_neighbors": True}, TypeError),
            ({"radius": 0.1, "max_neighbors": 2}, GeomError),
        ]:
            with pytest.raises(error, match=list(kwargs)[-1]):
                geom.estimate_normals(cloud, **kwargs)
        assert geom.estimate_normals(np.zeros((0, 3)), radius=0.1).shape == (0, 3)
        # A huge neighbour cap is only a cap (nothing is allocated for it).
        capped = geom.estimate_normals(cloud, radius=0.3, max_neighbors=2**31 - 1)
        np.testing.assert_allclose(np.linalg.norm(capped, axis=1), 1.0, rtol=1e-5)


class TestPointBlocks:
    def test_bad_points(self):
        with pytest.raises(GeomError, match="points must be finite"):
            geom.PointBlocks(np.full((3, 3), np.nan))
        with pytest.raises(ShapeError, match=r"points must be an .* ragged"):
            geom.PointBlocks([[0, 0, 0], [1]])
        assert geom.PointBlocks(np.zeros((0, 3))).num_blocks == 0
