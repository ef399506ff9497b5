"""Pinhole cameras: occlusion-tested projection of points to pixels; mesh rendering, ray casting.

Conventions (``DESIGN.md``): ``intrinsics`` K is 3×3 ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in
pixels (or the four numbers ``(fx, fy, cx, cy)``); ``world_to_camera`` is a 4×4 affine matrix (the
camera looks down +Z, +X right, +Y down; ScanNet stores the inverse, ``camera_to_world``:
use :func:`invert_pose`); ``image_size`` is ``(height, width)``; ``pixels`` are ``(row, col)``.
A point at camera coordinates ``(x, y, z)`` has continuous pixel ``u = (fx·x + s·y)/z + cx``
(column), ``v = fy·y/z + cy`` (row) and lands on ``(round(v), round(u))``, rounding half to even
(NumPy's ``np.round``, as OpenScene). Pixel centres are at integer coordinates. Projection is
computed in float64, so its pixels and its depth test equal a float64 NumPy implementation of these
formulas exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ggsd import _geom
from ggsd._validate import (
    check_shape,
    float_array,
    int_array,
    non_negative,
    positive,
    positive_int,
    real,
    to_numpy,
)
from ggsd.errors import GeomError, ShapeError

#: ScanNet's default colour/depth intrinsics (fx = fy = 577.87, cx = 319.5, cy = 239.5) belong to
#: this image size (height, width); scale them with :func:`scale_intrinsics`.
SCANNET_INTRINSICS_SIZE: tuple[int, int] = (480, 640)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (pixels).

    Raises:
        TypeError: a value that is not a number (bools included). GeomError: ``fx``/``fy`` ≤ 0,
            or a non-finite value.
    """
    return np.array(
        [
            [positive("fx", fx), 0.0, real("cx", cx)],
            [0.0, positive("fy", fy), real("cy", cy)],
            [0, 0, 1],
        ],
        dtype=np.float64,
    )


def _intrinsics(value: Any) -> np.ndarray:
    """(3, 3) float64 from a 3×3 matrix or ``(fx, fy, cx, cy)``; zero focal lengths rejected."""
    array = to_numpy(value)
    if array.shape == (4,):
        fx, fy, cx, cy = float_array("intrinsics", array, (4,), np.float64)
        return intrinsics_matrix(fx, fy, cx, cy)
    matrix = float_array("intrinsics", array, (3, 3), np.float64)
    if not (matrix[0, 0] > 0 and matrix[1, 1] > 0):
        raise GeomError(
            f"intrinsics focal lengths fx, fy must be > 0, got {matrix[0, 0]}, {matrix[1, 1]}"
        )
    return matrix


def _pose(name: str, value: Any) -> np.ndarray:
    return float_array(name, value, (4, 4), np.float64)


def _image_size(value: Any) -> tuple[int, int]:
    try:
        height, width = value
    except (TypeError, ValueError):
        raise TypeError(f"image_size must be (height, width), got {value!r}") from None
    return positive_int("image_size height", height), positive_int("image_size width", width)


def scale_intrinsics(intrinsics: Any, from_size: Any, to_size: Any) -> np.ndarray:
    """Intrinsics of the same camera on a resized image.

    Pixel centres are kept aligned: ``fx' = fx·W'/W``, ``cx' = (cx + 0.5)·W'/W − 0.5`` (and likewise
    for rows). For ScanNet's centred principal point (319.5 at width 640) this equals OpenScene's
    ``cx·(W' − 1)/(W − 1)`` (159.5 at width 320).

    Args:
        intrinsics: (3, 3) K, or ``(fx, fy, cx, cy)``, for images of ``from_size``.
        from_size: ``(height, width)`` the intrinsics belong to.
        to_size: ``(height, width)`` of the resized image.

    Returns:
        (3, 3) float64 K for ``to_size``.
    """
    k = _intrinsics(intrinsics).copy()
    (h0, w0), (h1, w1) = _image_size(from_size), _image_size(to_size)
    sx, sy = w1 / w0, h1 / h0
    k[0, 0] *= sx
    k[0, 1] *= sx
    k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
    k[1, 1] *= sy
    k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return k


def invert_pose(pose: Any) -> np.ndarray:
    """The inverse of a 4×4 affine pose, e.g. a camera-to-world pose into world-to-camera.

    Args:
        pose: (4, 4) float affine matrix (last row ``[0, 0, 0, 1]``), e.g. a ScanNet
            ``pose/<frame>.txt`` camera-to-world in metres.

    Returns:
        (4, 4) float64 inverse, computed as ``[A⁻¹ | −A⁻¹t]``.

    Raises:
        GeomError: non-finite entries (ScanNet marks invalid poses with ``-inf``), a last row other
            than ``[0, 0, 0, 1]``, or a singular 3×3 part.
        ShapeError: not (4, 4).
    """
    m = _pose("pose", pose)
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise GeomError(f"pose must be affine with last row [0, 0, 0, 1], got {m[3].tolist()}")
    a = m[:3, :3]
    norms = float(np.prod(np.linalg.norm(a, axis=1)))
    det = float(np.linalg.det(a))
    if not norms > 0 or abs(det) / norms < 1e-9:
        raise GeomError(f"pose must be invertible, its 3×3 part has determinant {det}")
    inverse = np.eye(4)
    inverse[:3, :3] = np.linalg.inv(a)
    inverse[:3, 3] = -inverse[:3, :3] @ m[:3, 3]
    return inverse


def is_valid_pose(pose: Any) -> bool:
    """Whether a (4, 4) pose is finite, affine and invertible (ScanNet has ``-inf`` poses)."""
    try:
        invert_pose(pose)
    except (GeomError, ShapeError, TypeError):
        return False
    return True


def resize_depth(depth: Any, image_size: Any) -> np.ndarray:
    """Nearest-neighbour resize of a depth image.

    Never bilinear: blending depths across an occlusion edge invents surfaces that are not there
    (a known flaw of the baseline).

    Args:
        depth: (H, W) depth image of any dtype (0 = invalid is preserved).
        image_size: ``(height, width)`` of the output.

    Returns:
        (height, width) array of ``depth``'s dtype; output pixel ``(r, c)`` takes the input pixel
        whose centre is nearest, ``floor((r + 0.5)·H/height)``.
    """
    array = to_numpy(depth)
    check_shape("depth", array, (None, None))
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise ShapeError(f"depth must be a non-empty (H, W) image, got {array.shape}")
    height, width = _image_size(image_size)
    rows = np.minimum(
        ((np.arange(height) + 0.5) * array.shape[0] / height).astype(np.int64), array.shape[0] - 1
    )
    cols = np.minimum(
        ((np.arange(width) + 0.5) * array.shape[1] / width).astype(np.int64), array.shape[1] - 1
    )
    return np.ascontiguousarray(array[rows[:, None], cols[None, :]])


def _depth(depth: Any, image_size: tuple[int, int]) -> np.ndarray:
    """uint16 raw depth or float32 metres, shape ``image_size``."""
    array = to_numpy(depth)
    if array.shape != image_size:
        raise ShapeError(
            f"depth must have shape image_size = {image_size} (resize it with "
            f"ggsd.geom.resize_depth), got {tuple(array.shape)}"
        )
    if array.dtype == np.uint16:
        return np.ascontiguousarray(array)
    if np.issubdtype(array.dtype, np.integer) and array.dtype != np.bool_:
        return int_array("depth", array, image_size, np.uint16)
    # Float depth in metres, 0 = no depth: negative and non-finite pixels are refused in Rust
    # (naming the first, as (row, col)), in the pass that reads the image anyway.
    return float_array("depth", array, image_size, np.float32, finite=False)


@dataclass(frozen=True)
class Projection:
    """Where points land in one image.

    Attributes:
        pixels: (N, 2) int64 ``(row, col)`` of each visible point's pixel; ``(-1, -1)`` elsewhere.
        visible: (N,) bool, in front of the camera (z > 0), inside the image minus ``border``
            and, with a depth image, passing the occlusion test.
        depth: (N,) float32 camera z of every point in metres (≤ 0 behind the camera).
        image_size: ``(height, width)`` the pixels index.
    """

    pixels: np.ndarray
    visible: np.ndarray
    depth: np.ndarray
    image_size: tuple[int, int]

    @property
    def num_visible(self) -> int:
        """Number of visible points."""
        return int(np.count_nonzero(self.visible))


def project_points(
    points: Any,
    intrinsics: Any,
    world_to_camera: Any,
    image_size: Any,
    *,
    depth: Optional[Any] = None,
    depth_scale: float = 1000.0,
    relative_depth_tolerance: float = 0.25,
    absolute_depth_tolerance: float = 0.0,
    border: int = 0,
) -> Projection:
    """Projects world points into an image, with OpenScene's occlusion test.

    A point is visible when its camera z > 0, its rounded pixel lies inside the image minus
    ``border`` pixels on each side, and, with ``depth``, the depth image ``D`` at that pixel is
    valid (non-zero, finite) and
    ``|z − D| ≤ relative_depth_tolerance·D + absolute_depth_tolerance``.

    Args:
        points: (N, 3) float world coordinates, metres.
        intrinsics: (3, 3) K in pixels of ``image_size``, or ``(fx, fy, cx, cy)``.
        world_to_camera: (4, 4) float affine world → camera matrix (metres).
        image_size: ``(height, width)`` in pixels: the depth image's size when ``depth`` is given.
        depth: optional (height, width) depth image: uint16 (or other integer) raw values with
            ``depth_scale`` units per metre, or float metres (finite, ≥ 0); 0 = no depth (map
            a dataset's NaN holes to 0 first). Without it there is no occlusion test (nuScenes
            LiDAR).
        depth_scale: raw depth units per metre (ScanNet 1000, Matterport 4000).
        relative_depth_tolerance: allowed ``|z − D|`` as a fraction of ``D``: 0.25 is OpenScene's
            ScanNet code (the paper's supplement says 0.2), 0.02 its Matterport setting.
        absolute_depth_tolerance: allowed ``|z − D|`` in metres, added to the relative one
            (``relative_depth_tolerance=0`` gives a purely absolute test).
        border: pixels cut at each image edge (OpenScene cuts 10).

    Returns:
        The pixels and visibility of every point.

    Raises:
        ShapeError: wrong array shapes, or a depth image not of ``image_size``.
        GeomError: non-finite points or pose, a zero/negative focal length, a singular pose,
            negative tolerances, ``depth_scale`` ≤ 0, a negative or non-finite depth pixel.
        TypeError: non-numeric dtypes or options (bools included).
    """
    array = float_array("points", points, (None, 3), np.float64)
    camera = _projection_arguments(
        intrinsics,
        world_to_camera,
        image_size,
        depth,
        depth_scale,
        relative_depth_tolerance,
        absolute_depth_tolerance,
        border,
    )
    pixels, visible, z = _geom.project_points(array, *camera.positional, **camera.options)
    return Projection(pixels, visible, z, camera.image_size)


@dataclass(frozen=True)
class VisibleProjection:
    """The visible points of one view only (:func:`project_visible_points`).

    Attributes:
        indices: (V,) int64 ascending indices of the visible points into the projected cloud.
        pixels: (V, 2) int32 ``(row, col)`` of each visible point's pixel.
        image_size: ``(height, width)`` the pixels index.
    """

    indices: np.ndarray
    pixels: np.ndarray
    image_size: tuple[int, int]

    @property
    def num_visible(self) -> int:
        """Number of visible points V."""
        return int(self.indices.shape[0])


def project_visible_points(
    points: Any,
    intrinsics: Any,
    world_to_camera: Any,
    image_size: Any,
    *,
    depth: Optional[Any] = None,
    depth_scale: float = 1000.0,
    relative_depth_tolerance: float = 0.25,
    absolute_depth_tolerance: float = 0.0,
    border: int = 0,
) -> VisibleProjection:
    """:func:`project_points` reduced to the visible points: their indices and int32 pixels.

    The same points and pixels as ``project_points(...)``'s ``visible`` and ``pixels`` (``indices
    == np.flatnonzero(visible)``, ``pixels == full.pixels[indices]``), without its (N, 2) int64
    pixels, (N,) mask and depths: for callers that project one cloud into many views, one view
    at a time, and keep only what each view sees. Arguments, visibility rule and errors are those
    of :func:`project_points`.

    Returns:
        The visible points' indices (ascending) and pixels.
    """
    # Finiteness is checked in the core's projection pass (its error names the first bad value).
    array = float_array("points", points, (None, 3), np.float64, finite=False)
    camera = _projection_arguments(
        intrinsics,
        world_to_camera,
        image_size,
        depth,
        depth_scale,
        relative_depth_tolerance,
        absolute_depth_tolerance,
        border,
    )
    indices, pixels = _geom.project_visible_points(array, *camera.positional, **camera.options)
    return VisibleProjection(indices, pixels, camera.image_size)


@dataclass(frozen=True)
class _ProjectionArguments:
    """The checked camera arguments of the native projections.

    For ``_geom.project_points`` and ``FusionAccumulator.add_view_from_camera``:
    ``(intrinsics, world_to_camera, image_size)`` positional, the rest keyword-only.
    """

    positional: tuple[np.ndarray, np.ndarray, tuple[int, int]]
    options: dict[str, Any]

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)``."""
        return self.positional[2]


def _projection_arguments(
    intrinsics: Any,
    world_to_camera: Any,
    image_size: Any,
    depth: Optional[Any],
    depth_scale: float,
    relative_depth_tolerance: float,
    absolute_depth_tolerance: float,
    border: int,
) -> _ProjectionArguments:
    """Checks and coerces :func:`project_points`'s camera arguments."""
    size = _image_size(image_size)
    return _ProjectionArguments(
        (_intrinsics(intrinsics), _pose("world_to_camera", world_to_camera), size),
        {
            "depth": None if depth is None else _depth(depth, size),
            "depth_scale": positive("depth_scale", depth_scale),
            "relative_depth_tolerance": non_negative(
                "relative_depth_tolerance", relative_depth_tolerance
            ),
            "absolute_depth_tolerance": non_negative(
                "absolute_depth_tolerance", absolute_depth_tolerance
            ),
            "border": positive_int("border", border, minimum=0),
        },
    )


#: The built-in view weightings (:func:`view_weights`, ``ggsd.fusion.fuse(weighting=...)``).
VIEW_WEIGHTINGS: tuple[str, ...] = (
    "viewing_angle",
    "inverse_distance",
    "viewing_angle_over_distance",
)


def view_weights(
    points: Any,
    intrinsics: Any,
    world_to_camera: Any,
    image_size: Any,
    visible: Any,
    *,
    weighting: str,
    normals: Optional[Any] = None,
) -> np.ndarray:
    """Per-point weights of one view for a weighted fusion (an extra; the paper averages).

    ``weighting`` is one of :data:`VIEW_WEIGHTINGS`:

    * ``"viewing_angle"``: ``|cos θ|``, θ the angle between the point's normal and the ray from
      the camera centre to the point (views facing the surface count more than grazing ones);
      normals need not be unit length nor oriented; a zero normal gives weight 1.
    * ``"inverse_distance"``: ``1 / max(d, 0.001)``, ``d`` the distance in metres from the camera
      centre to the point (near views count more).
    * ``"viewing_angle_over_distance"``: the product of both.

    Args:
        points: (N, 3) float world coordinates, metres.
        intrinsics: (3, 3) K in pixels of ``image_size``, or ``(fx, fy, cx, cy)``.
        world_to_camera: (4, 4) float affine world → camera matrix (metres).
        image_size: ``(height, width)`` of the view.
        visible: (N,) bool, the points the view sees (:attr:`Projection.visible`).
        weighting: the weighting's name.
        normals: (N, 3) float surface normals, world frame; required by the viewing-angle
            weightings.

    Returns:
        (N,) float32 weights ≥ 0, 0 where not ``visible`` (and where a view is exactly edge-on,
        which then counts as not seeing the point).

    Raises:
        GeomError: an unknown ``weighting``, missing or non-finite normals, non-finite points,
            bad cameras. ShapeError: shapes that do not match ``points``.
    """
    if weighting not in VIEW_WEIGHTINGS:
        raise GeomError(f"weighting must be one of {list(VIEW_WEIGHTINGS)}, got {weighting!r}")
    array = float_array("points", points, (None, 3), np.float64)
    n = array.shape[0]
    seen = to_numpy(visible)
    check_shape("visible", seen, (n,))
    if seen.dtype != np.bool_:
        raise TypeError(f"visible must be a bool array, got dtype {seen.dtype}")
    if weighting != "inverse_distance" and normals is None:
        raise GeomError(f"weighting {weighting!r} needs normals, got None")
    return _geom.view_weights(
        array,
        _intrinsics(intrinsics),
        _pose("world_to_camera", world_to_camera),
        _image_size(image_size),
        np.ascontiguousarray(seen),
        weighting=weighting,
        normals=None if normals is None else float_array("normals", normals, (n, 3)),
    )


@dataclass(frozen=True)
class DepthRender:
    """A depth image rendered from a mesh.

    Attributes:
        depth: (H, W) float32 camera z in metres of the nearest surface; 0 where nothing is hit.
        triangle_ids: (H, W) int64 row of the hit triangle in ``faces``; -1 where nothing is hit.
    """

    depth: np.ndarray
    triangle_ids: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool, pixels whose ray hit the mesh."""
        return self.triangle_ids >= 0


@dataclass(frozen=True)
class RayHits:
    """The first surface hit by each of N rays (:meth:`MeshRaycaster.cast_rays`).

    Attributes:
        distances: (N,) float32 time of impact ``t`` of the hit ``origin + t · direction``
            (metres for unit directions); ``inf`` where nothing is hit within ``max_distance``.
        triangle_ids: (N,) int64 row of the hit triangle in ``faces``; -1 where nothing is hit.
    """

    distances: np.ndarray
    triangle_ids: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(N,) bool, rays that hit the mesh."""
        return self.triangle_ids >= 0


class PointBlocks:
    """A point cloud regrouped into spatial blocks for frustum culling.

    Each view then projects only the blocks that can reach its image. Build it once per cloud
    and pass it as ``points`` to :meth:`ggsd.fusion.FusionAccumulator.add_view_from_camera` for
    every view: the result is exactly that of the plain array (a block is skipped only when its
    bounding box lies outside the view), and a view that sees a fifth of a room projects about a
    fifth of its points. :func:`ggsd.fusion.fuse` does this by itself. The points are copied
    (in Z-order, blocks of 256).

    Args:
        points: (N, 3) float world coordinates, metres.

    Raises:
        ShapeError: not (N, 3). GeomError: non-finite points.
    """

    def __init__(self, points: Any) -> None:
        array = float_array("points", points, (None, 3), np.float64, finite=False)
        self._native = _geom.PointBlocks(array)

    @property
    def num_points(self) -> int:
        """Number of points N."""
        return int(self._native.num_points)

    @property
    def num_blocks(self) -> int:
        """Number of blocks."""
        return int(self._native.num_blocks)


class MeshRaycaster:
    """A triangle mesh with its ray-casting BVH (parry3d), for many views or rays of one scene.

    :meth:`render_depth` renders a pinhole view; :meth:`cast_rays` casts arbitrary rays (a
    LiDAR sweep).

    Args:
        vertices: (V, 3) float vertex positions, world metres.
        faces: (F, 3) integer vertex indices, F ≥ 1 (triangles are two-sided).

    Raises:
        ShapeError: wrong shapes. GeomError: non-finite vertices or beyond ±1e18 (float32 ray
            casting squares coordinates), no faces, an index outside ``0..V-1``.
    """

    def __init__(self, vertices: Any, faces: Any) -> None:
        v = float_array("vertices", vertices, (None, 3), np.float32)
        f = int_array("faces", faces, (None, 3), np.int64)
        self._mesh = _geom.MeshRaycaster(v, f)

    @property
    def num_triangles(self) -> int:
        """Number of triangles F."""
        return int(self._mesh.num_triangles)

    def render_depth(self, intrinsics: Any, world_to_camera: Any, image_size: Any) -> DepthRender:
        """Renders one view: per pixel-centre ray, the nearest hit's camera z and triangle.

        Args:
            intrinsics: (3, 3) K in pixels of ``image_size``, or ``(fx, fy, cx, cy)``.
            world_to_camera: (4, 4) affine world → camera matrix.
            image_size: ``(height, width)`` of the rendered image.

        Returns:
            The depth image (float32 metres, 0 = miss) and the hit triangle ids (-1 = miss).
        """
        depth, ids = self._mesh.render_depth(
            _intrinsics(intrinsics),
            _pose("world_to_camera", world_to_camera),
            _image_size(image_size),
        )
        return DepthRender(depth, ids)

    def cast_rays(
        self, origins: Any, directions: Any, *, max_distance: float = float("inf")
    ) -> RayHits:
        """The first surface along each ray (rays in parallel, the GIL released).

        Args:
            origins: (N, 3) float ray origins, world metres, or one (3,) origin for every ray.
            directions: (N, 3) float non-zero ray directions, world frame, any finite length
                (normalised in float64 first; unit directions give distances in metres).
            max_distance: hits farther than this (in units of ``directions``) count as misses;
                ``inf`` = no limit.

        Returns:
            Per ray the time of impact (``inf`` = miss) and the hit triangle (-1 = miss).

        Raises:
            ShapeError: wrong shapes, or origins and directions of different N.
            GeomError: non-finite values, a zero direction, ``max_distance`` <= 0 or NaN, an
                origin coordinate beyond ±1e18 (float32 ray casting squares coordinates).
            TypeError: ``max_distance`` is not a number.
        """
        d = float_array("directions", directions, (None, 3), np.float32)
        o = to_numpy(origins)
        if o.ndim == 1:
            check_shape("origins", o, (3,))
            o = np.broadcast_to(o, d.shape)
        o = float_array("origins", o, (d.shape[0], 3), np.float32)
        limit = real("max_distance", max_distance, low=0.0, low_open=True, infinite=True)
        distances, ids = self._mesh.cast_rays(o, d, max_distance=limit)
        return RayHits(distances, ids)


def render_depth(
    vertices: Any, faces: Any, intrinsics: Any, world_to_camera: Any, image_size: Any
) -> DepthRender:
    """Renders the depth image of a triangle mesh by ray casting (rows in parallel).

    Builds the BVH on every call; to render several views of one mesh, use :class:`MeshRaycaster`.

    Args:
        vertices: (V, 3) float vertex positions, world metres.
        faces: (F, 3) integer vertex indices (F ≥ 1).
        intrinsics: (3, 3) K in pixels of ``image_size``, or ``(fx, fy, cx, cy)``.
        world_to_camera: (4, 4) affine world → camera matrix.
        image_size: ``(height, width)``.

    Returns:
        (H, W) float32 depth (metres, 0 = miss) and (H, W) int64 triangle ids (-1 = miss). The ray
        of pixel ``(r, c)`` passes through its centre, so a hit surface point projects back onto
        ``(r, c)`` with :func:`project_points`.
    """
    return MeshRaycaster(vertices, faces).render_depth(intrinsics, world_to_camera, image_size)


__all__ = [
    "SCANNET_INTRINSICS_SIZE",
    "VIEW_WEIGHTINGS",
    "DepthRender",
    "MeshRaycaster",
    "Projection",
    "RayHits",
    "intrinsics_matrix",
    "invert_pose",
    "is_valid_pose",
    "project_points",
    "render_depth",
    "resize_depth",
    "scale_intrinsics",
    "view_weights",
]
