"""Voxel hashing and sparse-convolution kernel maps."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ggsd import _geom
from ggsd._validate import float_array, int_array, positive, positive_int
from ggsd.errors import GeomError

#: Packable range of voxel coordinates (x, y, z) and of the batch index.
COORD_MIN: int = _geom.COORD_MIN
COORD_MAX: int = _geom.COORD_MAX
BATCH_MAX: int = _geom.BATCH_MAX


@dataclass(frozen=True)
class Voxelization:
    """The occupied voxels of a (batched) point cloud.

    Attributes:
        batch_coords: (M, 4) int32 ``[batch, x, y, z]`` voxel indices, sorted lexicographically
            (the order of ``np.unique(..., axis=0)``).
        inverse: (N,) int64, the row of each input point's voxel in ``batch_coords``.
        counts: (M,) int64, points per voxel.
        voxel_size: edge length of a voxel in metres.
    """

    batch_coords: np.ndarray
    inverse: np.ndarray
    counts: np.ndarray
    voxel_size: float

    @property
    def voxel_coords(self) -> np.ndarray:
        """(M, 3) int32 ``[x, y, z]`` voxel indices (``batch_coords`` without the batch)."""
        return self.batch_coords[:, 1:]

    @property
    def num_voxels(self) -> int:
        """Number of occupied voxels M."""
        return int(self.batch_coords.shape[0])

    def centers(self) -> np.ndarray:
        """(M, 3) float64 voxel centres in metres."""
        return (self.voxel_coords.astype(np.float64) + 0.5) * self.voxel_size


def voxelize(points: Any, voxel_size: float, *, batch: Optional[Any] = None) -> Voxelization:
    """Hashes points into voxels of ``voxel_size`` metres: voxel ``floor(points / voxel_size)``.

    Args:
        points: (N, 3) float32/float64 point coordinates, metres. Empty input gives an empty result.
        voxel_size: voxel edge, metres, > 0.
        batch: optional (N,) integer batch index per point in ``0..BATCH_MAX`` (1023), so that a
            batch of scenes is hashed at once without collisions. Default: all in batch 0.

    Returns:
        The occupied voxels, the point → voxel inverse map and the per-voxel counts. Bins are
        computed in float64 (float32 points widen exactly, one value at a time, without a
        float64 copy), so they equal NumPy's ``np.floor(points.astype(np.float64) /
        voxel_size)`` exactly.

    Raises:
        ShapeError: ``points`` is not (N, 3) or ``batch`` not (N,).
        GeomError: non-finite points, ``voxel_size`` ≤ 0, a batch index out of range, or a point
            whose voxel index falls outside ``COORD_MIN..COORD_MAX`` (about ±131k voxels).
        TypeError: non-numeric dtypes.
    """
    # float32 and float64 go to the core as they are (it bins in float64 one value at a time);
    # other dtypes widen to float64. The core checks finiteness in its binning pass.
    dtype = np.float32 if getattr(points, "dtype", None) == np.float32 else np.float64
    array = float_array("points", points, (None, 3), dtype, finite=False)
    size = positive("voxel_size", voxel_size)
    batch_array = None
    if batch is not None:
        batch_array = int_array("batch", batch, (array.shape[0],))
    coords, inverse, counts = _geom.voxelize(array, size, batch=batch_array)
    return Voxelization(coords, inverse, counts, size)


def _coords(name: str, value: Any) -> np.ndarray:
    return int_array(name, value, (None, 4), np.int32)


def downsample(batch_coords: Any, *, tensor_stride: int = 1, stride: int = 2) -> np.ndarray:
    """The output coordinates of a stride-``stride`` convolution (MinkowskiEngine's coordinate map).

    Args:
        batch_coords: (M, 4) integer ``[batch, x, y, z]`` at ``tensor_stride`` (x, y, z multiples
            of it).
        tensor_stride: the input's tensor stride, ≥ 1.
        stride: the convolution's stride, ≥ 1.

    Returns:
        (M', 4) int32 unique ``[b, ⌊x/(t·s)⌋·t·s, …]`` rows, sorted lexicographically.
    """
    coords = _coords("batch_coords", batch_coords)
    return _geom.downsample(
        coords,
        tensor_stride=positive_int("tensor_stride", tensor_stride),
        stride=positive_int("stride", stride),
    )


def kernel_offsets(kernel_size: int, spacing: int = 1) -> np.ndarray:
    """(k³, 3) int32 kernel offsets, x varying fastest (MinkowskiEngine's order).

    Odd kernels are centred (``-(k-1)/2 … (k-1)/2``), even kernels start at the output site
    (``0 … k-1``); offsets are multiplied by ``spacing`` (tensor stride × dilation).
    """
    k = positive_int("kernel_size", kernel_size, maximum=9)
    s = positive_int("spacing", spacing)
    first = -(k - 1) // 2 if k % 2 else 0
    axis = (np.arange(k, dtype=np.int32) + first) * s
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype(np.int32)


@dataclass(frozen=True)
class KernelMap:
    """The (input row, output row) pairs of a sparse convolution, grouped by kernel offset.

    The convolution is ``out[out_rows[p]] += in[in_rows[p]] @ W[k]`` for the pairs ``p`` of offset
    ``k``, i.e. ``starts[k] <= p < starts[k + 1]``, with ``W`` of shape (K, C_in, C_out).

    Attributes:
        offsets: (K, 3) int32 kernel offsets in finest-voxel units, x fastest.
        in_rows: (P,) int64 rows of the input coordinates.
        out_rows: (P,) int64 rows of the output coordinates.
        starts: (K + 1,) int64 offset boundaries into ``in_rows``/``out_rows``.
        out_coords: (M_out, 4) int32 output coordinates (computed for strided convolutions).
        kernel_size, stride, dilation: the convolution's parameters.
        tensor_stride: input tensor stride; the output's is ``out_tensor_stride``.
        transposed: whether this is a transposed (upsampling) convolution's map.
    """

    offsets: np.ndarray
    in_rows: np.ndarray
    out_rows: np.ndarray
    starts: np.ndarray
    out_coords: np.ndarray
    kernel_size: int
    stride: int
    dilation: int
    tensor_stride: int
    transposed: bool = False

    @property
    def volume(self) -> int:
        """Number of kernel offsets K = kernel_size³."""
        return int(self.offsets.shape[0])

    @property
    def num_pairs(self) -> int:
        """Total number of (input, output) pairs P."""
        return int(self.in_rows.shape[0])

    @property
    def out_tensor_stride(self) -> int:
        """Tensor stride of the output coordinates."""
        if self.transposed:
            return self.tensor_stride // self.stride
        return self.tensor_stride * self.stride

    def pairs(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(in_rows, out_rows)`` of kernel offset ``k`` (views, no copy)."""
        lo, hi = int(self.starts[k]), int(self.starts[k + 1])
        return self.in_rows[lo:hi], self.out_rows[lo:hi]


def kernel_map(
    in_coords: Any,
    out_coords: Optional[Any] = None,
    *,
    kernel_size: int = 3,
    stride: int = 1,
    dilation: int = 1,
    tensor_stride: int = 1,
) -> KernelMap:
    """The kernel map of a sparse convolution from ``in_coords`` to ``out_coords``.

    Args:
        in_coords: (N, 4) integer ``[batch, x, y, z]`` input coordinates at ``tensor_stride``.
        out_coords: (M, 4) output coordinates. Default: ``in_coords`` for ``stride == 1``
            (submanifold convolution, outputs at the input sites) and
            ``downsample(in_coords, tensor_stride=tensor_stride, stride=stride)`` otherwise.
        kernel_size: k of the k³ kernel (3 for stride-1 convs, 2 for stride-2, 5 for the stem).
        stride: the convolution's stride.
        dilation: spacing of the kernel taps, in units of ``tensor_stride``.
        tensor_stride: the input's tensor stride.

    Returns:
        The pairs of every kernel offset. For each output site ``o`` and offset ``δ`` there is a
        pair ``(i, o)`` exactly when ``in_coords[i] == out_coords[o] + δ`` (same batch), with
        ``δ ∈ kernel_offsets(kernel_size, tensor_stride · dilation)``.
    """
    coords_in = _coords("in_coords", in_coords)
    ts = positive_int("tensor_stride", tensor_stride)
    s = positive_int("stride", stride)
    if out_coords is None:
        coords_out = coords_in if s == 1 else downsample(coords_in, tensor_stride=ts, stride=s)
    else:
        coords_out = _coords("out_coords", out_coords)
    k = positive_int("kernel_size", kernel_size, maximum=9)
    d = positive_int("dilation", dilation)
    offsets, in_rows, out_rows, starts = _geom.kernel_map(
        coords_in, coords_out, kernel_size=k, tensor_stride=ts, dilation=d, transposed=False
    )
    return KernelMap(offsets, in_rows, out_rows, starts, coords_out, k, s, d, ts)


def transposed_kernel_map(
    in_coords: Any,
    out_coords: Any,
    *,
    kernel_size: int = 2,
    stride: int = 2,
    dilation: int = 1,
    tensor_stride: int = 2,
) -> KernelMap:
    """The kernel map of a transposed (upsampling) convolution from coarse to fine coordinates.

    The pairs are those of the forward stride-``stride`` convolution fine → coarse with inputs and
    outputs swapped (its adjoint), so a kernel-2, stride-2 transposed convolution scatters every
    coarse voxel back onto the fine voxels it was pooled from.

    Args:
        in_coords: (N, 4) coarse input coordinates at ``tensor_stride``.
        out_coords: (M, 4) fine output coordinates at ``tensor_stride // stride`` (typically the
            encoder's coordinates at that stride, for the skip connection).
        kernel_size: k of the k³ kernel.
        stride: the upsampling factor; must divide ``tensor_stride``.
        dilation: tap spacing in units of the output tensor stride.
        tensor_stride: the coarse input's tensor stride.
    """
    coords_in = _coords("in_coords", in_coords)
    coords_out = _coords("out_coords", out_coords)
    ts = positive_int("tensor_stride", tensor_stride)
    s = positive_int("stride", stride)
    if ts % s:
        raise GeomError(
            f"stride ({s}) must divide tensor_stride ({ts}) of a transposed convolution"
        )
    k = positive_int("kernel_size", kernel_size, maximum=9)
    d = positive_int("dilation", dilation)
    offsets, in_rows, out_rows, starts = _geom.kernel_map(
        coords_in, coords_out, kernel_size=k, tensor_stride=ts // s, dilation=d, transposed=True
    )
    return KernelMap(offsets, in_rows, out_rows, starts, coords_out, k, s, d, ts, transposed=True)


def num_threads() -> int:
    """Threads the Rust core uses (``GGSD_NUM_THREADS``, default one per core)."""
    return int(_geom.num_threads())
