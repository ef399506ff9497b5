"""Typed, validated geometry routines backed by the Rust core (``ggsd._geom``).

Each function accepts NumPy arrays or torch tensors of any real dtype and layout, checks them once
(shape, dtype, finiteness, ranges), releases the GIL while the Rust core runs, and returns frozen
dataclasses of NumPy arrays (they pickle across ``DataLoader`` workers).

Conventions: ``points`` are (N, 3) metres; voxel coordinates are int32 ``[batch, x, y, z]`` rows
(batch first, as MinkowskiEngine and spconv); row indices are int64. Bad input raises
:class:`ggsd.errors.ShapeError` / :class:`ggsd.errors.GeomError` (both ``ValueError``) or
``TypeError``. ``GGSD_NUM_THREADS`` sets the core's thread count (1 = single-threaded).
"""

from ggsd.geom.camera import (
    SCANNET_INTRINSICS_SIZE,
    VIEW_WEIGHTINGS,
    DepthRender,
    MeshRaycaster,
    PointBlocks,
    Projection,
    RayHits,
    VisibleProjection,
    intrinsics_matrix,
    invert_pose,
    is_valid_pose,
    project_points,
    project_visible_points,
    render_depth,
    resize_depth,
    scale_intrinsics,
    view_weights,
)
from ggsd.geom.superpoints import (
    ABOVE_CENTROID,
    OUTDOOR_DEFAULTS,
    VCCS_DEFAULTS,
    OutdoorParameters,
    PlaneFit,
    Supervoxels,
    VccsParameters,
    estimate_normals,
    euclidean_clusters,
    normalize_colors,
    outdoor_superpoints,
    ransac_plane,
    supervoxels,
    vccs,
)
from ggsd.geom.voxel import (
    KernelMap,
    Voxelization,
    downsample,
    kernel_map,
    kernel_offsets,
    num_threads,
    transposed_kernel_map,
    voxelize,
)

__all__ = [
    "ABOVE_CENTROID",
    "OUTDOOR_DEFAULTS",
    "SCANNET_INTRINSICS_SIZE",
    "VCCS_DEFAULTS",
    "VIEW_WEIGHTINGS",
    "DepthRender",
    "KernelMap",
    "MeshRaycaster",
    "OutdoorParameters",
    "PlaneFit",
    "PointBlocks",
    "Projection",
    "RayHits",
    "Supervoxels",
    "VccsParameters",
    "VisibleProjection",
    "Voxelization",
    "downsample",
    "estimate_normals",
    "euclidean_clusters",
    "intrinsics_matrix",
    "invert_pose",
    "is_valid_pose",
    "kernel_map",
    "kernel_offsets",
    "normalize_colors",
    "num_threads",
    "outdoor_superpoints",
    "project_points",
    "project_visible_points",
    "ransac_plane",
    "render_depth",
    "resize_depth",
    "scale_intrinsics",
    "supervoxels",
    "transposed_kernel_map",
    "vccs",
    "view_weights",
    "voxelize",
]
