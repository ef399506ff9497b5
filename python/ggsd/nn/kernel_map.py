"""Kernel maps in plain torch, built on the coordinates' device (CPU or CUDA), and their format.

:class:`TorchKernelMap` is the lean kernel-map format every sparse convolution of :mod:`ggsd.nn`
reads (int32 rows, no identity pairs, half of a symmetric map). It is built either from a Rust map
(:meth:`TorchKernelMap.from_geom`, on the CPU) or here, with torch operations only:

* :func:`pack_coords` packs ``[batch, x, y, z]`` rows into one order-preserving int64 key
  (the Rust core's packing: 10 batch bits, 18 bits per axis; the batch field is biased by
  :data:`BATCH_MAX` // 2 + 1 so keys are signed int64 in the same order as the unsigned Rust keys);
* :func:`build_kernel_map` sorts the input keys once and, per kernel offset, ``searchsorted`` s the
  shifted output keys (``key + dx·2³⁶ + dy·2¹⁸ + dz`` is the key of the shifted row whenever the
  shifted row is packable; rows that leave the packable range are masked out, as the Rust
  ``pack`` returns ``None`` for them);
* :func:`downsample` gives the coordinates of a strided convolution (``torch.unique`` of the
  packed floored rows: the rows and order of :func:`ggsd.geom.downsample`);
* :func:`build_transposed_kernel_map` swaps the rows of the forward map (never a new lookup).

The pairs are exactly those of :func:`ggsd.geom.kernel_map` and
:func:`ggsd.geom.transposed_kernel_map`, in the same order: grouped by offset (x fastest), each
offset's pairs in output-row order, the offsets after the centre of a symmetric map being their
twins swapped (so in input-row order), the centre the identity. Bad input raises the Rust core's
exception types: :class:`ShapeError` for a wrong shape, :class:`GeomError` for off-grid,
unpackable or duplicated coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable, Optional, Union

import numpy as np
import torch

from ggsd import geom
from ggsd._validate import INT32_MAX, positive_int
from ggsd.errors import GeomError, ShapeError

COORD_BITS = 18
"""Bits per spatial coordinate in a packed key (the Rust core's ``COORD_BITS``)."""
COORD_MIN = -(1 << (COORD_BITS - 1))
"""Smallest packable x, y or z (voxel units)."""
COORD_MAX = (1 << (COORD_BITS - 1)) - 2
"""Largest packable x, y or z."""
BATCH_MAX = (1 << (64 - 3 * COORD_BITS)) - 1
"""Largest packable batch index (1023)."""
MAX_KERNEL_SIZE = 9
"""Largest kernel size (the Rust core's limit)."""

# The batch field is stored as batch - 512, so the key is a signed int64 ordered as the rows.
_BATCH_BIAS = (BATCH_MAX + 1) // 2
_AXIS_MASK = (1 << COORD_BITS) - 1
# Elements of the (offsets × output rows) query block looked up at once: bounds the temporaries
# (int64 keys and positions, bool hits: ~17 bytes each) while keeping few device syncs per map.
_QUERY_BLOCK = 1 << 24


@dataclass(frozen=True)
class TorchKernelMap:
    """The pairs of a sparse convolution as int32 torch index tensors on one device, lean.

    Logical map: for every kernel offset ``k`` (``0 <= k < volume``, x fastest) a list of pairs
    ``(i, o)``, and the convolution is ``out[o] += in[i] @ W[k]``. Stored form:

    * ``in_rows``, ``out_rows``: (P_stored,) int32, the *stored* pairs, grouped by offset;
      offset ``k`` owns ``in_rows[starts[k]:starts[k + 1]]`` (same slice of ``out_rows``).
    * ``identity_offset`` (``-1`` if none): an offset whose logical pairs are exactly
      ``(i, i)`` for every ``0 <= i < num_in`` (then ``num_in == num_out``); its range in
      ``starts`` is EMPTY, nothing is stored for it (compute it as one dense matmul).
    * ``symmetric``: the map of a submanifold convolution with an odd kernel. Then
      ``identity_offset == volume // 2`` (the centre) and only offsets ``k < volume // 2`` are
      stored; offset ``volume - 1 - k`` has an EMPTY range and its logical pairs are those of
      ``k`` swapped: ``in = out_rows[starts[k]:starts[k + 1]]``,
      ``out = in_rows[starts[k]:starts[k + 1]]`` (for the convolution: weight ``W[volume-1-k]``
      applied from the stored out-rows to the stored in-rows).

    :meth:`pairs` returns the logical pairs of any offset; :attr:`num_pairs` counts the logical
    pairs (the identity and mirrored ones included, what a FLOP count needs) and
    :attr:`stored_pairs` the stored ones (what the memory holds). The logical pairs and their
    order are those of the Rust map (:func:`ggsd.geom.kernel_map`).

    Attributes:
        in_rows: (P_stored,) int32 input rows of the stored pairs.
        out_rows: (P_stored,) int32 output rows, aligned with ``in_rows``.
        starts: volume + 1 boundaries of the stored pairs per offset, Python ints (slicing needs
            no device sync); empty ranges for the identity and mirrored offsets.
        num_in: number of input sites M_in.
        num_out: number of output sites M_out.
        identity_offset: the identity offset (not stored), or -1.
        symmetric: offsets after the centre are their twins ``volume - 1 - k`` swapped.
    """

    in_rows: torch.Tensor
    out_rows: torch.Tensor
    starts: tuple[int, ...]
    num_in: int
    num_out: int
    identity_offset: int = -1
    symmetric: bool = False

    def __post_init__(self) -> None:
        volume = len(self.starts) - 1
        if volume < 1 or self.starts[0] != 0 or self.starts[-1] != self.in_rows.shape[0]:
            raise ShapeError(
                f"starts must be volume + 1 >= 2 boundaries from 0 to the {self.in_rows.shape[0]} "
                f"stored pairs, got {len(self.starts)} ending at {self.starts[-1]}"
            )
        if self.in_rows.dtype != torch.int32 or self.out_rows.dtype != torch.int32:
            raise TypeError(
                f"kernel-map rows must be int32, got {self.in_rows.dtype} and {self.out_rows.dtype}"
            )
        if self.in_rows.shape != self.out_rows.shape or self.in_rows.ndim != 1:
            raise ShapeError(
                f"in_rows and out_rows must have the same shape (P,), got "
                f"{tuple(self.in_rows.shape)} and {tuple(self.out_rows.shape)}"
            )
        empty = []
        if self.identity_offset >= 0:
            if self.identity_offset >= volume or self.num_in != self.num_out:
                raise GeomError(
                    f"identity_offset {self.identity_offset} needs an offset < {volume} "
                    f"and num_in == num_out, got {self.num_in} and {self.num_out}"
                )
            empty.append(self.identity_offset)
        if self.symmetric:
            if volume % 2 == 0 or self.identity_offset != volume // 2:
                raise GeomError(
                    f"a symmetric map needs an odd volume and the centre {volume // 2} as "
                    f"identity_offset, got volume {volume} and {self.identity_offset}"
                )
            empty += range(volume // 2 + 1, volume)
        for k in empty:
            if self.starts[k + 1] != self.starts[k]:
                raise GeomError(f"offset {k} is implicit (identity or mirrored) but stores pairs")

    @property
    def volume(self) -> int:
        """Number of kernel offsets K."""
        return len(self.starts) - 1

    @property
    def stored_pairs(self) -> int:
        """Number of stored pairs (the length of ``in_rows``)."""
        return self.starts[-1]

    def is_mirrored(self, k: int) -> bool:
        """Whether offset ``k`` is stored as its twin ``volume - 1 - k`` swapped."""
        return self.symmetric and k > self.volume // 2

    def pair_count(self, k: int) -> int:
        """Number of logical pairs of offset ``k``."""
        if k == self.identity_offset:
            return self.num_in
        j = self.volume - 1 - k if self.is_mirrored(k) else k
        return self.starts[j + 1] - self.starts[j]

    @property
    def num_pairs(self) -> int:
        """Total number of logical pairs P (the identity and mirrored offsets included)."""
        return sum(self.pair_count(k) for k in range(self.volume))

    def pairs(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(in_rows, out_rows)`` (int32) of offset ``k``: views, or an ``arange`` (identity)."""
        if not 0 <= k < self.volume:
            raise IndexError(f"offset {k} out of range 0..{self.volume - 1}")
        if k == self.identity_offset:
            rows = torch.arange(self.num_in, dtype=torch.int32, device=self.in_rows.device)
            return rows, rows
        if self.is_mirrored(k):
            j = self.volume - 1 - k
            lo, hi = self.starts[j], self.starts[j + 1]
            return self.out_rows[lo:hi], self.in_rows[lo:hi]
        lo, hi = self.starts[k], self.starts[k + 1]
        return self.in_rows[lo:hi], self.out_rows[lo:hi]

    def transposed(self) -> TorchKernelMap:
        """The map of the adjoint convolution (inputs and outputs swapped; shares the tensors)."""
        return TorchKernelMap(
            self.out_rows,
            self.in_rows,
            self.starts,
            self.num_out,
            self.num_in,
            self.identity_offset,
            self.symmetric,
        )

    def to(self, device: Union[str, torch.device], non_blocking: bool = False) -> TorchKernelMap:
        """A copy on ``device``."""
        return self.apply(lambda t: t.to(device, non_blocking=non_blocking))

    def apply(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> TorchKernelMap:
        """A copy with ``fn`` applied to the index tensors (``.to``, ``.pin_memory``)."""
        return replace(self, in_rows=fn(self.in_rows), out_rows=fn(self.out_rows))

    @classmethod
    def from_geom(cls, kmap: geom.KernelMap, num_in: int, submanifold: bool) -> TorchKernelMap:
        """Converts a Rust (NumPy) kernel map into the lean form.

        Args:
            kmap: a map of :func:`ggsd.geom.kernel_map` / :func:`~ggsd.geom.transposed_kernel_map`.
            num_in: number of input sites.
            submanifold: the outputs are the input sites (stride 1, not transposed); an odd
                kernel's map is then stored symmetric (checked: otherwise stored in full).
        """
        starts = np.asarray(kmap.starts, np.int64)
        volume = kmap.volume
        num_out = int(kmap.out_coords.shape[0])
        keep = np.ones(volume, bool)
        identity, symmetric = -1, False
        centre = volume // 2
        if submanifold and volume % 2 == 1 and num_in == num_out:

            def span(k: int) -> slice:
                return slice(int(starts[k]), int(starts[k + 1]))

            rows = np.arange(num_in)
            if np.array_equal(kmap.in_rows[span(centre)], rows) and np.array_equal(
                kmap.out_rows[span(centre)], rows
            ):
                identity = centre
                keep[centre] = False
                symmetric = all(
                    np.array_equal(kmap.in_rows[span(k)], kmap.out_rows[span(volume - 1 - k)])
                    and np.array_equal(kmap.out_rows[span(k)], kmap.in_rows[span(volume - 1 - k)])
                    for k in range(centre)
                )
                if symmetric:
                    keep[centre + 1 :] = False
        counts = np.where(keep, np.diff(starts), 0)
        pair_offset = np.repeat(np.arange(volume), np.diff(starts))
        selected = keep[pair_offset]
        new_starts = (0, *(int(c) for c in np.cumsum(counts)))
        return cls(
            torch.from_numpy(np.ascontiguousarray(kmap.in_rows[selected], dtype=np.int32)),
            torch.from_numpy(np.ascontiguousarray(kmap.out_rows[selected], dtype=np.int32)),
            new_starts,
            num_in,
            num_out,
            identity,
            symmetric,
        )


# -- coordinates ------------------------------------------------------------------------------


def _coords(name: str, value: Any, device: Optional[torch.device] = None) -> torch.Tensor:
    """(M, 4) int64 copy of integer coordinates (a tensor keeps its device)."""
    if not isinstance(value, torch.Tensor):
        array = np.asarray(value)
        if not np.issubdtype(array.dtype, np.integer):
            raise TypeError(f"{name} must be an integer array, got dtype {array.dtype}")
        value = torch.from_numpy(np.ascontiguousarray(array)).to(device)
    if value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
        raise TypeError(f"{name} must be an integer array, got dtype {value.dtype}")
    if value.ndim != 2 or value.shape[1] != 4:
        raise ShapeError(f"{name} must have shape (N, 4), got {tuple(value.shape)}")
    if value.shape[0] > INT32_MAX:
        raise GeomError(f"{name} has {value.shape[0]} rows, more than int32 rows can index")
    return value.to(torch.int64)


def _first_row(name: str, coords: torch.Tensor, bad: torch.Tensor, why: str) -> GeomError:
    row = int(torch.argmax(bad.to(torch.uint8)).item())
    return GeomError(f"{name} row {row} = {coords[row].tolist()} {why}")


def _check_grid(name: str, coords: torch.Tensor, tensor_stride: int) -> None:
    if tensor_stride > 1 and coords.shape[0]:
        bad = (torch.remainder(coords[:, 1:], tensor_stride) != 0).any(dim=1)
        if bool(bad.any()):
            raise _first_row(
                name,
                coords,
                bad,
                f"is not on the tensor_stride {tensor_stride} grid "
                "(x, y, z must be multiples of it)",
            )


def pack_coords(coords: Any, *, name: str = "coords") -> torch.Tensor:
    """(M,) int64 order-preserving keys of (M, 4) integer ``[batch, x, y, z]`` rows.

    ``keys[i] < keys[j]`` exactly when row ``i`` precedes row ``j`` lexicographically.

    Raises:
        TypeError: non-integer coordinates.
        ShapeError: not (M, 4).
        GeomError: a row outside the packable range (batch ``0..=1023``, x/y/z
            ``-131072..=131070``), named by ``name`` with the row.
    """
    c = _coords(name, coords)
    if c.shape[0]:
        bad = (c[:, 0] < 0) | (c[:, 0] > BATCH_MAX)
        bad |= ((c[:, 1:] < COORD_MIN) | (c[:, 1:] > COORD_MAX)).any(dim=1)
        if bool(bad.any()):
            raise _first_row(
                name,
                c,
                bad,
                f"is outside the packable range (batch 0..={BATCH_MAX}, "
                f"x/y/z {COORD_MIN}..={COORD_MAX})",
            )
    return _pack(c)


def _pack(c: torch.Tensor) -> torch.Tensor:
    # Multiplications, not shifts: the biased batch field is negative for batches < 512.
    key = (c[:, 0] - _BATCH_BIAS) * (1 << (3 * COORD_BITS))
    key += (c[:, 1] - COORD_MIN) * (1 << (2 * COORD_BITS))
    key += (c[:, 2] - COORD_MIN) * (1 << COORD_BITS)
    key += c[:, 3] - COORD_MIN
    return key


def unpack_keys(keys: torch.Tensor) -> torch.Tensor:
    """(M, 4) int32 ``[batch, x, y, z]`` rows of (M,) keys from :func:`pack_coords`."""
    batch = (keys >> (3 * COORD_BITS)) + _BATCH_BIAS  # arithmetic shift: floor division
    axes = [((keys >> s) & _AXIS_MASK) + COORD_MIN for s in (2 * COORD_BITS, COORD_BITS, 0)]
    return torch.stack([batch, *axes], dim=1).to(torch.int32)


def downsample(coords: Any, *, tensor_stride: int = 1, stride: int = 2) -> torch.Tensor:
    """The output coordinates of a strided convolution, on the coordinates' device.

    Args:
        coords: (M, 4) integer ``[batch, x, y, z]`` at ``tensor_stride`` (torch or NumPy).
        tensor_stride: the input's tensor stride, ≥ 1.
        stride: the convolution's stride, ≥ 1.

    Returns:
        (M', 4) int32 unique ``[b, ⌊x/(t·s)⌋·t·s, …]`` rows sorted lexicographically: the rows
        and order of :func:`ggsd.geom.downsample`.

    Raises:
        GeomError: coordinates off the ``tensor_stride`` grid or outside the packable range.
    """
    ts = positive_int("tensor_stride", tensor_stride)
    s = positive_int("stride", stride)
    c = _coords("coords", coords)
    _check_grid("coords", c, ts)
    out_stride = ts * s
    if out_stride > INT32_MAX:
        raise GeomError(f"stride: tensor_stride × stride overflows: {ts} × {s}")
    snapped = c.clone()
    snapped[:, 1:] = torch.div(c[:, 1:], out_stride, rounding_mode="floor") * out_stride
    keys = pack_coords(snapped, name="coords")
    return unpack_keys(torch.unique(keys, sorted=True))


def kernel_offsets(kernel_size: int, spacing: int) -> list[tuple[int, int, int]]:
    """The ``kernel_size³`` offsets ``(dx, dy, dz)``, x fastest (``ggsd.geom.kernel_offsets``)."""
    k = kernel_size
    first = -(k - 1) // 2 if k % 2 else 0
    axis = [(first + i) * spacing for i in range(k)]
    return [(x, y, z) for z in axis for y in axis for x in axis]


# -- kernel maps ------------------------------------------------------------------------------


def build_kernel_map(
    in_coords: Any,
    out_coords: Optional[Any] = None,
    *,
    kernel_size: int = 3,
    stride: int = 1,
    dilation: int = 1,
    tensor_stride: int = 1,
) -> TorchKernelMap:
    """The kernel map of a sparse convolution, built with torch on ``in_coords``' device.

    Args:
        in_coords: (N, 4) integer ``[batch, x, y, z]`` input coordinates at ``tensor_stride``
            (any order, unique).
        out_coords: (M, 4) output coordinates on the same device. Default: ``in_coords`` for
            ``stride == 1`` (submanifold) and :func:`downsample` of them otherwise.
        kernel_size: k of the k³ kernel, 1..9.
        stride: the convolution's stride (only used for the default ``out_coords``).
        dilation: spacing of the kernel taps, in units of ``tensor_stride``.
        tensor_stride: the input's tensor stride.

    Returns:
        The pairs of :func:`ggsd.geom.kernel_map` on the same arguments, in the same order.
        The map is symmetric (half stored, identity implicit) when the kernel is odd and the
        output coordinates equal the input ones, as the Rust core decides.

    Raises:
        TypeError: non-integer coordinates or parameters.
        ShapeError: coordinates not (N, 4).
        GeomError: off-grid, unpackable or duplicated input rows, unpackable output rows,
            parameters out of range.
    """
    ts = positive_int("tensor_stride", tensor_stride)
    s = positive_int("stride", stride)
    k = positive_int("kernel_size", kernel_size, maximum=MAX_KERNEL_SIZE)
    d = positive_int("dilation", dilation)
    c_in = _coords("in_coords", in_coords)
    if out_coords is None:
        c_out = c_in if s == 1 else downsample(c_in, tensor_stride=ts, stride=s).to(torch.int64)
    else:
        c_out = _coords("out_coords", out_coords, c_in.device)
        if c_out.device != c_in.device:
            raise GeomError(
                f"out_coords are on {c_out.device} but in_coords on {c_in.device}: "
                "build a map from coordinates on one device"
            )
    return _build(c_in, c_out, k, ts, d, ("in_coords", "out_coords"))


def build_transposed_kernel_map(
    in_coords: Any,
    out_coords: Any,
    *,
    kernel_size: int = 2,
    stride: int = 2,
    dilation: int = 1,
    tensor_stride: int = 2,
) -> TorchKernelMap:
    """The kernel map of a transposed convolution from coarse ``in_coords`` to fine ``out_coords``.

    The forward map fine → coarse with inputs and outputs swapped (as
    :func:`ggsd.geom.transposed_kernel_map`); given the forward map, use
    :meth:`TorchKernelMap.transposed` instead, which looks nothing up.

    Args:
        in_coords: (N, 4) coarse input coordinates at ``tensor_stride``.
        out_coords: (M, 4) fine output coordinates at ``tensor_stride // stride``.
        kernel_size: k of the k³ kernel, 1..9.
        dilation: tap spacing in units of the output tensor stride.
        stride: the upsampling factor; must divide ``tensor_stride``.
        tensor_stride: the coarse input's tensor stride.
    """
    ts = positive_int("tensor_stride", tensor_stride)
    s = positive_int("stride", stride)
    if ts % s:
        raise GeomError(
            f"stride ({s}) must divide tensor_stride ({ts}) of a transposed convolution"
        )
    k = positive_int("kernel_size", kernel_size, maximum=MAX_KERNEL_SIZE)
    d = positive_int("dilation", dilation)
    coarse = _coords("in_coords", in_coords)
    fine = _coords("out_coords", out_coords, coarse.device)
    if fine.device != coarse.device:
        raise GeomError(f"out_coords are on {fine.device} but in_coords on {coarse.device}")
    return _build(fine, coarse, k, ts // s, d, ("out_coords", "in_coords")).transposed()


def _build(
    c_in: torch.Tensor,
    c_out: torch.Tensor,
    kernel_size: int,
    tensor_stride: int,
    dilation: int,
    names: tuple[str, str],
) -> TorchKernelMap:
    """The forward map ``c_in`` → ``c_out`` ((N, 4) and (M, 4) int64, one device)."""
    in_name, out_name = names
    _check_grid(in_name, c_in, tensor_stride)
    spacing = tensor_stride * dilation
    if spacing > INT32_MAX:
        raise GeomError(f"dilation: tensor_stride × dilation overflows int32 ({spacing})")
    offsets = kernel_offsets(kernel_size, spacing)
    volume = len(offsets)
    centre = volume // 2
    device = c_in.device
    n_in, n_out = int(c_in.shape[0]), int(c_out.shape[0])
    symmetric = kernel_size % 2 == 1 and (
        c_out is c_in or (c_out.shape == c_in.shape and torch.equal(c_out, c_in))
    )
    in_keys = pack_coords(c_in, name=in_name)
    out_keys = in_keys if symmetric else pack_coords(c_out, name=out_name)
    sorted_keys, order = torch.sort(in_keys)
    if n_in > 1:
        same = sorted_keys[1:] == sorted_keys[:-1]
        if bool(same.any()):
            at = int(torch.argmax(same.to(torch.uint8)).item())
            rows = sorted(int(order[at + j].item()) for j in (0, 1))
            raise GeomError(
                f"{in_name} rows {rows[0]} and {rows[1]} are the same site "
                f"{c_in[rows[0]].tolist()}: coordinates must be unique (voxelize first)"
            )
    order = order.to(torch.int32)
    searched = centre if symmetric else volume
    empty = torch.zeros(0, dtype=torch.int32, device=device)
    ins: list[torch.Tensor] = []
    outs: list[torch.Tensor] = []
    counts: list[int] = []
    if n_in and n_out and searched:
        lo_hi = torch.stack([c_out[:, 1:].amin(dim=0), c_out[:, 1:].amax(dim=0)]).tolist()
        step = max(1, _QUERY_BLOCK // n_out)
        for first in range(0, searched, step):
            block = offsets[first : min(searched, first + step)]
            _lookup_block(block, out_keys, c_out, sorted_keys, order, lo_hi, ins, outs, counts)
    counts += [0] * (searched - len(counts))
    starts = [0]
    for j in range(volume):
        stored = counts[j] if j < searched else 0
        starts.append(starts[-1] + stored)
    in_rows = torch.cat(ins) if ins else empty
    out_rows = torch.cat(outs) if outs else empty
    return TorchKernelMap(
        in_rows,
        out_rows,
        tuple(starts),
        n_in,
        n_out,
        centre if symmetric else -1,
        symmetric,
    )


def _lookup_block(
    block: list[tuple[int, int, int]],
    out_keys: torch.Tensor,
    c_out: torch.Tensor,
    sorted_keys: torch.Tensor,
    order: torch.Tensor,
    lo_hi: list[list[int]],
    ins: list[torch.Tensor],
    outs: list[torch.Tensor],
    counts: list[int],
) -> None:
    """Appends the pairs of the offsets ``block`` (in order) to ``ins``/``outs``/``counts``."""
    device = out_keys.device
    deltas = torch.tensor(
        [dx * (1 << (2 * COORD_BITS)) + dy * (1 << COORD_BITS) + dz for dx, dy, dz in block],
        dtype=torch.int64,
        device=device,
    )
    query = out_keys[None, :] + deltas[:, None]  # (G, M): keys of the shifted output rows
    position = torch.searchsorted(sorted_keys, query).clamp_(max=sorted_keys.shape[0] - 1)
    hit = sorted_keys[position] == query
    # A shifted row outside the packable range has no valid key (the sum carried into the next
    # field): mask those rows, only for the offsets that can leave the range for some row.
    lo, hi = lo_hi
    for g, offset in enumerate(block):
        if any(lo[a] + offset[a] < COORD_MIN or hi[a] + offset[a] > COORD_MAX for a in range(3)):
            shifted = c_out[:, 1:] + torch.tensor(offset, dtype=torch.int64, device=device)
            hit[g] &= ((shifted >= COORD_MIN) & (shifted <= COORD_MAX)).all(dim=1)
    counts += hit.sum(dim=1).tolist()
    pairs = hit.nonzero()  # row-major: grouped by offset, output rows ascending
    outs.append(pairs[:, 1].to(torch.int32))
    ins.append(order[position[hit]])


__all__ = [
    "BATCH_MAX",
    "COORD_MAX",
    "COORD_MIN",
    "TorchKernelMap",
    "build_kernel_map",
    "build_transposed_kernel_map",
    "downsample",
    "kernel_offsets",
    "pack_coords",
    "unpack_keys",
]
