"""The :class:`Scene` record that every stage after reading consumes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ggsd import geom
from ggsd._validate import check_shape, float_array, int_array, to_numpy
from ggsd.errors import DataError, ShapeError


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class Scene:
    """One point cloud with everything known about its points.

    Arrays are validated and coerced once, on construction (``points`` → float32, ``labels`` /
    ``superpoint_ids`` → int64, ``feature_mask`` → bool); a wrong shape raises
    :class:`ShapeError` naming the field, inconsistent content :class:`DataError`.

    Attributes:
        points: (N, 3) float32 coordinates, metres, world frame of the scan.
        colors: (N, 3) float32 RGB in [0, 1], or None (e.g. nuScenes LiDAR).
        normals: (N, 3) float32 unit normals, or None.
        labels: (N,) int64 class index per point in the label set of the dataset, 255 = ignore,
            or None.
        features: (M, C) float16/float32 fused 2D features of the points where ``feature_mask``
            is true, in ascending point order (the OpenScene layout), or None.
        feature_mask: (N,) bool, which points have a row in ``features`` (exactly M true), or None.
        superpoint_ids: (N,) int64 superpoint id per point (0..S-1; −1 = none), or None.
        name: scene name, e.g. ``"scene0000_00"``.
    """

    points: np.ndarray
    colors: Optional[np.ndarray] = None
    normals: Optional[np.ndarray] = None
    labels: Optional[np.ndarray] = None
    features: Optional[np.ndarray] = None
    feature_mask: Optional[np.ndarray] = None
    superpoint_ids: Optional[np.ndarray] = None
    name: str = "scene"

    def __post_init__(self) -> None:
        points = float_array("points", self.points, (None, 3))
        n = points.shape[0]
        set_ = object.__setattr__  # frozen: coerce once here
        set_(self, "points", points)
        if self.colors is not None:
            colors = float_array("colors", self.colors, (n, 3))
            if colors.size and (colors.min() < 0.0 or colors.max() > 1.0):
                raise DataError(
                    f"scene {self.name}: colors must be in [0, 1], got "
                    f"{colors.min():.3g}..{colors.max():.3g}"
                )
            set_(self, "colors", colors)
        if self.normals is not None:
            set_(self, "normals", float_array("normals", self.normals, (n, 3)))
        if self.labels is not None:
            set_(self, "labels", int_array("labels", self.labels, (n,)))
        if self.superpoint_ids is not None:
            set_(self, "superpoint_ids", int_array("superpoint_ids", self.superpoint_ids, (n,)))
        if (self.features is None) != (self.feature_mask is None):
            raise DataError(f"scene {self.name}: features and feature_mask must be given together")
        if self.features is not None and self.feature_mask is not None:
            mask = to_numpy(self.feature_mask)
            check_shape("feature_mask", mask, (n,))
            if mask.dtype != np.bool_:
                raise TypeError(f"feature_mask must be a bool array, got dtype {mask.dtype}")
            features = to_numpy(self.features)
            check_shape("features", features, (None, None))
            if features.dtype not in (np.float16, np.float32):
                features = float_array("features", features, features.shape, np.float32)
            m = int(mask.sum())
            if features.shape[0] != m:
                raise ShapeError(
                    f"features must have one row per true feature_mask entry ({m}), "
                    f"got {features.shape[0]} rows"
                )
            set_(self, "feature_mask", np.ascontiguousarray(mask))
            set_(self, "features", np.ascontiguousarray(features))

    @property
    def num_points(self) -> int:
        """N, the number of points."""
        return int(self.points.shape[0])

    @property
    def feature_dim(self) -> Optional[int]:
        """C, the feature width, or None without features."""
        return None if self.features is None else int(self.features.shape[1])

    def with_normals(self, radius: float = 0.05) -> Scene:
        """This scene if it has normals, else a copy with estimated ones.

        The normals are :func:`ggsd.geom.estimate_normals` within ``radius`` metres, oriented
        towards a point 10 m above the centroid (walls and floors face inwards, tops face up).
        """
        if self.normals is not None:
            return self
        normals = geom.estimate_normals(
            self.points, radius=radius, orient_towards=geom.ABOVE_CENTROID
        )
        return self.replace(normals=normals)

    def replace(self, **changes: Any) -> Scene:
        """A copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def dense_features(self, dtype: type = np.float32) -> np.ndarray:
        """(N, C) features with zero rows where ``feature_mask`` is false."""
        if self.features is None or self.feature_mask is None:
            raise DataError(f"scene {self.name} has no features")
        out: np.ndarray = np.zeros((self.num_points, self.features.shape[1]), dtype=dtype)
        out[self.feature_mask] = self.features
        return out

    def select(self, index: Any) -> Scene:
        """The sub-scene of the points ``index`` selects (bool (N,) mask or int indices).

        Features follow their points; superpoint ids are kept as they are (not renumbered).
        """
        idx = to_numpy(index)
        if idx.dtype == np.bool_:
            check_shape("index", idx, (self.num_points,))
            idx = np.flatnonzero(idx)
        else:
            idx = int_array("index", idx, (None,))
            if idx.size and (idx.min() < 0 or idx.max() >= self.num_points):
                raise DataError(f"index must be in 0..{self.num_points - 1}")
        features = feature_mask = None
        if self.features is not None and self.feature_mask is not None:
            row = np.cumsum(self.feature_mask) - 1  # row of each masked point in `features`
            feature_mask = self.feature_mask[idx]
            features = self.features[row[idx][feature_mask]]
        return Scene(
            self.points[idx],
            None if self.colors is None else self.colors[idx],
            None if self.normals is None else self.normals[idx],
            None if self.labels is None else self.labels[idx],
            features,
            feature_mask,
            None if self.superpoint_ids is None else self.superpoint_ids[idx],
            self.name,
        )


def mesh_vertex_normals(vertices: Any, faces: Any) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh.

    Args:
        vertices: (V, 3) float vertex positions, metres.
        faces: (F, 3) integer vertex indices per triangle (counter-clockwise = outward).

    Returns:
        (V, 3) float32 unit normals; vertices on no (non-degenerate) face get (0, 0, 1).
    """
    v = float_array("vertices", vertices, (None, 3), np.float64)
    f = int_array("faces", faces, (None, 3))
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise DataError(f"faces index vertices 0..{v.shape[0] - 1}, found {f.min()}..{f.max()}")
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2·area
    acc = np.zeros_like(v)
    for corner in range(3):
        np.add.at(acc, f[:, corner], face_n)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    out = np.where(norm > 0, acc / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))
    return out.astype(np.float32)


__all__ = ["Scene", "mesh_vertex_normals"]
