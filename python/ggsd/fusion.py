"""Multi-view fusion of 2D teacher features onto 3D points (GGSD paper §3.1, OpenScene).

Each point is projected into every RGB-D frame (:func:`ggsd.geom.project_points`), kept where it
passes the occlusion test, and the teacher's per-pixel features are averaged over the views that
see it. The accumulation is streaming (a Rust ``FusionAccumulator``): memory is O(points ×
channels) whatever the number of views, and the GIL is released while a view is added.

Entry points:

* :func:`fuse` — over any iterable of :class:`View` (features + camera + optional depth); e.g.
  the six cameras of a nuScenes sample (no depth, no occlusion test).
* :func:`fuse_scene` — walks a scene's frames (every 20th for ScanNet), calls a
  :class:`FeatureExtractor` on each, and optionally writes the OpenScene fused-feature file
  (:func:`save_fused_features`).

Feature extractors receive the whole frame, so a teacher can use more than the colour image (the
synthetic teacher looks up rendered triangle ids). A real 2D model that maps an image to features
plugs in through :class:`ImageFeatureExtractor`::

    import torch
    from ggsd.fusion import ImageFeatureExtractor, fuse_scene

    lseg = load_my_lseg_model().eval()        # user-supplied; ggsd downloads no weights

    @torch.no_grad()
    def lseg_features(color):                 # (H, W, 3) uint8 → (512, h, w)
        image = torch.from_numpy(color).permute(2, 0, 1)[None].float() / 255
        return lseg(image)[0]

    extractor = ImageFeatureExtractor(lseg_features, channels=512)
    fused = fuse_scene(points, frames, extractor, "scene0000_00_0.pt")

Or precompute the maps once and read them with :class:`PrecomputedFeatures`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Optional, Protocol, Union

import numpy as np

from ggsd import _geom
from ggsd._types import PathLike
from ggsd._validate import (
    check_shape,
    float_array,
    int_array,
    non_negative,
    positive,
    positive_int,
    to_numpy,
)
from ggsd.errors import DataError, GeomError, ShapeError
from ggsd.geom.camera import (
    VIEW_WEIGHTINGS,
    PointBlocks,
    Projection,
    _projection_arguments,
    invert_pose,
    is_valid_pose,
    project_points,
    view_weights,
)
from ggsd.io import safe_load, torch_save

#: Frame step of OpenScene's ScanNet fusion (every 20th frame).
SCANNET_FRAME_STEP = 20
#: OpenScene's ScanNet border cut, pixels.
SCANNET_BORDER = 10


@dataclass(frozen=True)
class View:
    """One image's teacher features and the camera that took it.

    Attributes:
        features: (C, h, w) float per-pixel teacher features (NumPy or torch), covering the same
            field of view as ``image_size`` (``h, w`` may differ from it, e.g. LSeg's 240×320 on
            480×640 depth; pixels are mapped by their centres). A float32 map in channels-last
            memory (``output[0]`` of a model output in ``torch.channels_last`` format, or
            ``hwc.transpose(2, 0, 1)`` of an (h, w, C) array) is used without a copy and fuses
            faster: only its sampled pixels are read.
        intrinsics: (3, 3) K in pixels of ``image_size``, or ``(fx, fy, cx, cy)``.
        world_to_camera: (4, 4) affine world → camera matrix, metres.
        depth: optional (H, W) depth image (uint16 raw with ``depth_scale``, or float metres) for
            the occlusion test; ``None`` disables it (LiDAR datasets).
        image_size: ``(H, W)`` the projection uses; default ``depth.shape`` (required without
            depth).
    """

    features: Any
    intrinsics: Any
    world_to_camera: Any
    depth: Optional[Any] = None
    image_size: Optional[tuple[int, int]] = None


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class FusedFeatures:
    """Mean teacher features of the points seen by at least one view.

    A fusion result, or one fused-feature file read back
    (:func:`ggsd.data.openscene.read_fused_features`).

    Attributes:
        features: (M, C) float16 or float32 mean features of the seen points, ascending point
            order (OpenScene's ``feat``).
        feature_mask: (N,) bool, the points seen at least once, i.e. with a fused feature
            (OpenScene's ``mask_full``; ``Scene.feature_mask``); M of them.
        counts: (N,) int64, views that saw each point; None when read from a file (the format
            does not store them).
        num_views: views fused; None when read from a file.
        skipped: names of frames skipped because their pose was invalid (:func:`fuse_scene`).
        path: the file it was read from; None for a fusion result.
    """

    features: np.ndarray
    feature_mask: np.ndarray
    counts: Optional[np.ndarray] = None
    num_views: Optional[int] = None
    skipped: tuple[str, ...] = field(default=())
    path: Optional[Path] = None

    @property
    def num_points(self) -> int:
        """Number of points N of the cloud."""
        return int(self.feature_mask.shape[0])

    @property
    def channels(self) -> int:
        """Feature channels C."""
        return int(self.features.shape[1])

    def dense(self, fill: float = 0.0) -> np.ndarray:
        """(N, C) features of every point, ``fill`` for the unseen ones."""
        out = np.full((self.num_points, self.channels), fill, dtype=self.features.dtype)
        out[self.feature_mask] = self.features
        return out


#: Optional custom per-view point weighting: (projection, view) → (N,) non-negative weights.
Weighting = Callable[[Projection, View], Any]


def _feature_map(value: Any, channels: Optional[int]) -> np.ndarray:
    array = to_numpy(value)
    check_shape("features", array, (channels, None, None))
    if array.shape[1] == 0 or array.shape[2] == 0:
        raise ShapeError(f"features must be a non-empty (C, h, w) map, got {array.shape}")
    if array.dtype == np.float32 and array.transpose(1, 2, 0).flags.c_contiguous:
        # Channels-last memory ((h, w, C) row-major, torch.channels_last): kept as it is, no
        # copy; the fusion reads only the sampled pixels' values.
        return array
    # Finiteness is checked in Rust at the sampled pixels only (scanning every map here would
    # cost as much as the fusion itself; unsampled pixels do not affect the result).
    return float_array("features", array, array.shape, np.float32, finite=False)


def _native_map(features: np.ndarray) -> tuple[np.ndarray, bool]:
    """A :func:`_feature_map` result as the native methods take it.

    The C-contiguous (C, h, w) map, or the (h, w, C) array of a channels-last one, and whether
    it is channels-last.
    """
    if features.flags.c_contiguous:
        return features, False
    return features.transpose(1, 2, 0), True


def _out_dtype(dtype: Any) -> np.dtype:
    out = np.dtype(dtype)
    if out not in (np.dtype(np.float16), np.dtype(np.float32)):
        raise TypeError(f"dtype must be float16 or float32, got {out}")
    return out


class FusionAccumulator:
    """Streaming fusion state: per-point sums of teacher features and view counts (Rust).

    Memory is O(points × channels) whatever the number of views; :func:`fuse` is a loop over
    this class: :meth:`add_view` or :meth:`add_view_from_camera` per view, then :meth:`means`
    or :meth:`take_means`. Not picklable (it holds native state); its results are.

    Errors leave the accumulator unchanged, except a non-finite feature at a sampled pixel of a
    (C, h, w) map (channels-first memory): views are read and added in cache-sized tiles, so it
    is found once part of the view was added, and the accumulator then raises ``GeomError`` on
    any further use (create a new one). Channels-last maps are checked before anything is added.

    Args:
        num_points: N, the points of the cloud.
        channels: C, the teacher's feature width.

    Raises:
        MemoryError: the (N, C) float32 sums cannot be allocated.
    """

    def __init__(self, num_points: int, channels: int) -> None:
        self._native = _geom.FusionAccumulator(
            positive_int("num_points", num_points, minimum=0, maximum=2**62),
            positive_int("channels", channels),
        )

    @property
    def num_views(self) -> int:
        """Views added so far."""
        return int(self._native.num_views)

    def add_view(
        self,
        projection: Projection,
        features: Any,
        *,
        sampling: str = "nearest",
        weights: Optional[Any] = None,
    ) -> None:
        """Adds one view (the GIL is released while it runs).

        Args:
            projection: the view's :func:`ggsd.geom.project_points` result for the N points:
                the points where ``projection.visible`` is true are added at their
                ``projection.pixels``, which must lie inside ``projection.image_size``; the
                other points' pixels are ignored.
            features: (C, h, w) float features of the view, covering ``projection.image_size``'s
                field of view (same aspect ratio within 2%).
            sampling: ``"nearest"`` or ``"bilinear"`` (see :func:`fuse`).
            weights: optional (N,) non-negative weight of this view per point.

        Raises:
            ShapeError: wrong channels, aspect ratio or number of points.
            GeomError: a visible point's pixel outside the image, a non-finite feature at a
                sampled pixel, negative weights. The accumulator is unchanged after an error
                (a non-finite feature: see the class docs).
            TypeError: ``projection.visible`` is not a bool array.
        """
        if sampling not in ("nearest", "bilinear"):
            raise ValueError(f"sampling must be 'nearest' or 'bilinear', got {sampling!r}")
        n = int(self._native.num_points)
        pixels = int_array("projection.pixels", projection.pixels, (n, 2))
        visible = to_numpy(projection.visible)
        check_shape("projection.visible", visible, (n,))
        if visible.dtype != np.bool_:
            raise TypeError(f"projection.visible must be a bool array, got dtype {visible.dtype}")
        # The native call takes (-1, -1) as "not seen": that, and only that, for the points not
        # visible; a visible point's pixel is checked against the image there.
        pixels = np.where(visible[:, None], pixels, -1)
        w = None if weights is None else float_array("weights", weights, (n,))
        native, channels_last = _native_map(_feature_map(features, int(self._native.channels)))
        self._native.add_view(
            pixels,
            projection.image_size,
            native,
            bilinear=sampling == "bilinear",
            weights=w,
            channels_last=channels_last,
        )

    def add_view_from_camera(
        self,
        points: Any,
        intrinsics: Any,
        world_to_camera: Any,
        image_size: Any,
        features: Any,
        *,
        depth: Optional[Any] = None,
        depth_scale: float = 1000.0,
        relative_depth_tolerance: float = 0.25,
        absolute_depth_tolerance: float = 0.0,
        border: int = 0,
        sampling: str = "nearest",
    ) -> None:
        """Projects and adds one view in one native call (the GIL is released while it runs).

        The same result as :meth:`add_view` of :func:`ggsd.geom.project_points`'s projection with
        these arguments, without the (N, 2) pixels in between; no weights (the paper's mean).
        :func:`fuse` uses it when there is no ``weighting``.

        Args:
            points: (N, 3) float world coordinates of the accumulator's N points, metres, or
                the same points as :class:`ggsd.geom.PointBlocks` (built once for many views:
                the projection then skips the blocks outside the view; the same result).
            intrinsics: (3, 3) K in pixels of ``image_size``, or ``(fx, fy, cx, cy)``.
            world_to_camera: (4, 4) float affine world → camera matrix, metres.
            image_size: ``(height, width)`` of the projection, pixels.
            features: (C, h, w) float features of the view, covering ``image_size``'s field of
                view (same aspect ratio within 2%).
            depth: optional (height, width) depth image for the occlusion test (see
                :func:`ggsd.geom.project_points`, as the tolerances and ``border``).
            depth_scale: raw depth units per metre.
            relative_depth_tolerance: occlusion tolerance as a fraction of the image depth.
            absolute_depth_tolerance: occlusion tolerance in metres.
            border: pixels cut at each image edge.
            sampling: ``"nearest"`` or ``"bilinear"`` (see :func:`fuse`).

        Raises:
            ShapeError: wrong shapes, channels or aspect ratio.
            GeomError: bad camera or depth arguments, non-finite points, a non-finite feature
                at a sampled pixel. The accumulator is unchanged after an error (a non-finite
                feature: see the class docs).
        """
        if sampling not in ("nearest", "bilinear"):
            raise ValueError(f"sampling must be 'nearest' or 'bilinear', got {sampling!r}")
        n = int(self._native.num_points)
        native_points: Any
        if isinstance(points, PointBlocks):
            if points.num_points != n:
                raise ShapeError(
                    f"points must hold the accumulator's {n} points, got PointBlocks of "
                    f"{points.num_points}"
                )
            native_points = points._native
        else:
            # Finiteness is checked in Rust (once, with the projection).
            native_points = float_array("points", points, (n, 3), np.float64, finite=False)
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
        native, channels_last = _native_map(_feature_map(features, int(self._native.channels)))
        self._native.add_view_from_camera(
            native_points,
            *camera.positional,
            native,
            bilinear=sampling == "bilinear",
            channels_last=channels_last,
            **camera.options,
        )

    def means(self, dtype: Any = np.float16) -> FusedFeatures:
        """The mean features of the points seen so far and their feature mask; it goes on.

        Args:
            dtype: float16 (OpenScene's files; rounded in Rust, ties to even, exactly NumPy's
                ``astype`` of the float32 means) or float32.

        Raises:
            GeomError: no view was added; the accumulator is closed.
        """
        if _out_dtype(dtype) == np.float16:
            words, mask = self._native.means_f16()
            mean = self._halves(words, mask)
        else:
            mean, mask = self._native.means()
        return FusedFeatures(mean, mask, self._native.counts(), self.num_views)

    def take_means(self, dtype: Any = np.float16) -> FusedFeatures:
        """:meth:`means` written over the accumulator's own (N, C) float32 sums.

        Bitwise the same values, without new memory: faster for large scenes (a fresh result
        array costs more to fault in than computing the means), but the accumulator is used up:
        adding views or taking another result raises ``GeomError``. :func:`fuse` does this.

        Args:
            dtype: float16 or float32 (see :meth:`means`).

        Raises:
            GeomError: no view was added; the accumulator is closed (or was taken).
        """
        if _out_dtype(dtype) == np.float16:
            words, mask = self._native.take_means_f16()
            mean = self._halves(words, mask)
        else:
            mean, mask = self._native.take_means()
        return FusedFeatures(mean, mask, self._native.counts(), self.num_views)

    def _halves(self, words: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The (M, C) float16 view of the native packed half words (no copy)."""
        shape = (int(np.count_nonzero(mask)), int(self._native.channels))
        return words.view(np.float16)[: shape[0] * shape[1]].reshape(shape)


def fuse(
    points: Any,
    views: Iterable[View],
    *,
    channels: Optional[int] = None,
    depth_scale: float = 1000.0,
    relative_depth_tolerance: float = 0.25,
    absolute_depth_tolerance: float = 0.0,
    border: int = 0,
    sampling: str = "nearest",
    dtype: Any = np.float16,
    weighting: Union[str, Weighting, None] = None,
    normals: Optional[Any] = None,
) -> FusedFeatures:
    """Averages per-pixel features over the views that see each point (streaming).

    Each view is projected with :func:`ggsd.geom.project_points` (its depth, if any, gives the
    occlusion test) and its feature map is sampled at the visible points' pixels; the result is
    the plain mean over views, as the paper. Views are consumed one at a time, so ``views`` may be
    a generator that loads or computes each feature map on demand.

    Args:
        points: (N, 3) float world coordinates, metres.
        views: the views, any iterable (at least one).
        channels: feature channels C; default: those of the first view.
        depth_scale: raw depth units per metre (uint16 depth images).
        relative_depth_tolerance: occlusion tolerance as a fraction of the image depth.
        absolute_depth_tolerance: occlusion tolerance in metres, added to the relative one.
        border: pixels cut at each image edge (see :func:`ggsd.geom.project_points`).
        sampling: ``"nearest"`` (OpenScene; the feature pixel whose centre is nearest) or
            ``"bilinear"`` (between the four nearest centres, edges clamped).
        dtype: float16 (OpenScene's files) or float32 output.
        weighting: optional extra, off by default (``None``: the paper's plain mean). With
            per-view point weights ``w`` the result is the weighted mean ``Σ w·f / Σ w`` (a
            weight of 0 counts as not seen). Either a built-in weighting, one of
            :data:`ggsd.geom.VIEW_WEIGHTINGS` (see :func:`ggsd.geom.view_weights`):
            ``"viewing_angle"`` (``|cos|`` of the angle between the normal and the viewing ray;
            needs ``normals``), ``"inverse_distance"`` (1 / distance to the camera centre) or
            ``"viewing_angle_over_distance"`` (their product); or a function
            ``(projection, view) → (N,)`` of non-negative weights, e.g.
            ``lambda p, v: 1 / np.maximum(p.depth, 0.1)``.
        normals: (N, 3) float surface normals of the points (world frame, any length or
            sign), for the viewing-angle weightings; e.g. :func:`ggsd.geom.estimate_normals`.

    Returns:
        The fused features of the seen points, the feature mask, and per-point view counts.

    Raises:
        GeomError: no views, bad cameras or depth (see ``project_points``), negative weights, a
            non-finite feature at a pixel that a visible point samples.
        ShapeError: a feature map with the wrong number of channels or another aspect ratio
            than its image, a depth image of another size than ``image_size``.
    """
    array = float_array("points", points, (None, 3), np.float64)
    out_dtype = _out_dtype(dtype)
    # The scalar options are checked before the first view is read (a generator of views may be
    # expensive), with the messages of project_points.
    depth_scale = positive("depth_scale", depth_scale)
    relative_depth_tolerance = non_negative("relative_depth_tolerance", relative_depth_tolerance)
    absolute_depth_tolerance = non_negative("absolute_depth_tolerance", absolute_depth_tolerance)
    border = positive_int("border", border, minimum=0)
    if sampling not in ("nearest", "bilinear"):
        raise ValueError(f"sampling must be 'nearest' or 'bilinear', got {sampling!r}")
    if channels is not None:
        channels = positive_int("channels", channels)
    if isinstance(weighting, str):
        if weighting not in VIEW_WEIGHTINGS:
            raise GeomError(f"weighting must be one of {list(VIEW_WEIGHTINGS)}, got {weighting!r}")
        if weighting != "inverse_distance" and normals is None:
            raise GeomError(f"weighting {weighting!r} needs normals, got None")
    elif weighting is not None and not callable(weighting):
        raise TypeError(
            f"weighting must be None, a name or a function, got {type(weighting).__name__}"
        )
    if normals is not None:
        normals = float_array("normals", normals, (array.shape[0], 3))
    accumulator: Optional[FusionAccumulator] = None
    blocks: Optional[PointBlocks] = None
    for index, view in enumerate(views):
        features = _feature_map(view.features, channels)
        if accumulator is None:
            channels = int(features.shape[0])
            accumulator = FusionAccumulator(array.shape[0], channels)
        size = view.image_size
        if size is None:
            if view.depth is None:
                raise GeomError(f"view {index} has neither depth nor image_size")
            size = tuple(to_numpy(view.depth).shape)
        if weighting is None:
            # The paper's plain mean: projection and accumulation in one native call. From the
            # second view on, the points are projected from blocks that cull what a view cannot
            # see (built once, ~10 ms for 200k points; the same result).
            if index == 1:
                blocks = PointBlocks(array)
            accumulator.add_view_from_camera(
                array if blocks is None else blocks,
                view.intrinsics,
                view.world_to_camera,
                size,
                features,
                depth=view.depth,
                depth_scale=depth_scale,
                relative_depth_tolerance=relative_depth_tolerance,
                absolute_depth_tolerance=absolute_depth_tolerance,
                border=border,
                sampling=sampling,
            )
            continue
        projection = project_points(
            array,
            view.intrinsics,
            view.world_to_camera,
            size,
            depth=view.depth,
            depth_scale=depth_scale,
            relative_depth_tolerance=relative_depth_tolerance,
            absolute_depth_tolerance=absolute_depth_tolerance,
            border=border,
        )
        weights = None
        if isinstance(weighting, str):
            weights = view_weights(
                array,
                view.intrinsics,
                view.world_to_camera,
                size,
                projection.visible,
                weighting=weighting,
                normals=normals,
            )
        elif weighting is not None:
            weights = weighting(projection, view)
        accumulator.add_view(projection, features, sampling=sampling, weights=weights)
    if accumulator is None:
        raise GeomError("views must contain at least one view, got none")
    return accumulator.take_means(out_dtype)


class FrameLike(Protocol):
    """What :func:`fuse_scene` needs of a frame.

    ScanNet readers and the synthetic generator provide it; :class:`Frame` is a ready-made one.

    Attributes:
        name: the frame's name, e.g. ``"120"`` (``PrecomputedFeatures`` reads ``<name>.npy``).
        color: (H, W, 3) uint8 RGB image.
        depth: (H', W') depth image (uint16 raw or float metres) or ``None`` (no occlusion test).
        camera_to_world: (4, 4) pose, metres (ScanNet's ``pose/<frame>.txt``).
        intrinsics: (3, 3) K in pixels of the depth image (of ``color`` without depth).
    """

    @property
    def name(self) -> str:
        """The frame's name."""
        ...

    @property
    def color(self) -> Any:
        """(H, W, 3) uint8 RGB image."""
        ...

    @property
    def depth(self) -> Optional[Any]:
        """(H', W') depth image or ``None``."""
        ...

    @property
    def camera_to_world(self) -> Any:
        """(4, 4) camera → world pose, metres."""
        ...

    @property
    def intrinsics(self) -> Any:
        """(3, 3) K of the depth image (of ``color`` without depth)."""
        ...


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class Frame:
    """One RGB-D frame, the concrete :class:`FrameLike` (``ggsd.data.scannet.iter_frames``).

    Attributes:
        name: frame id (file stem, e.g. ``"120"``).
        color: (H_c, W_c, 3) uint8 RGB, or None when not loaded (depth-only work).
        depth: (H, W) depth image (float32 metres, 0 = invalid, or uint16 raw), or None.
        camera_to_world: (4, 4) float64 pose, camera frame → world (x right, y down, z forward).
        intrinsics: (3, 3) float64 pinhole matrix in pixels of the depth image (of ``color``
            without depth).
    """

    name: str
    color: Optional[np.ndarray]
    depth: Optional[np.ndarray]
    camera_to_world: np.ndarray
    intrinsics: np.ndarray

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the depth image (of ``color`` without depth)."""
        image = self.depth if self.depth is not None else self.color
        if image is None:
            raise DataError(f"frame {self.name!r} has neither depth nor color")
        return (int(image.shape[0]), int(image.shape[1]))

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) float64 inverse of ``camera_to_world`` (:func:`ggsd.geom.invert_pose`)."""
        return invert_pose(self.camera_to_world)


class FeatureExtractor(Protocol):
    """A 2D teacher: a frame → its (C, h, w) per-pixel features.

    Attributes:
        channels: C, the feature width (512 for LSeg, 768 for OpenSeg).

    ``__call__(frame)`` returns a (C, h, w) float ``np.ndarray`` or ``torch.Tensor`` covering the
    frame's field of view (any resolution with the image's aspect ratio). It receives the whole
    :class:`FrameLike`, not only ``frame.color``, so teachers may use depth or rendered ids; wrap
    an image-only model with :class:`ImageFeatureExtractor`.
    """

    channels: int

    def __call__(self, frame: FrameLike) -> Any:
        """(C, h, w) float features of ``frame``."""
        ...


class ImageFeatureExtractor:
    """Adapts an image model ``(H, W, 3) uint8 → (C, h, w)`` to :class:`FeatureExtractor`.

    Args:
        model: a callable on the frame's colour image returning (C, h, w) features.
        channels: C.
    """

    def __init__(self, model: Callable[[np.ndarray], Any], channels: int) -> None:
        self.model = model
        self.channels = positive_int("channels", channels)

    def __call__(self, frame: FrameLike) -> Any:
        """The model's (C, h, w) features of ``frame.color``."""
        return self.model(np.asarray(frame.color))


class PrecomputedFeatures:
    """Feature maps computed beforehand, one file per frame.

    Files are ``<folder>/<frame.name>.npy`` or ``.pt`` (a (C, h, w) tensor, read with
    ``torch.load(weights_only=True)``).

    Args:
        folder: the directory of the maps.
        channels: C; default: read from the first map in the folder.

    Raises:
        DataError: the folder has no ``.npy``/``.pt`` map (when ``channels`` is not given), or a
            frame's map is missing or not a (C, h, w) array.
    """

    def __init__(self, folder: PathLike, channels: Optional[int] = None) -> None:
        self.folder = Path(folder)
        if channels is None:
            maps = sorted(self.folder.glob("*.npy")) + sorted(self.folder.glob("*.pt"))
            if not maps:
                raise DataError(f"no .npy or .pt feature maps in {self.folder}")
            channels = int(self._load(maps[0]).shape[0])
        self.channels = positive_int("channels", channels)

    @staticmethod
    def _load(path: Path) -> np.ndarray:
        try:
            if path.suffix == ".npy":
                array = np.load(path, allow_pickle=False)
            else:
                array = to_numpy(safe_load(path))
        except (OSError, ValueError, RuntimeError) as err:
            raise DataError(f"cannot read feature map {path}: {err}") from err
        if array.ndim != 3:
            raise DataError(f"feature map {path} must be (C, h, w), got shape {array.shape}")
        return array

    def __call__(self, frame: FrameLike) -> np.ndarray:
        """The stored (C, h, w) map of ``frame``."""
        for suffix in (".npy", ".pt"):
            path = self.folder / f"{frame.name}{suffix}"
            if path.exists():
                return self._load(path)
        raise DataError(f"no feature map for frame {frame.name!r} in {self.folder} (.npy or .pt)")


def write_fused_features(path: PathLike, features: Any, feature_mask: Any) -> Path:
    """Writes ``{"feat": float16 (M, C) tensor, "mask_full": bool (N,) tensor}`` atomically.

    OpenScene's fused-feature file (``feat`` rows for the true entries of ``mask_full``), with
    ggsd's checksum entry; :func:`ggsd.data.openscene.read_fused_features` reads it back.

    Args:
        path: the ``.pt`` file.
        features: (M, C) float features (NumPy or torch), stored as float16.
        feature_mask: (N,) bool, the points with a feature; M of them true.

    Raises:
        DataError: ``feature_mask`` not a bool (N,) array, or ``features`` not (M, C).
    """
    import torch

    feat = np.asarray(features.detach().cpu() if hasattr(features, "detach") else features)
    mask = np.asarray(
        feature_mask.detach().cpu() if hasattr(feature_mask, "detach") else feature_mask
    )
    if mask.ndim != 1 or mask.dtype != np.bool_:
        raise DataError(f"feature_mask must be a bool (N,) array, got {mask.dtype} {mask.shape}")
    if feat.ndim != 2 or feat.shape[0] != int(mask.sum()):
        raise DataError(
            f"features must have shape ({int(mask.sum())}, C) for this mask, got {feat.shape}"
        )
    # The extra checksum entry is ignored by OpenScene's loader, which reads the two keys.
    return torch_save(
        {
            "feat": torch.from_numpy(np.ascontiguousarray(feat, dtype=np.float16)),
            "mask_full": torch.from_numpy(np.ascontiguousarray(mask)),
        },
        path,
        checksum=True,
    )


def save_fused_features(path: PathLike, fused: FusedFeatures) -> Path:
    """Writes OpenScene's fused-feature file, atomically (temp file + ``os.replace``).

    The file is ``torch.save`` of ``{"feat": float16 tensor (M, C), "mask_full": bool tensor
    (N,)}``; it loads with ``torch.load(path, weights_only=True)``. The format is written in one
    place, :func:`write_fused_features` (read by :func:`ggsd.data.openscene.read_fused_features`).

    Returns:
        ``path`` as a :class:`Path`.
    """
    return write_fused_features(path, fused.features, fused.feature_mask)


def fuse_scene(
    points: Any,
    frames: Iterable[FrameLike],
    extractor: FeatureExtractor,
    output: Optional[PathLike] = None,
    *,
    frame_step: int = SCANNET_FRAME_STEP,
    depth_scale: float = 1000.0,
    relative_depth_tolerance: float = 0.25,
    absolute_depth_tolerance: float = 0.0,
    border: int = SCANNET_BORDER,
    sampling: str = "nearest",
    dtype: Any = np.float16,
    weighting: Union[str, Weighting, None] = None,
    normals: Optional[Any] = None,
) -> FusedFeatures:
    """Fuses a scene's teacher features over its frames (OpenScene's ScanNet recipe by default).

    Walks ``frames[::frame_step]`` (any iterable, consumed lazily: a generator such as
    :func:`ggsd.data.scannet.iter_frames` streams the frames without holding them all); frames
    whose pose is not finite/invertible (ScanNet marks lost tracking with ``-inf`` poses) are
    skipped and listed in ``skipped``. Each kept frame's features come from
    ``extractor(frame)``; they are projected at the depth image's resolution (the colour image's
    without depth) with ``frame.intrinsics``.

    Args:
        points: (N, 3) float world coordinates of the scene, metres.
        frames: the scene's frames in order (any iterable of :class:`FrameLike`).
        extractor: the 2D teacher (see :class:`FeatureExtractor`).
        output: optional path of the ``.pt`` file to write (:func:`save_fused_features`).
        frame_step: use every ``frame_step``-th frame (20 for ScanNet, as OpenScene).
        depth_scale: raw depth units per metre (ScanNet 1000, Matterport 4000).
        relative_depth_tolerance: occlusion tolerance as a fraction of the image depth (ScanNet
            0.25 as OpenScene's code, Matterport 0.02).
        absolute_depth_tolerance: occlusion tolerance in metres, added to the relative one.
        border: pixels cut at each image edge (OpenScene's 10).
        sampling: ``"nearest"`` or ``"bilinear"`` feature sampling (see :func:`fuse`).
        dtype: float16 (the file format's) or float32 features in the result.
        weighting: optional per-view point weighting (see :func:`fuse`); off by default.
        normals: (N, 3) normals of the points, for the viewing-angle weightings.

    Returns:
        The fused features (also written to ``output`` when given).

    Raises:
        GeomError: no frame with a valid pose, or bad inputs (see :func:`fuse`).
        DataError: a frame's feature map cannot be read.
    """
    step = positive_int("frame_step", frame_step)
    skipped: list[str] = []

    def views() -> Iterator[View]:
        for frame in itertools.islice(frames, 0, None, step):
            if not is_valid_pose(frame.camera_to_world):
                skipped.append(str(frame.name))
                continue
            depth = frame.depth
            size = tuple(to_numpy(depth if depth is not None else frame.color).shape[:2])
            yield View(
                features=extractor(frame),
                intrinsics=frame.intrinsics,
                world_to_camera=invert_pose(frame.camera_to_world),
                depth=depth,
                image_size=size,
            )

    fused = fuse(
        points,
        views(),
        channels=extractor.channels,
        depth_scale=depth_scale,
        relative_depth_tolerance=relative_depth_tolerance,
        absolute_depth_tolerance=absolute_depth_tolerance,
        border=border,
        sampling=sampling,
        dtype=dtype,
        weighting=weighting,
        normals=normals,
    )
    fused = FusedFeatures(
        fused.features, fused.feature_mask, fused.counts, fused.num_views, tuple(skipped)
    )
    if output is not None:
        save_fused_features(output, fused)
    return fused


__all__ = [
    "SCANNET_BORDER",
    "SCANNET_FRAME_STEP",
    "FeatureExtractor",
    "Frame",
    "FrameLike",
    "FusedFeatures",
    "FusionAccumulator",
    "ImageFeatureExtractor",
    "PrecomputedFeatures",
    "View",
    "fuse",
    "fuse_scene",
    "save_fused_features",
    "write_fused_features",
]
