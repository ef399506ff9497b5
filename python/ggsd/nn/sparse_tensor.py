"""Sparse tensors: batched voxel coordinates, features, and a shared cache of kernel maps.

A :class:`SparseTensor` is ``features`` (M, C) at the integer sites ``coords`` (M, 4)
``[batch, x, y, z]`` of one tensor stride, plus a :class:`SparseContext` shared by every tensor
derived from the same input: the coordinates of every tensor stride, the kernel maps built on
them (one per :class:`MapKey`, reused by every layer with that key and by the backward pass) and
the point → voxel inverse map. Everything is plain tensors and dataclasses, so a tensor built in a
``DataLoader`` worker (with :meth:`SparseTensor.precompute`) pickles to the main process, and
:meth:`SparseTensor.to` moves the whole context with the batch. Maps are built by the Rust core on
the CPU, or with torch on the coordinates' device (:mod:`ggsd.nn.kernel_map`) when they are on
CUDA, so a batch moved without maps builds them on the GPU (:attr:`SparseContext.map_backend`).
"""

from __future__ import annotations

import time
from typing import Any, Callable, Iterable, NamedTuple, Optional, Sequence, Union

import numpy as np
import torch

from ggsd import geom
from ggsd._validate import float_array, int_array, positive
from ggsd.errors import GeomError, ShapeError
from ggsd.nn import kernel_map as torch_maps
from ggsd.nn.kernel_map import TorchKernelMap


class MapKey(NamedTuple):
    """Identifies a kernel map: the convolution's input tensor stride and parameters.

    A strided convolution maps coordinates at ``tensor_stride`` to ``tensor_stride * stride``; a
    transposed one maps ``tensor_stride`` to ``tensor_stride // stride``.
    """

    tensor_stride: int
    kernel_size: int
    stride: int = 1
    dilation: int = 1
    transposed: bool = False

    @property
    def out_tensor_stride(self) -> int:
        """Tensor stride of the convolution's output."""
        if self.transposed:
            return self.tensor_stride // self.stride
        return self.tensor_stride * self.stride


MAP_BACKENDS = ("auto", "torch", "rust")


class SparseContext:
    """Coordinates per tensor stride, kernel maps and the point → voxel map of one batch.

    Shared (by reference) by all the :class:`SparseTensor` objects of one forward pass. Plain
    attributes only, so it pickles.

    Attributes:
        coords: tensor stride → (M_s, 4) int32 ``[batch, x, y, z]`` on ``device``, sorted
            lexicographically (``ggsd.geom`` order), x, y, z multiples of the stride.
        maps: :class:`MapKey` → :class:`TorchKernelMap` on ``device``.
        inverse: (N,) int32, the stride-1 row of every input point (None if built from voxels).
        point_offsets: (B + 1,) scene boundaries in the input points (None if built from voxels).
        num_batches: number of scenes B.
        voxel_size: edge of a stride-1 voxel in metres (None if unknown).
        map_backend: who builds missing maps: ``"auto"`` (torch, :mod:`ggsd.nn.kernel_map`, when
            the coordinates are on a CUDA device; the Rust core on the CPU), ``"torch"`` or
            ``"rust"`` (CPU maps, then moved to ``device``). Both give the same pairs.
        time_maps: make :attr:`map_seconds` exact on CUDA by synchronizing the device before and
            after each build (off by default: no extra syncs in a training step).
        map_seconds: wall time spent building kernel maps in this context (benchmarks); on
            CUDA without ``time_maps`` it omits the kernels still queued when a build returns.
    """

    def __init__(
        self,
        coords: torch.Tensor,
        num_batches: int,
        *,
        inverse: Optional[torch.Tensor] = None,
        point_offsets: Optional[tuple[int, ...]] = None,
        voxel_size: Optional[float] = None,
        map_backend: str = "auto",
        time_maps: bool = False,
    ) -> None:
        self.coords: dict[int, torch.Tensor] = {1: coords}
        self.maps: dict[MapKey, TorchKernelMap] = {}
        self.inverse = inverse
        self.point_offsets = point_offsets
        self.num_batches = num_batches
        self.voxel_size = voxel_size
        self.map_backend = _map_backend(map_backend)
        self.time_maps = bool(time_maps)
        self.map_seconds = 0.0

    @property
    def device(self) -> torch.device:
        """Device of the coordinates and maps."""
        return self.coords[1].device

    def voxel_offsets(self, tensor_stride: int = 1) -> tuple[int, ...]:
        """(B + 1,) scene boundaries in the rows of the coordinates at ``tensor_stride``."""
        batch = self.coords[tensor_stride][:, 0].cpu().numpy()
        edges = np.searchsorted(batch, np.arange(self.num_batches + 1), side="left")
        return tuple(int(e) for e in edges)

    def to(self, device: Union[str, torch.device], non_blocking: bool = False) -> SparseContext:
        """A new context with every tensor on ``device`` (maps included, nothing rebuilt)."""
        return self.apply(lambda t: t.to(device, non_blocking=non_blocking))

    def apply(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> SparseContext:
        """A new context with ``fn`` applied to every tensor (coordinates, maps, inverse).

        A tensor shared by several maps (a transposed map holds its forward map's rows) is
        converted once and stays shared.
        """
        done: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

        def once(t: torch.Tensor) -> torch.Tensor:
            if id(t) not in done:
                done[id(t)] = (t, fn(t))  # keeps t alive, so its id is not reused meanwhile
            return done[id(t)][1]

        moved = SparseContext.__new__(SparseContext)
        moved.__dict__.update(self.__dict__)
        moved.coords = {s: once(c) for s, c in self.coords.items()}
        moved.maps = {k: m.apply(once) for k, m in self.maps.items()}
        if self.inverse is not None:
            moved.inverse = once(self.inverse)
        return moved

    def uses_torch_maps(self) -> bool:
        """Whether missing maps are built with torch (on ``device``) rather than in Rust."""
        backend = getattr(self, "map_backend", "auto")  # contexts pickled before the option
        if backend == "auto":
            return self.device.type == "cuda"
        return backend == "torch"

    def kernel_map(self, key: MapKey) -> TorchKernelMap:
        """The kernel map of ``key``, built on first use by :attr:`map_backend`.

        A strided map also defines the coordinates at its output stride (unless another map
        already did: all maps to one stride share its coordinates). A transposed map needs the
        coordinates of its output stride to exist (the encoder made them); it is the forward
        strided map's rows swapped when that map is cached.
        """
        found = self.maps.get(key)
        if found is not None:
            return found
        timed = getattr(self, "time_maps", False) and self.device.type == "cuda"
        if timed:
            torch.cuda.synchronize(self.device)
        start = time.perf_counter()
        ts = key.tensor_stride
        if ts not in self.coords:
            raise GeomError(f"no coordinates at tensor stride {ts} (have {sorted(self.coords)})")
        out_ts = key.out_tensor_stride
        if key.transposed:
            if out_ts not in self.coords:
                raise GeomError(
                    f"a transposed convolution from tensor stride {ts} needs coordinates at "
                    f"stride {out_ts}, which no encoder layer produced (have {sorted(self.coords)})"
                )
            forward = self.maps.get(MapKey(out_ts, key.kernel_size, key.stride, key.dilation))
            if forward is not None and forward.num_out == self.coords[ts].shape[0]:
                result = forward.transposed()
            else:
                result = self._build_transposed(key)
        else:
            result = self._build(key)
        self.maps[key] = result
        if timed:
            torch.cuda.synchronize(self.device)
        self.map_seconds += time.perf_counter() - start
        return result

    def _build(self, key: MapKey) -> TorchKernelMap:
        ts, out_ts = key.tensor_stride, key.out_tensor_stride
        out = self.coords.get(out_ts) if key.stride > 1 else None
        args = dict(kernel_size=key.kernel_size, dilation=key.dilation, tensor_stride=ts)
        if self.uses_torch_maps():
            coords_in = self.coords[ts]
            if key.stride > 1 and out is None:
                out = torch_maps.downsample(coords_in, tensor_stride=ts, stride=key.stride)
                self.coords[out_ts] = out
            return torch_maps.build_kernel_map(coords_in, out, **args)
        numpy_in = self.coords[ts].cpu().numpy()
        kmap = geom.kernel_map(
            numpy_in, None if out is None else out.cpu().numpy(), stride=key.stride, **args
        )
        if out_ts not in self.coords:
            self.coords[out_ts] = torch.from_numpy(kmap.out_coords).to(self.device)
        submanifold = key.stride == 1
        return TorchKernelMap.from_geom(kmap, numpy_in.shape[0], submanifold).to(self.device)

    def _build_transposed(self, key: MapKey) -> TorchKernelMap:
        coarse, fine = self.coords[key.tensor_stride], self.coords[key.out_tensor_stride]
        args = dict(
            kernel_size=key.kernel_size,
            stride=key.stride,
            dilation=key.dilation,
            tensor_stride=key.tensor_stride,
        )
        if self.uses_torch_maps():
            return torch_maps.build_transposed_kernel_map(coarse, fine, **args)
        kmap = geom.transposed_kernel_map(coarse.cpu().numpy(), fine.cpu().numpy(), **args)
        return TorchKernelMap.from_geom(kmap, int(coarse.shape[0]), False).to(self.device)


def _map_backend(value: Any) -> str:
    if value not in MAP_BACKENDS:
        raise ValueError(f"map_backend must be one of {MAP_BACKENDS}, got {value!r}")
    return str(value)


def _features(name: str, value: Any, rows: int, *, finite: bool = False) -> torch.Tensor:
    """``value`` as a (rows, C) float tensor; ``finite``: refuse NaN/inf in a torch input too.

    The torch check costs a device sync, so only user input asks for it, not the features every
    layer passes on.
    """
    if isinstance(value, torch.Tensor):
        if not value.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {value.dtype}")
        tensor = value
        if finite and tensor.numel():
            bad = ~torch.isfinite(tensor.reshape(-1))
            if bool(bad.any()):
                at = int(torch.argmax(bad.to(torch.uint8)).item())
                raise GeomError(
                    f"{name} must be finite, found {tensor.reshape(-1)[at].item()} "
                    f"at flat index {at}"
                )
    else:
        tensor = torch.from_numpy(float_array(name, value, (None, None), np.float32))
    if tensor.ndim != 2:
        raise ShapeError(f"{name} must have shape (N, C), got {tuple(tensor.shape)}")
    if tensor.shape[0] != rows:
        raise ShapeError(
            f"{name} has {tensor.shape[0]} rows but the coordinates have {rows}: "
            "one feature row per site (point) is needed"
        )
    return tensor


class SparseTensor:
    """Features on sparse integer sites, with the shared :class:`SparseContext`.

    Args:
        features: (M, C) float features, one row per site.
        coords: (M, 4) integer ``[batch, x, y, z]`` sites at ``tensor_stride``, unique and sorted
            lexicographically (``ggsd.geom.voxelize`` order); only when ``context`` is None.
        tensor_stride: stride of the sites in stride-1 voxels.
        context: the shared cache; given, ``coords`` must be None (the context's are used).

    Raises:
        TypeError: non-integer coordinates or non-float features.
        ShapeError: coordinates not (M, 4), features not (M, C) with the same M.
        GeomError: no sites, or unsorted / duplicate coordinates.
    """

    def __init__(
        self,
        features: Any,
        coords: Optional[Any] = None,
        *,
        tensor_stride: int = 1,
        context: Optional[SparseContext] = None,
    ) -> None:
        if context is None:
            if coords is None:
                raise TypeError("SparseTensor needs coords (or a context)")
            if isinstance(coords, torch.Tensor) and (
                coords.is_floating_point() or coords.dtype == torch.bool
            ):
                raise TypeError(f"coords must be an integer array, got dtype {coords.dtype}")
            array = int_array("coords", coords, (None, 4), np.int32)
            if array.shape[0] == 0:
                raise GeomError("coords is empty: a sparse tensor needs at least one site")
            if array.shape[0] > 1:
                keys = np.lexsort(array.T[::-1])
                if not np.array_equal(keys, np.arange(array.shape[0])):
                    raise GeomError("coords must be sorted lexicographically (use geom.voxelize)")
                if (np.diff(array, axis=0) == 0).all(axis=1).any():
                    raise GeomError("coords must be unique")
            if array[:, 0].min() < 0:
                raise GeomError(f"coords batch index must be >= 0, got {array[:, 0].min()}")
            if tensor_stride != 1:
                raise GeomError("a SparseTensor built from coords has tensor_stride 1")
            device = features.device if isinstance(features, torch.Tensor) else None
            context = SparseContext(torch.from_numpy(array).to(device), int(array[:, 0].max()) + 1)
        elif coords is not None:
            raise TypeError("give either coords or context, not both")
        if tensor_stride not in context.coords:
            raise GeomError(f"the context has no coordinates at tensor stride {tensor_stride}")
        rows = int(context.coords[tensor_stride].shape[0])
        self.features = _features("features", features, rows)
        if self.features.device != context.device:
            raise GeomError(
                f"features are on {self.features.device} but the coordinates on "
                f"{context.device}: move the whole tensor with SparseTensor.to(device)"
            )
        self.tensor_stride = tensor_stride
        self.context = context

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def from_points(
        cls,
        points: Union[Any, Sequence[Any]],
        features: Union[Any, Sequence[Any], None] = None,
        *,
        voxel_size: float,
        batch: Optional[Any] = None,
        reduce: str = "mean",
    ) -> SparseTensor:
        """Voxelizes a batch of point clouds into a stride-1 sparse tensor.

        Args:
            points: a list of B per-scene (N_i, 3) float arrays in metres, or one (N, 3) array
                with ``batch``.
            features: per-point (N_i, C) float features, as a list matching ``points`` or one
                (N, C) array; None gives the constant 1 per voxel (OpenScene's input).
            voxel_size: voxel edge in metres (0.02 indoors, 0.05 outdoors in the paper).
            batch: (N,) integer scene index per point, sorted ascending, when ``points`` is one
                array; default all scene 0.
            reduce: ``"mean"`` (average of the voxel's points) or ``"first"`` (the feature of the
                voxel's first point in input order).

        Returns:
            The sparse tensor; its context keeps the point → voxel inverse map, so
            :meth:`to_points` returns per-point outputs in the input order (scenes
            concatenated, boundaries :attr:`point_offsets`).

        Raises:
            TypeError: ``voxel_size`` not a real number (a string or bool), non-float features.
            ShapeError: points not (N, 3), features not one row per point.
            GeomError: empty input, NaN/inf points or features (NumPy or torch), unsorted batch.
        """
        if isinstance(voxel_size, bool) or not isinstance(
            voxel_size, (int, float, np.integer, np.floating)
        ):
            raise TypeError(f"voxel_size must be a number, got {type(voxel_size).__name__}")
        size = positive("voxel_size", voxel_size)
        if reduce not in ("mean", "first"):
            raise ValueError(f'reduce must be "mean" or "first", got {reduce!r}')
        if isinstance(points, (list, tuple)):
            if batch is not None:
                raise TypeError("batch is only for a single points array, not a list of scenes")
            if len(points) == 0:
                raise GeomError("points is an empty list: a batch needs at least one scene")
            arrays = [
                float_array(f"points[{i}]", p, (None, 3), np.float64) for i, p in enumerate(points)
            ]
            sizes = [a.shape[0] for a in arrays]
            all_points = np.concatenate(arrays, axis=0)
            batch_index = np.repeat(np.arange(len(arrays)), sizes)
            if isinstance(features, (list, tuple)):
                if len(features) != len(arrays):
                    raise ShapeError(
                        f"features has {len(features)} scenes but points has {len(arrays)}"
                    )
                parts = [
                    _features(f"features[{i}]", f, n, finite=True)
                    for i, (f, n) in enumerate(zip(features, sizes))
                ]
                features = torch.cat(parts, dim=0) if parts else None
            num_batches = len(arrays)
        else:
            all_points = float_array("points", points, (None, 3), np.float64)
            n = all_points.shape[0]
            if batch is None:
                batch_index = np.zeros(n, np.int64)
            else:
                batch_index = int_array("batch", batch, (n,))
                if n and (np.diff(batch_index) < 0).any():
                    raise GeomError("batch must be sorted ascending (scenes concatenated)")
                if n and batch_index[0] < 0:
                    raise GeomError(f"batch must be >= 0, got {batch_index[0]}")
            num_batches = int(batch_index[-1]) + 1 if n else 0
            if isinstance(features, (list, tuple)):
                raise TypeError("features must be one (N, C) array when points is one array")
        if all_points.shape[0] == 0:
            raise GeomError("points is empty: a sparse tensor needs at least one point")
        n = all_points.shape[0]
        if features is None:
            feats = torch.ones(n, 1)
        else:
            feats = _features("features", features, n, finite=True)
        vox = geom.voxelize(all_points, size, batch=batch_index)
        inverse = torch.from_numpy(vox.inverse)
        m = vox.num_voxels
        index = inverse.to(feats.device)
        if reduce == "mean":
            pooled = torch.zeros(m, feats.shape[1], dtype=feats.dtype, device=feats.device)
            pooled.index_add_(0, index, feats)
            counts = torch.from_numpy(vox.counts).to(feats.device, feats.dtype)
            pooled /= counts[:, None]
        else:
            first = torch.full((m,), n, dtype=torch.int64, device=feats.device)
            first.scatter_reduce_(0, index, torch.arange(n, device=feats.device), reduce="amin")
            pooled = feats[first]
        edges = np.searchsorted(batch_index, np.arange(num_batches + 1), side="left")
        context = SparseContext(
            torch.from_numpy(vox.batch_coords).to(feats.device),
            num_batches,
            inverse=index.to(torch.int32),
            point_offsets=tuple(int(e) for e in edges),
            voxel_size=size,
        )
        return cls(pooled, context=context)

    # -- accessors ----------------------------------------------------------------------------

    @property
    def coords(self) -> torch.Tensor:
        """(M, 4) int32 ``[batch, x, y, z]`` sites (x, y, z in stride-1 voxels)."""
        return self.context.coords[self.tensor_stride]

    @property
    def num_sites(self) -> int:
        """Number of sites M."""
        return int(self.features.shape[0])

    @property
    def num_batches(self) -> int:
        """Number of scenes B."""
        return self.context.num_batches

    @property
    def point_offsets(self) -> tuple[int, ...]:
        """(B + 1,) boundaries of each scene's points in the input (and :meth:`to_points`) order."""
        if self.context.point_offsets is None:
            raise GeomError("this sparse tensor was not built from points (use from_points)")
        return self.context.point_offsets

    @property
    def voxel_offsets(self) -> tuple[int, ...]:
        """(B + 1,) boundaries of each scene's sites in the rows of :attr:`features`."""
        return self.context.voxel_offsets(self.tensor_stride)

    @property
    def device(self) -> torch.device:
        """Device of the features."""
        return self.features.device

    def replace_features(self, features: torch.Tensor) -> SparseTensor:
        """The same sites (and context) with new (M, C') ``features``."""
        return SparseTensor(features, tensor_stride=self.tensor_stride, context=self.context)

    def to(self, device: Union[str, torch.device], non_blocking: bool = False) -> SparseTensor:
        """A new tensor with features, coordinates and every cached map on ``device``."""
        return SparseTensor(
            self.features.to(device, non_blocking=non_blocking),
            tensor_stride=self.tensor_stride,
            context=self.context.to(device, non_blocking=non_blocking),
        )

    def pin_memory(self) -> SparseTensor:
        """A copy in page-locked memory, for ``.to("cuda", non_blocking=True)``.

        ``DataLoader(pin_memory=True)`` calls it on every batch, so the host-to-device copy of the
        features, coordinates and kernel maps overlaps with compute.
        """
        return SparseTensor(
            self.features.pin_memory(),
            tensor_stride=self.tensor_stride,
            context=self.context.apply(lambda t: t.pin_memory()),
        )

    def precompute(self, keys: Union[Iterable[MapKey], Any]) -> SparseTensor:
        """Builds the kernel maps ``keys`` now; returns ``self``.

        In a DataLoader worker (CPU: Rust maps, shipped with the batch), or after
        :meth:`to` on the training device (CUDA: torch maps built there, nothing shipped).

        Args:
            keys: :class:`MapKey` objects in build order, or a model with a
                ``kernel_map_keys()`` method (:class:`ggsd.nn.MinkUNet`).
        """
        if hasattr(keys, "kernel_map_keys"):
            keys = keys.kernel_map_keys()
        for key in keys:
            self.context.kernel_map(MapKey(*key))
        return self

    def to_points(self) -> torch.Tensor:
        """(N_total, C) features of every input point (its voxel's row), in input order.

        Only for stride-1 tensors of a context built by :meth:`from_points`.
        """
        if self.tensor_stride != 1:
            raise GeomError(
                f"to_points needs a tensor at stride 1, this one has stride {self.tensor_stride}"
            )
        if self.context.inverse is None:
            raise GeomError("this sparse tensor was not built from points (use from_points)")
        return self.features[self.context.inverse]

    def point_features(self, output: SparseTensor) -> torch.Tensor:
        """``output.to_points()``, checking that ``output`` comes from this tensor's batch."""
        if output.context.point_offsets != self.context.point_offsets or (
            output.num_sites != self.num_sites
        ):
            raise GeomError("output does not belong to this sparse tensor's batch")
        return output.to_points()

    def __repr__(self) -> str:
        return (
            f"SparseTensor(sites={self.num_sites}, channels={self.features.shape[1]}, "
            f"tensor_stride={self.tensor_stride}, batches={self.num_batches}, "
            f"device={self.device}, dtype={self.features.dtype})"
        )


def cat_features(*tensors: SparseTensor) -> SparseTensor:
    """Concatenates the features of tensors on the same sites (the U-Net skip connection)."""
    first = tensors[0]
    for other in tensors[1:]:
        if other.context is not first.context or other.tensor_stride != first.tensor_stride:
            raise GeomError("cat_features needs tensors on the same sites (context and stride)")
    return first.replace_features(torch.cat([t.features for t in tensors], dim=1))


__all__ = ["MapKey", "SparseContext", "SparseTensor", "TorchKernelMap", "cat_features"]
