"""Superpoints: VCCS supervoxels (indoor) and RANSAC plane + Euclidean clustering (outdoor).

GGSD averages 2D and 3D features within each superpoint (L_sp) and votes pseudo-labels within it
(paper, Sec. 3 and supplement), so every point gets a superpoint id: ids are int64 ``0..K-1``
(``-1`` only from :func:`euclidean_clusters` with ``min_size > 1``). All routines are
deterministic for the same input (and seed) and independent of ``GGSD_NUM_THREADS``.

Colours (``color_range``):

* ``"uint8"``: 0–255 (any integer or float dtype), divided by 255;
* ``"unit"``: floats in [0, 1] (ggsd's convention), used as they are;
* ``"signed"``: floats in [-1, 1] (OpenScene's ``.pth`` files store ``rgb / 127.5 - 1``),
  mapped by ``(c + 1) / 2``;
* ``"auto"`` (default): integer dtypes are ``"uint8"``; floats with a negative value and all values
  in [-1, 1] are ``"signed"``; floats all in [0, 1] are ``"unit"``; any other float range raises
  (pass ``"uint8"`` for float 0–255 colours). OpenScene colours that happen to be all ≥ 0 (a very
  bright scene) would read as ``"unit"``: pass ``color_range="signed"`` for such data.

Values outside the chosen range raise :class:`ggsd.errors.GeomError`; nothing is clipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ggsd import _geom
from ggsd._validate import float_array, non_negative, positive, positive_int, real, to_numpy
from ggsd.errors import GeomError

COLOR_RANGES = ("auto", "uint8", "unit", "signed")
_SEED_MAX = 2**64 - 1


def normalize_colors(colors: Any, num_points: int, color_range: str = "auto") -> np.ndarray:
    """Colours as (N, 3) float32 RGB in [0, 1]; see the module docstring for ``color_range``.

    Args:
        colors: (N, 3) RGB colours, integer or float dtype, in the range ``color_range`` names.
        num_points: N, the number of points the colours belong to.
        color_range: ``"auto"``, ``"uint8"``, ``"unit"`` or ``"signed"``.

    Returns:
        (N, 3) float32 in [0, 1].

    Raises:
        ShapeError: ``colors`` is not (N, 3).
        GeomError: values outside the range, non-finite values, or an ``"auto"`` range that
            cannot be told apart.
        ValueError: an unknown ``color_range``.
    """
    if color_range not in COLOR_RANGES:
        raise ValueError(f"color_range must be one of {COLOR_RANGES}, got {color_range!r}")
    raw = to_numpy(colors)
    is_integer = np.issubdtype(raw.dtype, np.integer) and raw.dtype != np.bool_
    array = float_array("colors", raw, (num_points, 3), np.float64)
    lo = float(array.min()) if array.size else 0.0
    hi = float(array.max()) if array.size else 0.0
    chosen = color_range
    if chosen == "auto":
        if is_integer:
            chosen = "uint8"
        elif lo >= 0.0 and hi <= 1.0:
            chosen = "unit"
        elif lo >= -1.0 and hi <= 1.0:
            chosen = "signed"
        else:
            raise GeomError(
                f"colors range {lo:g}..{hi:g} is neither [0, 1] nor [-1, 1]; pass "
                "color_range='uint8' for 0–255 colours (color_range='auto' does not guess)"
            )
    bounds = {"uint8": (0.0, 255.0), "unit": (0.0, 1.0), "signed": (-1.0, 1.0)}[chosen]
    if lo < bounds[0] or hi > bounds[1]:
        raise GeomError(
            f"colors must be in [{bounds[0]:g}, {bounds[1]:g}] for color_range={chosen!r}, "
            f"got {lo:g}..{hi:g}"
        )
    if chosen == "uint8":
        array = array / 255.0
    elif chosen == "signed":
        array = (array + 1.0) * 0.5
    return np.ascontiguousarray(np.clip(array, 0.0, 1.0), dtype=np.float32)


@dataclass(frozen=True)
class VccsParameters:
    """The parameters of :func:`supervoxels` (VCCS); the defaults are the paper's.

    :data:`VCCS_DEFAULTS` is the one place the defaults are written: the signatures of
    :func:`supervoxels` and :func:`vccs`, ``ggsd prepare``'s options and the synthetic datasets
    read them from it. ``dataclasses.asdict`` gives the keyword arguments of :func:`supervoxels`.

    Attributes:
        voxel_size: voxel edge, metres (paper: 0.02).
        seed_spacing: seed grid spacing, metres (paper: 0.5).
        search_radius: a supervoxel claims voxels only this close to its centroid, metres
            (paper: 0.5).
        w_color: colour weight (paper: 0.2, PCL's default).
        w_spatial: spatial weight (paper: 0.4).
        w_normal: normal weight (paper: 1.0).
        normal_radius: voxel-normal and attachment radius, metres, or None (PCL's 2-ring; see
            :func:`supervoxels`).
        adjacency_radius: centroid-link adjacency radius, metres, or None (26-neighbours).
    """

    voxel_size: float = 0.02
    seed_spacing: float = 0.5
    search_radius: float = 0.5
    w_color: float = 0.2
    w_spatial: float = 0.4
    w_normal: float = 1.0
    normal_radius: Optional[float] = None
    adjacency_radius: Optional[float] = None


@dataclass(frozen=True)
class OutdoorParameters:
    """The parameters of :func:`outdoor_superpoints`; the defaults are the supplement's.

    :data:`OUTDOOR_DEFAULTS` is the one place they are written (:func:`ransac_plane`,
    :func:`euclidean_clusters` and ``ggsd prepare`` read them from it).

    Attributes:
        plane_threshold: RANSAC inlier distance, metres (supplement: 0.2).
        cluster_radius: Euclidean linking distance, metres (supplement: 0.2).
        iterations: most RANSAC hypotheses.
        probability: RANSAC early-termination confidence (Open3D's default).
        seed: RANSAC seed.
    """

    plane_threshold: float = 0.2
    cluster_radius: float = 0.2
    iterations: int = 1000
    probability: float = 0.99999999
    seed: int = 0


#: The paper's VCCS parameters.
VCCS_DEFAULTS = VccsParameters()
#: The supplement's outdoor superpoint parameters.
OUTDOOR_DEFAULTS = OutdoorParameters()
_VCCS = VCCS_DEFAULTS
_OUTDOOR = OUTDOOR_DEFAULTS


def _points(value: Any) -> np.ndarray:
    return float_array("points", value, (None, 3), np.float32)


def _unit_normals(value: Any, num_points: int) -> np.ndarray:
    normals = float_array("normals", value, (num_points, 3), np.float64)
    norms = np.linalg.norm(normals, axis=1)
    if normals.size and norms.min() < 1e-6:
        bad = int(np.argmin(norms))
        raise GeomError(f"normals must be non-zero, row {bad} has length {norms[bad]:g}")
    return np.ascontiguousarray(normals / norms[:, None], dtype=np.float32)


#: ``orient_towards`` value that orients normals towards a point 10 m above the cloud's centroid.
ABOVE_CENTROID = "above_centroid"
#: How far above the centroid that point lies, metres: far enough that, in a room, walls and
#: floors face inwards and tops face up.
_ABOVE_CENTROID_HEIGHT = 10.0


def estimate_normals(
    points: Any,
    *,
    radius: float,
    max_neighbors: int = 30,
    orient_towards: Optional[Any] = None,
) -> np.ndarray:
    """Unit normals by PCA over each point's radius-limited nearest neighbours.

    Open3D's ``estimate_normals(KDTreeSearchParamHybrid(radius, max_nn))`` computed in Rust: the
    neighbourhood is the (at most ``max_neighbors``) nearest points strictly within ``radius``,
    the point itself included; the normal is the covariance eigenvector of the smallest
    eigenvalue. Without ``orient_towards`` the sign is canonical (the largest-magnitude
    component is positive), not oriented; with it, each normal is flipped to face the given
    point (Open3D's ``orient_normals_towards_camera_location``). Points with fewer than 3
    neighbours get (0, 0, 1), as in Open3D, and are oriented like the others.

    Args:
        points: (N, 3) float point coordinates, metres.
        radius: neighbourhood radius, metres, > 0 (~2–3× the point spacing).
        max_neighbors: at most this many nearest neighbours, ≥ 3.
        orient_towards: None (canonical sign); a (3,) float position, metres, same frame as
            ``points`` (e.g. the sensor) that every normal is flipped to face; or
            :data:`ABOVE_CENTROID` (``"above_centroid"``): the cloud's centroid + 10 m along +z.

    Returns:
        (N, 3) float32 unit normals (same frame as ``points``).

    Raises:
        ShapeError: ``points`` is not (N, 3) or ``orient_towards`` is not (3,).
        GeomError: NaN/inf, ``radius`` ≤ 0 or ``max_neighbors`` < 3.
        ValueError: an ``orient_towards`` string other than :data:`ABOVE_CENTROID`.
    """
    array = _points(points)
    r = positive("radius", radius)
    k = positive_int("max_neighbors", max_neighbors, minimum=3)
    if isinstance(orient_towards, str) and orient_towards != ABOVE_CENTROID:
        raise ValueError(
            f"orient_towards must be None, a (3,) point or {ABOVE_CENTROID!r}, "
            f"got {orient_towards!r}"
        )
    normals = _geom.estimate_normals(array, radius=r, max_neighbors=k)
    if orient_towards is None or array.shape[0] == 0:
        return normals
    p = float_array("points", points, (None, 3), np.float64)
    target = (
        p.mean(0) + np.array([0.0, 0.0, _ABOVE_CENTROID_HEIGHT])
        if isinstance(orient_towards, str)
        else float_array("orient_towards", orient_towards, (3,), np.float64)
    )
    flip = ((target - p) * normals).sum(1) < 0
    normals[flip] *= -1
    return normals


@dataclass(frozen=True)
class Supervoxels:
    """VCCS supervoxels of a point cloud and how they were made.

    Attributes:
        superpoint_ids: (N,) int64 supervoxel id per point, ``0..num_superpoints - 1``, numbered
            in the order of their first point; every point is labelled.
        num_superpoints: number of supervoxels K.
        num_voxels: occupied voxels at ``voxel_size``.
        num_seeds: seeds that passed the density filter.
        num_attached: voxels the expansion did not reach (isolated voxels, seedless fragments),
            labelled afterwards through the adjacency or by their nearest labelled voxel.
        iterations: expansion iterations that changed something.
        params: the parameters used (record them beside the ids).
    """

    superpoint_ids: np.ndarray
    num_superpoints: int
    num_voxels: int
    num_seeds: int
    num_attached: int
    iterations: int
    params: dict[str, Any]


def supervoxels(
    points: Any,
    colors: Any,
    normals: Optional[Any] = None,
    *,
    voxel_size: float = _VCCS.voxel_size,
    seed_spacing: float = _VCCS.seed_spacing,
    search_radius: float = _VCCS.search_radius,
    w_color: float = _VCCS.w_color,
    w_spatial: float = _VCCS.w_spatial,
    w_normal: float = _VCCS.w_normal,
    normal_radius: Optional[float] = _VCCS.normal_radius,
    adjacency_radius: Optional[float] = _VCCS.adjacency_radius,
    color_range: str = "auto",
) -> Supervoxels:
    """VCCS supervoxels (Papon et al. 2013) as PCL's ``SupervoxelClustering``, every point labelled.

    Steps (details in the Rust module ``vccs.rs``): voxelize at ``voxel_size``; voxel normals from
    ``normals`` (sign-aligned mean) or estimated (see below); 26-neighbour voxel adjacency (or
    centroid links within ``adjacency_radius``); one seed per occupied ``seed_spacing`` cell (the
    voxel nearest the cell's mean), kept when more than ``0.05·π(seed_spacing/2)²/voxel_size²``
    voxels lie within ``seed_spacing/2`` (PCL's rule; all candidates are kept when none passes);
    then at most ``⌊1.8·seed_spacing/voxel_size⌋ − 1`` iterations (PCL's depth) of
    flow-constrained expansion over the adjacency with centroid updates, by
    PCL's distance ``D = w_normal·(1 − |n·n_c|) + w_color·‖rgb − rgb_c‖ + w_spatial·‖xyz −
    xyz_c‖/seed_spacing`` (rgb in [0, 1]; the supplement's formula lost its exponents; this is
    what the PCL code the paper's recipe ran computes), within ``search_radius`` of the centroid.
    All voxels decide together from the previous iteration's labels (deterministic, parallel).
    Unlike PCL, which drops voxels without neighbours (and points with z == 0), every voxel ends
    labelled: unreached voxels are attached in rings over centroid links within
    ``normal_radius`` (default ``3 * voxel_size``; each joins the adjacent supervoxel with the
    smallest ``D``); fragments no link reaches join the supervoxel of the nearest labelled voxel.

    Normals, when ``normals`` is None, are estimated on the voxel centroids, not on the points,
    the way PCL's ``SupervoxelClustering`` does: each voxel's normal is the PCA normal
    (covariance eigenvector of the smallest eigenvalue, closed form, sign irrelevant) of its
    2-ring in the 26-neighbour voxel adjacency, i.e. the voxel, its occupied 26-neighbours and
    their 26-neighbours, counted with multiplicity as PCL collects them. This reuses the
    adjacency and needs no neighbour search. Voxels whose 2-ring defines no plane (isolated, or
    fewer than 3 or collinear voxels, common at 2 cm on sparse scans) take the PCA normal of
    the centroids within ``3 * voxel_size`` (at most 30, as :func:`estimate_normals`). With
    ``normal_radius`` given, every voxel takes the PCA normal of the centroids within it
    instead (slower; smoother for large radii). :func:`estimate_normals` is the separate
    per-point estimator and is not used here.

    Args:
        points: (N, 3) float point coordinates, metres (float32 precision: recentre
            georeferenced clouds).
        colors: (N, 3) RGB, in the range ``color_range`` names (see the module docstring).
        normals: optional (N, 3) point normals (any sign, non-zero; normalised here).
        voxel_size: voxel edge, metres (paper: 0.02).
        seed_spacing: seed grid spacing, metres (paper: 0.5).
        search_radius: a supervoxel claims voxels only this close to its centroid, metres
            (paper: 0.5).
        w_color: colour weight (paper: 0.2).
        w_spatial: spatial weight (paper: 0.4).
        w_normal: normal weight (paper: 1.0).
        normal_radius: when ``normals`` is None: None (default) estimates voxel normals on the
            2-ring of the voxel adjacency (PCL, see above); a radius in metres estimates them on
            the voxel centroids within it. Also the link radius that attaches voxels the
            expansion did not reach (None: ``3 * voxel_size``).
        adjacency_radius: None (default): voxels are adjacent when they are 26-neighbours on the
            voxel grid (PCL). A radius in metres: voxels whose centroids are closer than it are
            adjacent, so supervoxels grow across the gaps of sparse scans (at 2 cm most voxels
            of a ScanNet mesh have no occupied 26-neighbour); ``3 * voxel_size`` works well
            there and raises purity on dense rooms too, at 1.2–1.4× the run time.
        color_range: ``"auto"``, ``"uint8"``, ``"unit"`` or ``"signed"``.

    Returns:
        The supervoxel id of every point and statistics.

    Raises:
        ShapeError: an array is not (N, 3).
        GeomError: empty input, NaN/inf, colours outside their range, sizes ≤ 0, weights < 0.
    """
    array = _points(points)
    n = array.shape[0]
    if n == 0:
        raise GeomError("points must not be empty")
    rgb = normalize_colors(colors, n, color_range)
    unit = None if normals is None else _unit_normals(normals, n)
    params: dict[str, Any] = {
        "voxel_size": positive("voxel_size", voxel_size),
        "seed_spacing": positive("seed_spacing", seed_spacing),
        "search_radius": positive("search_radius", search_radius),
        "w_color": non_negative("w_color", w_color),
        "w_spatial": non_negative("w_spatial", w_spatial),
        "w_normal": non_negative("w_normal", w_normal),
        "normal_radius": None
        if normal_radius is None
        else positive("normal_radius", normal_radius),
        "adjacency_radius": None
        if adjacency_radius is None
        else positive("adjacency_radius", adjacency_radius),
    }
    ids, num_voxels, num_seeds, num_attached, iterations = _geom.supervoxels(
        array, rgb, unit, **params
    )
    return Supervoxels(
        superpoint_ids=ids,
        num_superpoints=int(ids.max()) + 1,
        num_voxels=num_voxels,
        num_seeds=num_seeds,
        num_attached=num_attached,
        iterations=iterations,
        params=params,
    )


def vccs(
    points: Any,
    colors: Any,
    normals: Optional[Any] = None,
    *,
    voxel_size: float = _VCCS.voxel_size,
    seed_spacing: float = _VCCS.seed_spacing,
    search_radius: float = _VCCS.search_radius,
    w_color: float = _VCCS.w_color,
    w_spatial: float = _VCCS.w_spatial,
    w_normal: float = _VCCS.w_normal,
    normal_radius: Optional[float] = _VCCS.normal_radius,
    adjacency_radius: Optional[float] = _VCCS.adjacency_radius,
    color_range: str = "auto",
) -> np.ndarray:
    """VCCS superpoint id per point: ``supervoxels(...).superpoint_ids``.

    Same arguments as :func:`supervoxels`. Without ``normals``, voxel normals are estimated by
    PCA over each voxel's 2-ring in the 26-neighbour voxel adjacency, as PCL does (details
    in :func:`supervoxels`).

    Returns:
        (N,) int64 superpoint ids ``0..K-1``, every point labelled.
    """
    return supervoxels(
        points,
        colors,
        normals,
        voxel_size=voxel_size,
        seed_spacing=seed_spacing,
        search_radius=search_radius,
        w_color=w_color,
        w_spatial=w_spatial,
        w_normal=w_normal,
        normal_radius=normal_radius,
        adjacency_radius=adjacency_radius,
        color_range=color_range,
    ).superpoint_ids


@dataclass(frozen=True)
class PlaneFit:
    """A plane ``a·x + b·y + c·z + d = 0`` and its inliers.

    Attributes:
        plane: (4,) float32 ``[a, b, c, d]``; ``(a, b, c)`` is a unit normal whose
            largest-magnitude component is positive; ``d`` in metres.
        inliers: (N,) bool, points strictly within the threshold of ``plane``.
    """

    plane: np.ndarray
    inliers: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        """(3,) float32 unit normal ``(a, b, c)``."""
        return self.plane[:3]

    @property
    def num_inliers(self) -> int:
        """Number of inliers."""
        return int(self.inliers.sum())


def _probability(value: Any) -> float:
    return real("probability", value, low=0.0, low_open=True, high=1.0)


def ransac_plane(
    points: Any,
    *,
    threshold: float = _OUTDOOR.plane_threshold,
    iterations: int = _OUTDOOR.iterations,
    probability: float = _OUTDOOR.probability,
    seed: int = _OUTDOOR.seed,
) -> PlaneFit:
    """The plane with the most points within ``threshold`` of it, by RANSAC + least squares.

    At most ``iterations`` 3-point hypotheses are drawn from ``seed`` (collinear or repeated
    samples are skipped) and scored in parallel batches; like Open3D's ``segment_plane`` the
    search stops once an all-inlier sample has been drawn with ``probability`` (the RANSAC bound
    ``log(1 − p) / log(1 − w³)`` for the best inlier share ``w``; ``1.0`` runs all iterations).
    The best (ties: the earliest) is refitted by least squares
    on its inliers (kept while it does not lose inliers). The mask is exactly the points within
    ``threshold`` of the returned plane.

    Args:
        points: (N, 3) float point coordinates, metres, N ≥ 3.
        threshold: inlier distance, metres, > 0 (supplement: 0.2).
        iterations: most hypotheses, ≥ 1.
        probability: early-termination confidence in (0, 1] (Open3D's default).
        seed: random seed, 0 ≤ seed < 2⁶⁴.

    Raises:
        GeomError: fewer than 3 points, NaN/inf, bad parameters, or all points collinear.
    """
    array = _points(points)
    plane, inliers = _geom.ransac_plane(
        array,
        threshold=positive("threshold", threshold),
        iterations=positive_int("iterations", iterations),
        probability=_probability(probability),
        seed=positive_int("seed", seed, minimum=0, maximum=_SEED_MAX),
    )
    return PlaneFit(plane, inliers)


def euclidean_clusters(
    points: Any, *, radius: float = _OUTDOOR.cluster_radius, min_size: int = 1
) -> np.ndarray:
    """Connected components of the "distance < radius" graph (Euclidean clustering).

    Equal, up to label permutation, to Open3D's ``cluster_dbscan(eps=radius, min_points=1)``.
    Found with a uniform neighbour grid (27 cells per point), never O(N²).

    Args:
        points: (N, 3) float point coordinates, metres (empty gives an empty result).
        radius: linking distance, metres, > 0 (supplement: 0.2).
        min_size: clusters with fewer points get id -1; 1 (default) labels every point.

    Returns:
        (N,) int64 cluster ids ``0..K-1`` in the order of each cluster's first point (or -1).
    """
    array = _points(points)
    return _geom.euclidean_clusters(
        array, radius=positive("radius", radius), min_size=positive_int("min_size", min_size)
    )


def outdoor_superpoints(
    points: Any,
    *,
    plane_threshold: float = _OUTDOOR.plane_threshold,
    cluster_radius: float = _OUTDOOR.cluster_radius,
    iterations: int = _OUTDOOR.iterations,
    probability: float = _OUTDOOR.probability,
    seed: int = _OUTDOOR.seed,
) -> np.ndarray:
    """The supplement's outdoor superpoints: the largest RANSAC plane + Euclidean clusters.

    Points within ``plane_threshold`` of the largest plane (:func:`ransac_plane`, usually the
    road) are superpoint 0; the other points are split by :func:`euclidean_clusters` at
    ``cluster_radius`` into superpoints ``1..K-1`` (in the order of their first point).

    Args:
        points: (N, 3) float point coordinates, metres, N ≥ 3.
        plane_threshold: RANSAC inlier distance, metres (supplement: 0.2).
        cluster_radius: Euclidean linking distance, metres (supplement: 0.2).
        iterations: most RANSAC hypotheses.
        probability: RANSAC early-termination confidence (see :func:`ransac_plane`).
        seed: RANSAC seed.

    Returns:
        (N,) int64 superpoint ids ``0..K-1``, every point labelled.
    """
    array = _points(points)
    ids, _, _ = _geom.outdoor_superpoints(
        array,
        plane_threshold=positive("plane_threshold", plane_threshold),
        cluster_radius=positive("cluster_radius", cluster_radius),
        iterations=positive_int("iterations", iterations),
        probability=_probability(probability),
        seed=positive_int("seed", seed, minimum=0, maximum=_SEED_MAX),
    )
    return ids
