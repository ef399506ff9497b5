"""Sparse convolution as gather → matmul → scatter-add over a kernel map, with its own backward.

:func:`sparse_conv` is the one compute kernel of :mod:`ggsd.nn`. Its autograd function reuses the
kernel map in the backward pass instead of saving the gathered inputs (the memory of a k³
kernel's gathers would be k³ times the input's):

* ``out[out_rows_k] += in[in_rows_k] @ W[k]``
* ``grad_in[in_rows_k] += grad_out[out_rows_k] @ W[k]ᵀ``
* ``grad_W[k] = in[in_rows_k]ᵀ @ grad_out[out_rows_k]``

The strategies (``backend``) compute these sums over the *logical* pairs of every offset
(``kmap.pairs(k)``, so a symmetric map's mirrored offsets reuse the stored pairs with in/out
swapped):

``"grouped"`` (the default on CUDA)
    The offsets are grouped by pair count (:class:`_Plan`, built once per map and cached beside
    it); each group is one gather into a padded ``(G, P_max, C)`` buffer, one ``torch.bmm`` with
    the group's ``(G, C_in, C_out)`` weights and one scatter-add of all its rows, so a layer costs
    a few launches per group instead of three per offset. Padding rows gather an appended zero
    row and scatter into an appended dump row, so they add exactly nothing.
``"stacked"`` (the default elsewhere)
    Output-stationary: the output rows whose offsets form the same set (a *pattern*: on a
    surface most sites see the same 9 neighbours of a plane) make a stack (:class:`_Stacking`,
    built once per map and cached beside it). A stack gathers its rows' p source rows side by
    side into an ``(n, p·C_in)`` matrix, chunk by chunk, and one ``mm`` with the pattern's
    ``(p·C_in, C_out)`` stacked weights sums all p offsets of every row, with no scatter-add;
    the stacked rows are put in place by one gather at the end. The backward pass does the same
    over the input side's patterns, where one gathered chunk of ``grad_out`` serves both the
    input gradient and the weight gradient of its p offsets. Rows of rare patterns go through
    the loop's per-offset sums; a map with fewer than half its rows stacked takes the loop. On
    a large map (``_MIN_PADDED_ROWS``) a row of a rare pattern joins a stack whose offsets
    contain its own, its missing offsets gathering zeros, and the chunks of a large map side
    (``_MIN_PARALLEL_ROWS``) run on the CPU's threads side by side, one chunk per thread at a
    time (:mod:`ggsd.nn.cpu_threads`), instead of each chunk split across the threads. A
    kernel above 3³ is not stacked: where its whole neighbourhood row is short (the stem's
    5³ offsets × 3 colours) it is summed densely, every output row gathering all its offsets'
    sources (an absent one reads an appended zero row) for one ``mm`` per chunk, and its weight
    gradient likewise; other such kernels take the loop.
    On a CPU this moves far less memory than the loop (no per-offset scatter-add, a deep
    reduction per matmul) and is the faster (``benchmarks/bench_sparse.py --backend``).
``"loop"``
    One ``mm`` per offset, no padding, over consecutive offsets' pairs gathered by one
    ``index_select`` and scatter-added by one ``index_add_`` per batch (:class:`_PairRun`; on
    a CPU, where a call's additions to one row happen in the call's order; elsewhere one
    ``index_add_`` per offset); the backward gathers ``grad_out[out_rows_k]`` once for both
    gradients. On a CPU a batch's buffers stay small, while a group's padded buffers carry the
    padding's extra work: there the loop is faster than the grouped strategy.
``"triton"`` (opt-in)
    The grouped plan, each group's gather, GEMM and scatter fused into one Triton kernel for the
    forward and the input gradient (:mod:`ggsd.nn.triton_conv`; CUDA, float16/bfloat16/float32);
    the weight gradient and the deterministic mode use the grouped torch code.

In the grouped and loop strategies the offset whose pairs are the identity (the centre of an
odd submanifold kernel) is one plain matmul over all rows, without gather or scatter; the
stacked strategy gathers it with the other offsets of each pattern.

Precision: with float16/bfloat16 operands (``torch.autocast``) the matmuls run in that dtype and
the scatter-add accumulates in a float32 buffer, cast to the operands' dtype once at the end;
float32/float64 operands are computed and accumulated in their own dtype.

Determinism: CUDA's floating-point ``index_add_`` is atomic, so a destination row hit by several
offsets in one launch sums in a run-dependent order. With ``deterministic`` the grouped strategy
scatters each offset of a group separately (the bmm is still grouped): within one offset every
destination row occurs at most once (a kernel map pairs an output site with at most one input
site per offset, and vice versa), so every launch is collision-free and the offsets add in a
fixed order — bitwise reproducible. The loop strategy is deterministic by the same argument
(a CPU's ``index_add_`` sorts its entries by row, stably, and adds each row's in order), and so
is the stacked one (its matmuls sum inside one call; its remaining scatters are the
loop's and one collision-free ``index_add_`` per stack into the weight gradient). On a CPU the
stacked weight gradient of a map side run in parallel parts is summed part by part, in part
order, and which part takes a chunk depends only on the thread count: reproducible at a fixed
thread count, not across thread counts. The stacked strategy adds in another order than the
loop: their results agree to rounding, not bitwise.
"""

from __future__ import annotations

import contextlib
import functools
import math
import weakref
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Iterator, Optional, Sequence

import torch

from ggsd.nn import cpu_threads, triton_conv
from ggsd.nn.sparse_tensor import TorchKernelMap

# A group of offsets is padded to its largest pair count P_max; an offset joins a group only if
# its count is >= (1 - _MAX_PADDING) · P_max, so at most this fraction of a group's rows (and of
# its gather/bmm/scatter work) is padding.
_MAX_PADDING = 0.25
# Upper bound on a group's padded rows G · P_max (a single offset above it forms its own group):
# bounds the transient (G, P_max, C) buffers, e.g. 4M rows · 96 channels · (2 + 4) bytes ≈ 2.4 GB
# for a bfloat16 product and its float32 copy, whatever the kernel volume.
_MAX_GROUP_ROWS = 1 << 22

# A set of offsets (a "pattern") is stacked when at least this many destination rows sum over
# exactly it: a stack's fixed cost (a weight gather and two calls per chunk) then stays below what
# it saves on its rows (one scatter-add per pair); rarer patterns are summed offset by offset.
_MIN_STACK_ROWS = 64
# Kernels above 3³ are not stacked: a map's stacking table has num_dst × volume entries, and for
# the 5³ stem's map (one layer, three input channels) building the patterns costs more than
# stacking saves in the training step that uses it (the dense sums below serve it instead).
_MAX_STACK_VOLUME = 27
# On a map side of at least _MIN_PADDED_ROWS rows, a row whose offsets are a subset of a
# stack's joins it when that pads at most _MAX_STACK_PADDING of its own pairs (the missing
# offsets gather zeros): the stacks then take nearly every row, and the offset-by-offset rest
# (one thread) nearly none. The stacks are chosen greedily, each the pattern whose joiners have
# the most real pairs less _PADDING_COST per padding entry. On smaller maps the padding's extra
# work costs more than the rest it saves, and there exact patterns only are stacked.
_MIN_PADDED_ROWS = 16384
_MAX_STACK_PADDING = 0.34
_PADDING_COST = 2.0
# A map side of at least this many rows sums its stacks' chunks on all the CPU's threads side
# by side, each chunk single-threaded (:mod:`ggsd.nn.cpu_threads`); a smaller one has too few
# chunks per thread to win over the threads' handoffs of the GIL, and runs its chunks one after
# another, each on all threads.
_MIN_PARALLEL_ROWS = 16384
# Elements of one gathered chunk of a stack (rows × p·C): 1 MiB of float32, so that the chunk
# is still in the core's cache when the matmul (and, in the backward, the second one) reads it.
_STACK_CHUNK = 1 << 18
# Elements (rows × (C_in + C_out)) of one batch of the offset-by-offset sums: their gather and
# products for a batch of consecutive offsets are one call each (one gather, one scatter-add of
# every pair of the batch), which bounds these buffers (e.g. 4M · 4 bytes = 16 MB) whatever
# the map's size.
_PAIR_BATCH = 1 << 22
# A kernel above _MAX_STACK_VOLUME whose whole neighbourhood row (volume · C_in elements) is at
# most this long is summed densely: every output row gathers all its offsets' sources (an
# absent neighbour reads an appended zero row) and one matmul per chunk takes them all. For
# the stem (5³ offsets, 3 colour channels: 375 elements) this is ~5× the pairs' work but one
# gather and one mm per chunk instead of 124 small products scatter-added row by row.
_MAX_DENSE_ROW = 1024

_BACKENDS = ("auto", "grouped", "loop", "stacked", "triton")
# What backend="auto" runs (set by use_implementation, for benchmarks comparing strategies);
# None: the device's default (grouped on CUDA, stacked elsewhere).
_AUTO: Optional[str] = None


class FlopCounter:
    """Matmul work of the sparse convolutions run inside :func:`count_flops`.

    Attributes:
        flops: multiply-add FLOPs, 2·rows·C_in·C_out per matmul over the logical pairs (padding
            excluded), forward only (a backward pass does twice as many).
        matmuls: ``(rows, C_in, C_out)`` of every forward matmul, in order: one per kernel offset
            with pairs (logical pair count; the identity offset counts every input row).
    """

    def __init__(self) -> None:
        self.flops = 0
        self.matmuls: list[tuple[int, int, int]] = []


_COUNTER: Optional[FlopCounter] = None


@contextlib.contextmanager
def count_flops() -> Iterator[FlopCounter]:
    """Records the forward matmuls of the sparse convolutions run in the block (benchmarks)."""
    global _COUNTER
    previous, _COUNTER = _COUNTER, FlopCounter()
    try:
        yield _COUNTER
    finally:
        _COUNTER = previous


def _add_flops(rows: int, c_in: int, c_out: int) -> None:
    if _COUNTER is not None and rows:
        _COUNTER.flops += 2 * rows * c_in * c_out
        _COUNTER.matmuls.append((rows, c_in, c_out))


@contextlib.contextmanager
def use_implementation(name: str) -> Iterator[None]:
    """Runs the block with ``backend="auto"`` meaning ``name`` (``"grouped"``, ``"loop"``, …).

    For benchmarks comparing the strategies on a whole network; ``"auto"`` keeps the default.
    Process-wide (not thread-local): do not run two such blocks concurrently.
    """
    global _AUTO
    if name not in _BACKENDS:
        raise ValueError(f"implementation must be one of {_BACKENDS}, got {name!r}")
    previous = _AUTO
    _AUTO = previous if name == "auto" else name
    try:
        yield
    finally:
        _AUTO = previous


# -- the per-map plan ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Group:
    """Offsets of similar pair count, padded to one length P.

    Attributes:
        offsets: (G,) kernel offsets, ascending (the order their products are added in).
        counts: (G,) logical pair count of each offset (<= P).
        offset_index: (G,) int64 ``offsets`` on the map's device (selects the group's weights).
        in_rows: (G, P) input rows in the map's index dtype, padded with ``num_in``.
        out_rows: (G, P) output rows in the map's index dtype, padded with ``num_out``.
        count_tensor: (G,) int64 ``counts`` on the map's device (the Triton kernel's masks).
    """

    offsets: tuple[int, ...]
    counts: tuple[int, ...]
    offset_index: torch.Tensor
    in_rows: torch.Tensor
    out_rows: torch.Tensor
    count_tensor: torch.Tensor


@dataclass
class _Plan:
    """What :func:`sparse_conv` derives from one kernel map, once.

    Attributes:
        counts: (K,) logical pairs per offset (the identity offset: ``num_in``).
        pairs: ``(k, in_rows, out_rows)`` of every non-empty offset but the identity (views of the
            map's tensors, a mirrored offset's being its partner's swapped; on the CPU views of
            ``run``, the map's int64 copy).
        params: the grouping constants the groups were built with.
        groups: the grouped strategy's padded index tensors, built on first use.
        stackings: the stacked strategy's plans, by ``transpose`` (False: the sums into the
            outputs; True: into the inputs, for the input gradient), built on first use.
        table: the dense sums' ``(num_out, volume)`` int32 source rows (``num_in``: none),
            built on first use.
        run: ``pairs`` concatenated (the loop's sums): built with the plan on the CPU, else
            on first use.
    """

    counts: tuple[int, ...]
    pairs: list[tuple[int, torch.Tensor, torch.Tensor]]
    params: tuple[float, int] = (0.0, 0)
    groups: Optional[list[_Group]] = field(default=None)
    stackings: dict[bool, _Stacking] = field(default_factory=dict)
    table: Optional[torch.Tensor] = None
    run: Optional[_PairRun] = None

    def pair_run(self) -> _PairRun:
        """``pairs`` as one :class:`_PairRun` (built once)."""
        if self.run is None:
            self.run = _PairRun.of(self.pairs)
        return self.run


# id(kmap) → plan; an entry is dropped when its map is garbage-collected (weakref.finalize), so a
# recycled id never finds a stale plan. The maps are frozen dataclasses shared by every layer
# with the same key, so a training step builds each plan once per batch, not once per layer.
_PLANS: dict[int, _Plan] = {}


def _plan(kmap: TorchKernelMap) -> _Plan:
    key = id(kmap)
    found = _PLANS.get(key)
    if found is not None:
        return found
    identity = kmap.identity_offset
    counts = []
    pairs = []
    for k in range(kmap.volume):
        if k == identity:
            counts.append(kmap.num_in)
            continue
        in_rows, out_rows = kmap.pairs(k)
        counts.append(int(in_rows.shape[0]))
        if in_rows.shape[0]:
            pairs.append((k, in_rows, out_rows))
    plan = _Plan(tuple(counts), pairs)
    if kmap.in_rows.device.type == "cpu":
        # The CPU's index_add_ is about twice as slow with int32 indices: one int64 copy of the
        # map, concatenated (the loop's run), the pairs views of it.
        plan.run = _PairRun.of(pairs)
        plan.pairs = plan.run.views()
    try:
        weakref.finalize(kmap, _PLANS.pop, key, None)
    except TypeError:  # not weak-referenceable (e.g. a __slots__ subclass): recompute per call
        return plan
    _PLANS[key] = plan
    return plan


def _groups(plan: _Plan, kmap: TorchKernelMap) -> list[_Group]:
    """The plan's groups for the current ``_MAX_PADDING`` / ``_MAX_GROUP_ROWS``."""
    params = (_MAX_PADDING, _MAX_GROUP_ROWS)
    if plan.groups is not None and plan.params == params:
        return plan.groups
    by_size = sorted(plan.pairs, key=lambda p: (-p[1].shape[0], p[0]))
    groups = []
    i = 0
    while i < len(by_size):
        size = int(by_size[i][1].shape[0])
        j = i + 1
        while (
            j < len(by_size)
            and by_size[j][1].shape[0] >= (1.0 - _MAX_PADDING) * size
            and (j - i + 1) * size <= _MAX_GROUP_ROWS
        ):
            j += 1
        groups.append(_make_group(sorted(by_size[i:j], key=lambda p: p[0]), size, kmap))
        i = j
    plan.groups, plan.params = groups, params
    return groups


def _make_group(
    members: list[tuple[int, torch.Tensor, torch.Tensor]], size: int, kmap: TorchKernelMap
) -> _Group:
    counts = tuple(int(p[1].shape[0]) for p in members)
    first = members[0][1]
    pad_in = torch.full((size,), kmap.num_in, dtype=first.dtype, device=first.device)
    pad_out = torch.full((size,), kmap.num_out, dtype=first.dtype, device=first.device)
    parts_in, parts_out = [], []
    for (_, in_rows, out_rows), n in zip(members, counts):
        parts_in += [in_rows.to(first.dtype), pad_in[: size - n]]
        parts_out += [out_rows.to(first.dtype), pad_out[: size - n]]
    offsets = tuple(p[0] for p in members)
    # One small host-to-device copy, from page-locked memory so that it does not wait for the
    # device's queue (a pageable copy would synchronize the stream).
    cuda = first.device.type == "cuda"
    small = torch.tensor([offsets, counts], dtype=torch.int64, pin_memory=cuda)
    small = small.to(first.device, non_blocking=True)
    return _Group(
        offsets,
        counts,
        small[0],
        torch.cat(parts_in).view(len(members), size),
        torch.cat(parts_out).view(len(members), size),
        small[1],
    )


@dataclass(frozen=True)
class _PairRun:
    """A list of every offset's pairs ``(k, first_rows, second_rows)``, concatenated in order.

    The offset-by-offset sums read it in batches of consecutive offsets (:meth:`batches`): one
    gather and one scatter-add per batch instead of one of each per offset.

    Attributes:
        offsets: the offsets, in the list's order.
        sizes: each offset's pair count (> 0).
        first, second: (P,) int64 every offset's first / second rows, one offset after another.
    """

    offsets: tuple[int, ...]
    sizes: tuple[int, ...]
    first: torch.Tensor
    second: torch.Tensor

    @staticmethod
    def of(pairs: list[tuple[int, torch.Tensor, torch.Tensor]]) -> _PairRun:
        pairs = [p for p in pairs if p[1].shape[0]]
        if not pairs:
            empty = torch.zeros(0, dtype=torch.int64)
            return _PairRun((), (), empty, empty)
        return _PairRun(
            tuple(k for k, _, _ in pairs),
            tuple(int(first.shape[0]) for _, first, _ in pairs),
            torch.cat([first for _, first, _ in pairs]).long(),
            torch.cat([second for _, _, second in pairs]).long(),
        )

    def views(self) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
        """The pair list again, each offset's rows views of ``first`` / ``second``."""
        firsts, seconds = self.first.split(self.sizes), self.second.split(self.sizes)
        return list(zip(self.offsets, firsts, seconds))

    def batches(self, width: int) -> Iterator[tuple[int, int, tuple[int, ...], tuple[int, ...]]]:
        """``(start, end, offsets, sizes)`` of consecutive offsets, in order.

        A batch's pairs times ``width`` (the elements of one pair's buffers) stay within
        ``_PAIR_BATCH``, or it is one offset.
        """
        limit = max(1, _PAIR_BATCH // max(1, width))
        i, start = 0, 0
        while i < len(self.sizes):
            j, rows = i + 1, self.sizes[i]
            while j < len(self.sizes) and rows + self.sizes[j] <= limit:
                rows += self.sizes[j]
                j += 1
            yield start, start + rows, self.offsets[i:j], self.sizes[i:j]
            i, start = j, start + rows


@dataclass(frozen=True)
class _Stack:
    """Destination rows that sum over the same offsets, their source rows side by side.

    Attributes:
        offsets: (p,) int64 kernel offsets of the columns of ``sources``.
        start: position of the stack's first row in :attr:`_Stacking.order`.
        sources: (n, p) int64; ``sources[r, j]`` is the source row that offset ``offsets[j]``
            pairs with the destination row ``order[start + r]`` (0 where it pairs with none:
            a padding entry).
        padding: int64 positions in ``sources.view(-1)`` of the padding entries, ascending
            (a row whose offsets are a subset of the stack's), or None: none.
    """

    offsets: torch.Tensor
    start: int
    sources: torch.Tensor
    padding: Optional[torch.Tensor] = None
    _chunks: dict[int, list[_Chunk]] = field(default_factory=dict, compare=False, repr=False)

    def chunks(self, step: int, order: torch.Tensor) -> list[_Chunk]:
        """The stack's rows in chunks of ``step`` (``order`` is its stacking's).

        Cached per step (a map serves several layers of the same widths, every training step),
        so the sums' loops slice nothing; a mirrored stack shares its twin's (the same sources
        and rows).
        """
        found = self._chunks.get(step)
        if found is None:
            n, p, start = self.sources.shape[0], self.sources.shape[1], self.start
            bounds = [(a, min(n, a + step)) for a in range(0, n, step)]
            padding = self.padding
            cuts = [0] * (len(bounds) + 1)
            if padding is not None:
                ends = torch.tensor([b * p for _, b in bounds], device=padding.device)
                cuts[1:] = torch.searchsorted(padding, ends).tolist()
            found = []
            for i, (a, b) in enumerate(bounds):
                pads = None
                if padding is not None and cuts[i + 1] > cuts[i]:
                    # Positions within the chunk's own sources (the padding's are the stack's).
                    pads = padding[cuts[i] : cuts[i + 1]] - a * p
                sources = self.sources[a:b].view(-1)
                found.append(_Chunk(a, b, sources, order[start + a : start + b], pads))
            self._chunks[step] = found
        return found


@dataclass(frozen=True)
class _Chunk:
    """Rows ``a:b`` of a :class:`_Stack`.

    Attributes:
        sources: ((b - a)·p,) the rows' source rows, row-major.
        rows: (b - a,) the destination rows.
        pads: positions in ``sources`` of padding entries (zeroed after the gather,
            :meth:`_Gathers.chunk`), or None.
    """

    a: int
    b: int
    sources: torch.Tensor
    rows: torch.Tensor
    pads: Optional[torch.Tensor]


@dataclass(frozen=True)
class _Stacking:
    """The stacked strategy's plan of the sums into one side of a kernel map.

    A destination row ``d`` sums ``source[s] @ W[k]`` over its pairs ``(s, k)``. The rows whose
    offsets form the same set (a pattern shared by at least ``_MIN_STACK_ROWS`` rows) make a
    :class:`_Stack`: gathering their sources side by side gives an ``(n, p·C_in)`` matrix, and
    one matmul with the ``(p·C_in, C_out)`` stack of the pattern's weights sums all p offsets of
    every row, with no scatter. On a large map a stack also takes rows whose offsets are a
    subset of its own (padding entries, which gather zeros; ``_MIN_PADDED_ROWS``). The other
    rows ("the rest") are summed offset by offset.

    Attributes:
        stacks: the stacks, at consecutive positions of ``order`` from 0.
        order: (num_dst,) int64 destination rows, the stacks' rows first, then the rest.
        position: (num_dst,) int64 inverse of ``order``: ``order[position[d]] == d``.
        rest: position of the first row of the rest (``num_dst`` if none).
        run: the rest's pairs ``(k, source_rows, destination_rows)`` (int64), per offset, ``k``
            ascending, concatenated.
    """

    stacks: list[_Stack]
    order: torch.Tensor
    position: torch.Tensor
    rest: int
    run: _PairRun

    @functools.cached_property
    def pairs(self) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
        """The rest's pairs per offset (views of ``run``'s rows)."""
        return self.run.views()

    @functools.cached_property
    def stacked_offsets(self) -> torch.Tensor:
        """(Σ p,) int64 every stack's offsets, stack after stack."""
        return torch.cat([stack.offsets for stack in self.stacks])

    @functools.cached_property
    def widths(self) -> list[int]:
        """Each stack's offset count p."""
        return [int(stack.offsets.shape[0]) for stack in self.stacks]

    @property
    def mostly_stacked(self) -> bool:
        """Whether at least half the destination rows are in stacks (else the loop is faster)."""
        return 2 * self.rest >= self.order.shape[0]

    def mirrored(self, volume: int) -> _Stacking:
        """The same rows with offset ``k`` read as ``volume - 1 - k`` (a symmetric map's twin)."""
        stacks = [replace(s, offsets=volume - 1 - s.offsets) for s in self.stacks]
        run = _PairRun.of([(volume - 1 - k, src, dst) for k, src, dst in reversed(self.pairs)])
        return _Stacking(stacks, self.order, self.position, self.rest, run)


def _stacking(plan: _Plan, kmap: TorchKernelMap, transpose: bool) -> _Stacking:
    """The plan's stacking of the sums into the outputs (``transpose``: into the inputs)."""
    found = plan.stackings.get(transpose)
    if found is not None:
        return found
    if transpose and getattr(kmap, "symmetric", False):
        # Offset k pairs (i, o) exactly when its twin pairs (o, i): the input side's table is
        # the output side's with the offsets mirrored.
        stacking = _stacking(plan, kmap, False).mirrored(kmap.volume)
    else:
        pairs = [(k, o, i) if transpose else (k, i, o) for k, i, o in plan.pairs]
        if kmap.identity_offset >= 0:
            rows = torch.arange(kmap.num_in, device=kmap.in_rows.device)
            pairs.append((kmap.identity_offset, rows, rows))
        num_dst = kmap.num_in if transpose else kmap.num_out
        stacking = _build_stacking(pairs, num_dst, kmap.volume, kmap.in_rows.device)
    plan.stackings[transpose] = stacking
    return stacking


def _stacked(plan: _Plan, kmap: TorchKernelMap, transpose: bool) -> Optional[_Stacking]:
    """The stacking the stacked strategy sums over, or None where it takes the loop."""
    if kmap.volume > _MAX_STACK_VOLUME:
        return None
    stacking = _stacking(plan, kmap, transpose)
    return stacking if stacking.mostly_stacked else None


def _dense_table(plan: _Plan, kmap: TorchKernelMap, c_in: int) -> Optional[torch.Tensor]:
    """The source-row table the stacked strategy sums densely over, or None (not such a kernel).

    ``table[o, k]`` is the input row that offset ``k`` pairs with output ``o``, ``num_in`` where
    none does (the zero row appended to the source).
    """
    if kmap.volume <= _MAX_STACK_VOLUME or kmap.volume * c_in > _MAX_DENSE_ROW:
        return None
    if plan.table is None:
        # int32 (the maps' row dtype; index_select takes it): 15 MB for a 30k-site stem map.
        device = kmap.in_rows.device
        table = torch.full(
            (kmap.num_out, kmap.volume), kmap.num_in, dtype=torch.int32, device=device
        )
        for k, in_rows, out_rows in plan.pairs:
            table[out_rows, k] = in_rows.int()
        if kmap.identity_offset >= 0:
            table[:, kmap.identity_offset] = torch.arange(
                kmap.num_in, dtype=torch.int32, device=device
            )
        plan.table = table
    return plan.table


def _build_stacking(
    pairs: list[tuple[int, torch.Tensor, torch.Tensor]],
    num_dst: int,
    volume: int,
    device: torch.device,
) -> _Stacking:
    """A :class:`_Stacking` from every offset's ``(k, source_rows, destination_rows)``."""
    # by_offset[k, d]: the source row that offset k pairs with destination d, or -1 (int32 as
    # the maps' rows). The pattern of d is the set bits of its words (62 offsets per int64); a
    # destination occurs at most once per offset, so the additions set distinct bits.
    by_offset = torch.full((volume, num_dst), -1, dtype=torch.int32, device=device)
    words = [
        torch.zeros(num_dst, dtype=torch.int64, device=device) for _ in range(-(-volume // 62))
    ]
    for k, src, dst in pairs:
        dst = dst.long()
        by_offset[k, dst] = src.int()
        words[k // 62].index_add_(0, dst, torch.ones_like(dst) << (k % 62))
    table = by_offset.t().contiguous()  # [d, k]: one destination's sources are one row
    inverse, counts = _unique_rows(words)
    masks = torch.stack(words)  # (words, num_dst)
    empty = (masks == 0).all(0)
    if len(words) == 1 and _MAX_STACK_PADDING > 0 and num_dst >= _MIN_PADDED_ROWS:
        unique_masks = torch.zeros(counts.shape[0], dtype=torch.int64, device=device)
        unique_masks[inverse] = words[0]
        mask_stack = _merge_patterns(unique_masks.cpu(), counts.cpu(), volume).to(device)
        group = mask_stack[inverse]
        group = torch.where(empty, -1, group)
    else:
        group = torch.where((counts[inverse] >= _MIN_STACK_ROWS) & ~empty, inverse, -1)
    rest_id = int(group.max()) + 1 if group.numel() else 0
    group = torch.where(group < 0, rest_id, group)
    order = torch.argsort(group, stable=True)
    sizes = torch.bincount(group, minlength=rest_id + 1).tolist()
    stacks, start = [], 0
    for size in sizes[:-1]:
        if size:
            rows = table.index_select(0, order[start : start + size])
            offsets = ((rows >= 0).any(0)).nonzero().squeeze(1)
            sources = rows.index_select(1, offsets).long()
            pad = sources < 0
            padding = None
            if bool(pad.any()):
                padding = pad.view(-1).nonzero().squeeze(1)
                sources.clamp_(min=0)
            stacks.append(_Stack(offsets, start, sources, padding))
            start += size
    rest_rows = order[start:]
    rest = table.index_select(0, rest_rows).t()
    # The rest's pairs, offset-major (nonzero's row-major order), destinations ascending.
    k_index, r_index = (rest >= 0).nonzero(as_tuple=True)
    per_offset = torch.bincount(k_index, minlength=volume).tolist()
    rest_pairs = []
    for k, rs in enumerate(r_index.split(per_offset)):
        if rs.shape[0]:
            rest_pairs.append((k, rest[k, rs].long(), rest_rows[rs]))
    position = torch.empty_like(order)
    position[order] = torch.arange(num_dst, device=device)
    return _Stacking(stacks, order, position, start, _PairRun.of(rest_pairs))


# The padded stacks' candidate patterns: the most frequent distinct ones (bounds the greedy
# search's (patterns × candidates) tables, e.g. 4,000 × 512 × 8 bytes ≈ 16 MB each).
_MAX_CANDIDATES = 512


def _merge_patterns(masks: torch.Tensor, counts: torch.Tensor, volume: int) -> torch.Tensor:
    """The stack of each distinct pattern, -1 for the rest: greedy padded stacks.

    ``masks``: (U,) int64 distinct patterns (bit k: offset k), ``counts``: (U,) their rows, on
    the CPU. Each step stacks the candidate whose joiners (the patterns not yet stacked whose
    offsets it contains, each padded at most ``_MAX_STACK_PADDING`` of its own pair count)
    score highest: their real pairs less ``_PADDING_COST`` per padding entry, among candidates
    with at least ``_MIN_STACK_ROWS`` joining rows. Deterministic (ties: the lowest index).
    """
    bits = torch.zeros_like(masks)
    for k in range(volume):
        bits += (masks >> k) & 1
    by_count = torch.argsort(counts, descending=True, stable=True)[:_MAX_CANDIDATES]
    candidates, candidate_bits = masks[by_count], bits[by_count]
    subset = (masks[:, None] & ~candidates[None, :]) == 0  # [m, c]: m's offsets within c's
    pad = candidate_bits[None, :] - bits[:, None]
    allowed = subset & (pad <= (_MAX_STACK_PADDING * bits[:, None]).floor())
    score = torch.where(allowed, counts[:, None] * (bits[:, None] - _PADDING_COST * pad), 0)
    score = score.double()
    rows = torch.where(allowed, counts[:, None], 0)
    total_score, total_rows = score.sum(0), rows.sum(0)
    assign = torch.full_like(masks, -1)
    left = torch.ones(masks.shape[0], dtype=torch.bool)
    stack = 0
    while True:
        eligible = total_rows >= _MIN_STACK_ROWS
        if not bool(eligible.any()):
            break
        j = int(torch.where(eligible, total_score, -math.inf).argmax())
        members = allowed[:, j] & left  # not empty: total_rows[j] counts exactly these rows
        assign[members] = stack
        stack += 1
        left &= ~members
        total_score -= score[members].sum(0)
        total_rows -= rows[members].sum(0)
    return assign


def _unique_rows(words: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """``inverse`` and ``counts`` of the distinct rows of the columns ``words`` (int64)."""
    _, inverse, counts = torch.unique(words[0], return_inverse=True, return_counts=True)
    for word in words[1:]:
        # Renumber (row id, next word) pairs: ids stay below the row count, no overflow.
        _, next_id = torch.unique(word, return_inverse=True)
        _, inverse, counts = torch.unique(
            inverse * (int(next_id.max()) + 1) + next_id, return_inverse=True, return_counts=True
        )
    return inverse, counts


# -- the sums -----------------------------------------------------------------------------------


def _accumulator_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 for 16-bit operands (the scatter's many additions), else the operands' dtype."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


# Whether CUDA's matmuls take out_dtype (16-bit operands, a float32 result straight from cuBLAS's
# float32 accumulator, without a 16-bit round trip and a cast); cleared on the first refusal.
_OUT_DTYPE_MATMUL = {"cuda": True}


def _matmul(a: torch.Tensor, b: torch.Tensor, acc: torch.dtype) -> torch.Tensor:
    """``a @ b`` (2-D mm or 3-D bmm) as ``acc``: the accumulator's dtype."""
    matmul = torch.bmm if a.ndim == 3 else torch.mm
    if acc != a.dtype and _OUT_DTYPE_MATMUL.get(a.device.type, False):
        try:
            return matmul(a, b, out_dtype=acc)
        except (RuntimeError, TypeError, NotImplementedError):
            _OUT_DTYPE_MATMUL[a.device.type] = False
    return matmul(a, b).to(acc)


def _with_zero_row(x: torch.Tensor) -> torch.Tensor:
    """(M + 1, C): ``x`` and a zero row at index M (what padding rows gather)."""
    return torch.cat([x, x.new_zeros(1, x.shape[1])])


def _identity_start(
    source: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    rows: int,
    transpose: bool,
    dump_row: bool,
) -> torch.Tensor:
    """(rows (+ 1 with ``dump_row``), C_out) accumulator holding the identity offset's product."""
    c_out = weight.shape[1] if transpose else weight.shape[2]
    acc = _accumulator_dtype(source.dtype)
    identity = kmap.identity_offset
    if identity < 0:
        return source.new_zeros((rows + dump_row, c_out), dtype=acc)
    w = weight[identity].t() if transpose else weight[identity]
    # Every site pairs with itself: no gather, no scatter.
    if not dump_row:
        return _matmul(source, w, acc)
    out = source.new_empty((rows + 1, c_out), dtype=acc)
    out[rows:].zero_()
    if acc == source.dtype:
        torch.mm(source, w, out=out[:rows])
    else:
        out[:rows].copy_(_matmul(source, w, acc))
    return out


class _Scratch:
    """Buffers for one call's per-offset (or per-chunk) gathers and products, reused.

    Each numbered slot is allocated once and grown only for a larger use, instead of once per
    batch or chunk: a fresh CPU allocation of that size comes back as untouched pages, whose
    first writes cost more than the copy itself. A slot's contents are valid until the slot's
    next use. On other devices (CUDA's caching allocator already reuses memory) every use
    allocates.

    Args:
        device: where the buffers live.
        elements: elements every slot is allocated for at least.
    """

    def __init__(self, device: torch.device, elements: int = 0) -> None:
        self.device = device
        self.enabled = device.type == "cpu"
        self.elements = elements
        self.buffers: dict[int, torch.Tensor] = {}

    def _take(self, slot: int, rows: int, cols: int, dtype: torch.dtype) -> torch.Tensor:
        size = rows * cols
        buf = self.buffers.get(slot)
        if buf is None or buf.dtype != dtype or buf.numel() < size:
            size_for = max(size, self.elements)
            buf = torch.empty(size_for, dtype=dtype, device=self.device)
            self.buffers[slot] = buf
        return buf[:size].view(rows, cols)

    def empty(self, slot: int, rows: int, cols: int, dtype: torch.dtype) -> torch.Tensor:
        """An uninitialised ``(rows, cols)`` buffer in slot ``slot``."""
        if not self.enabled:
            return torch.empty((rows, cols), dtype=dtype, device=self.device)
        return self._take(slot, rows, cols, dtype)

    def gather(self, slot: int, source: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """``source.index_select(0, rows)``, into slot ``slot``."""
        if not self.enabled:
            return source.index_select(0, rows)
        out = self._take(slot, rows.shape[0], source.shape[1], source.dtype)
        return torch.index_select(source, 0, rows, out=out)


def _sum_loop(
    source: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    plan: _Plan,
    rows: int,
    transpose: bool,
) -> torch.Tensor:
    """``out[o] += source[i] @ W[k]`` offset by offset (``transpose``: i ↔ o and Wᵀ).

    Returns the (rows, C_out) accumulator.
    """
    out = _identity_start(source, weight, kmap, rows, transpose, dump_row=False)
    oriented = weight.transpose(1, 2) if transpose else weight
    _sum_run(out, source, oriented, plan.pair_run(), transpose, _Scratch(source.device))
    return out


def _sum_run(
    out: torch.Tensor,
    source: torch.Tensor,
    oriented: torch.Tensor,
    run: _PairRun,
    swap: bool,
    scratch: _Scratch,
) -> None:
    """``out[d] += source[s] @ oriented[k]`` over the run's pairs ``(s, d)``, offset by offset.

    ``(s, d)`` are a pair's (first, second) rows, or with ``swap`` (second, first). Per batch of
    offsets: one gather of every pair's source row, one matmul per offset into the batch's
    products, one scatter-add of them (:func:`_scatter_add`).
    """
    sources, destinations = (run.second, run.first) if swap else (run.first, run.second)
    weights = oriented.unbind(0)
    for a, b, offsets, sizes in run.batches(source.shape[1] + oriented.shape[2]):
        blocks = scratch.gather(0, source, sources[a:b]).split(sizes)
        _add_products(out, destinations[a:b], blocks, weights, offsets, sizes, scratch)


def _add_products(
    out: torch.Tensor,
    rows: torch.Tensor,
    blocks: Sequence[torch.Tensor],
    weights: Sequence[torch.Tensor],
    offsets: tuple[int, ...],
    sizes: tuple[int, ...],
    scratch: _Scratch,
) -> None:
    """``out[rows] += [blocks[j] @ weights[offsets[j]]]_j``: one batch's products, scattered.

    The products are written side by side into scratch slot 1, then scatter-added at once.
    """
    products = scratch.empty(1, sum(sizes), weights[0].shape[1], out.dtype)
    for k, x, y in zip(offsets, blocks, products.split(sizes)):
        _mm_into(y, x, weights[k])
    _scatter_add(out, rows, products, sizes)


def _scatter_add(
    out: torch.Tensor, rows: torch.Tensor, values: torch.Tensor, sizes: tuple[int, ...]
) -> None:
    """``out[rows] += values``, where a row occurs at most once in each block of ``sizes``.

    On a CPU one ``index_add_`` adds the whole batch: it sorts the entries by row (a stable
    sort) and adds each row's in their order, the blocks' order, deterministically. On other
    devices ``index_add_`` is atomic (a row occurring twice in one call sums in any order), so
    each block is one collision-free call, in order.
    """
    if out.device.type == "cpu":
        out.index_add_(0, rows, values)
        return
    for r, v in zip(rows.split(sizes), values.split(sizes)):
        out.index_add_(0, r, v)


def _sum_grouped(
    source: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    plan: _Plan,
    rows: int,
    transpose: bool,
    deterministic: bool,
    fused: bool = False,
) -> torch.Tensor:
    """As :func:`_sum_loop`, one gather, bmm and scatter per group of offsets.

    ``fused``: each group is one Triton kernel instead (:mod:`ggsd.nn.triton_conv`).
    """
    out = _identity_start(source, weight, kmap, rows, transpose, dump_row=True)
    acc = out.dtype
    groups = _groups(plan, kmap)
    if not groups:
        return out
    padded = source if fused else _with_zero_row(source)
    c_in = source.shape[1]
    for group in groups:
        src, dst = (group.out_rows, group.in_rows) if transpose else (group.in_rows, group.out_rows)
        g, p = src.shape
        w = weight.index_select(0, group.offset_index)
        if transpose:
            w = w.transpose(1, 2)
        if fused:
            triton_conv.gather_mm_scatter(out, source, w, src, dst, group.count_tensor)
            continue
        gathered = padded.index_select(0, src.reshape(-1)).view(g, p, c_in)
        products = _matmul(gathered, w, acc)
        if deterministic:
            # One collision-free index_add_ per offset (see the module docstring), fixed order.
            for i, n in enumerate(group.counts):
                out.index_add_(0, dst[i, :n], products[i, :n])
        else:
            out.index_add_(0, dst.reshape(-1), products.view(g * p, -1))
    return out


def _mm_into(out: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """``out = a @ b`` in ``out``'s dtype (the accumulator's; a cast when the operands differ)."""
    if out.dtype == a.dtype:
        torch.mm(a, b, out=out)
    else:
        out.copy_(_matmul(a, b, out.dtype))


def _add_mm(out: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """``out += a @ b`` in ``out``'s dtype (the accumulator's)."""
    if out.dtype == a.dtype:
        out.addmm_(a, b)
    else:
        out.add_(_matmul(a, b, out.dtype))


def _sum_stacked(
    source: torch.Tensor, weight: torch.Tensor, stacking: _Stacking, transpose: bool
) -> torch.Tensor:
    """``out[d] = Σ source[s] @ W[k]`` over the pairs ``(s, k)`` of every destination ``d``.

    ``transpose``: ``W[k]ᵀ`` (the input gradient, over the input side's stacking). Returns the
    (num_dst, C_out) accumulator.
    """
    oriented = weight.transpose(1, 2) if transpose else weight
    c_out = oriented.shape[2]
    acc = _accumulator_dtype(source.dtype)
    num_dst = stacking.order.shape[0]
    stacked = source.new_empty((num_dst, c_out), dtype=acc)
    items = _stack_items(stacking, oriented)
    views = _row_views(stacked, items)

    def part(_: int, work: Sequence[tuple[_Chunk, torch.Tensor, torch.Tensor]]) -> None:
        gathers = _Gathers(source)
        for chunk, w, out in work:
            _mm_into(out, gathers.chunk(chunk), w)

    work = [(chunk, w, v) for (_, chunk, w), v in zip(items, views)]
    _chunk_parts(part, work, source, num_dst)
    stacked[stacking.rest :].zero_()
    out = stacked.index_select(0, stacking.position)
    _sum_run(out, source, oriented, stacking.run, False, _Scratch(source.device))
    return out


def _stack_items(
    stacking: _Stacking, oriented: torch.Tensor
) -> list[tuple[int, _Chunk, torch.Tensor]]:
    """``(stack index, chunk, stacked weights)`` of every chunk, in row order.

    ``oriented`` is the (K, C_in, C_out) weight as the sums read it; a stack of p offsets
    multiplies its chunks' ``(rows, p·C_in)`` gathers by ``(p·C_in, C_out)``.
    """
    c_in, c_out = oriented.shape[1], oriented.shape[2]
    if not stacking.stacks:
        return []
    # Every stack's weights in one gather (a call per stack costs more than its copy), from a
    # contiguous copy of a transposed weight when the gather reads more than the whole weight.
    offsets = stacking.stacked_offsets
    if not oriented.is_contiguous() and offsets.shape[0] > oriented.shape[0]:
        oriented = oriented.contiguous()
    weights = oriented.index_select(0, offsets).split(stacking.widths)
    items = []
    for i, (stack, w) in enumerate(zip(stacking.stacks, weights)):
        p = stack.sources.shape[1]
        step = max(1, _STACK_CHUNK // (p * c_in))
        w = w.view(p * c_in, c_out)
        items += [(i, chunk, w) for chunk in stack.chunks(step, stacking.order)]
    return items


def _row_views(
    stacked: torch.Tensor, items: list[tuple[int, _Chunk, torch.Tensor]]
) -> tuple[torch.Tensor, ...]:
    """The rows of ``stacked`` each chunk of ``items`` writes (one split, not a slice each)."""
    sizes = [chunk.b - chunk.a for _, chunk, _ in items]
    sizes.append(stacked.shape[0] - sum(sizes))
    return stacked.split(sizes)[:-1]


class _Gathers:
    """One part's gather buffer for rows of ``source``, with its views by shape.

    A chunk's gather is then one ``index_select`` into a view made once per shape (a stack's
    chunks share one), not three calls per chunk: with the parts of :mod:`cpu_threads` side by
    side every call into PyTorch takes the GIL. A view's contents are valid until the next
    gather.
    """

    def __init__(self, source: torch.Tensor) -> None:
        self.source = source
        self.width = source.shape[1]
        self.buffer: Optional[torch.Tensor] = None
        self.views: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}

    def _views(self, key: tuple[int, int], rows: int, cols: int) -> tuple[torch.Tensor, ...]:
        """``(flat, second)``, made once per ``key``.

        ``flat``: the buffer's first ``rows`` rows of ``source``'s width; ``second``: that as
        ``cols`` wide rows, or its transpose for ``cols`` = 0.
        """
        found = self.views.get(key)
        if found is None:
            size = rows * self.width
            if self.buffer is None or self.buffer.numel() < size:
                self.buffer = self.source.new_empty(max(size, _STACK_CHUNK))
                self.views.clear()
            flat = self.buffer[:size].view(rows, self.width)
            found = (flat, flat.view(cols, -1) if cols else flat.t())
            self.views[key] = found
        return found

    def chunk(self, chunk: _Chunk) -> torch.Tensor:
        """(b - a, p·C): the chunk's source rows side by side, padding entries zero."""
        n = chunk.sources.shape[0]
        flat, wide = self._views((n, chunk.b - chunk.a), n, chunk.b - chunk.a)
        torch.index_select(self.source, 0, chunk.sources, out=flat)
        if chunk.pads is not None:
            flat.index_fill_(0, chunk.pads, 0)
        return wide

    def rows(self, rows: torch.Tensor) -> torch.Tensor:
        """(C, n) ``source[rows]ᵀ``."""
        n = rows.shape[0]
        flat, transposed = self._views((n, 0), n, 0)
        torch.index_select(self.source, 0, rows, out=flat)
        return transposed


def _chunk_parts(
    fn: Callable[[int, Sequence[Any]], Any], work: list, like: torch.Tensor, rows: int
) -> list:
    """``fn`` over the chunks ``work`` of a map side of ``rows`` rows, in parts.

    Split across the CPU's threads where that side has at least ``_MIN_PARALLEL_ROWS`` rows
    (:func:`cpu_threads.run_parts`), else (or on another device) one part.
    """
    if like.device.type != "cpu" or rows < _MIN_PARALLEL_ROWS:
        return [fn(0, work)]
    return cpu_threads.run_parts(fn, work)


def _sum_in_order(blocks: list[torch.Tensor]) -> Optional[torch.Tensor]:
    """The parts' blocks summed into the first, in part order; None for no blocks.

    Part order makes the sum reproducible at a fixed thread count.
    """
    if not blocks:
        return None
    for other in blocks[1:]:
        blocks[0].add_(other)
    return blocks[0]


def _dense_parts(
    fn: Callable[[Callable[[], Iterator[tuple[int, int, torch.Tensor]]]], Any],
    source: torch.Tensor,
    table: torch.Tensor,
) -> list:
    """``fn(chunks)`` per part of the dense sums' row chunks (:func:`_chunk_parts`).

    ``chunks()`` yields ``(a, b, G)``, ``G[r] = padded[table[a + r]]`` laid side by side,
    ``(b - a, volume · C)``, for the part's chunks; ``padded`` is ``source`` with a zero row
    appended (what absent pairs read). ``G`` lives in the part's one buffer: valid until the
    next chunk.
    """
    padded = _with_zero_row(source)
    rows = table.shape[0]
    step = max(1, _STACK_CHUNK // (table.shape[1] * source.shape[1]))
    bounds = [(a, min(rows, a + step)) for a in range(0, rows, step)]

    def part(_: int, mine: Sequence[tuple[int, int]]) -> Any:
        def chunks() -> Iterator[tuple[int, int, torch.Tensor]]:
            scratch = _Scratch(source.device, _STACK_CHUNK)
            for a, b in mine:
                yield a, b, scratch.gather(0, padded, table[a:b].reshape(-1)).view(b - a, -1)

        return fn(chunks)

    return _chunk_parts(part, bounds, source, rows)


def _sum_dense(source: torch.Tensor, weight: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """``out[o] = Σ_k padded[table[o, k]] @ W[k]``: chunks of whole neighbourhoods, one mm each.

    Returns the (num_out, C_out) accumulator.
    """
    volume, c_in, c_out = weight.shape
    w = weight.reshape(volume * c_in, c_out)
    out = source.new_empty((table.shape[0], c_out), dtype=_accumulator_dtype(source.dtype))

    def sums(chunks: Callable[[], Iterator[tuple[int, int, torch.Tensor]]]) -> None:
        for a, b, gathered in chunks():
            _mm_into(out[a:b], gathered, w)

    _dense_parts(sums, source, table)
    return out


def _weight_grad_dense(
    features: torch.Tensor, grad_out: torch.Tensor, weight: torch.Tensor, table: torch.Tensor
) -> torch.Tensor:
    """``grad_W[k] = Σ_o padded[table[o, k]]ᵀ grad_out[o]`` (absent pairs add the zero row's 0)."""
    acc = _accumulator_dtype(grad_out.dtype)

    def block_of(chunks: Callable[[], Iterator[tuple[int, int, torch.Tensor]]]) -> Any:
        block: Optional[torch.Tensor] = None
        for a, b, gathered in chunks():
            if block is None:
                block = _matmul(gathered.t(), grad_out[a:b], acc)
            else:
                _add_mm(block, gathered.t(), grad_out[a:b])
        return block

    block = _sum_in_order([b for b in _dense_parts(block_of, features, table) if b is not None])
    if block is None:
        return weight.new_zeros(weight.shape)
    return block.view(weight.shape).to(weight.dtype)


def _backward_stacked(
    features: torch.Tensor,
    grad_out: torch.Tensor,
    weight: torch.Tensor,
    stacking: _Stacking,
    need_input: bool,
    need_weight: bool,
) -> tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """Both gradients over the input side's stacking, from one gather of ``grad_out`` per chunk.

    A stack's chunk of gathered ``grad_out`` rows, ``(r, p·C_out)``, times the stacked
    ``W[k]ᵀ`` is the input gradient of its r input rows; ``features[rows]ᵀ`` times it is the
    ``(C_in, p·C_out)`` weight gradient of its p offsets over those rows.
    """
    c_in, c_out = weight.shape[1], weight.shape[2]
    acc = _accumulator_dtype(grad_out.dtype)
    transposed = weight.transpose(1, 2)
    num_in = stacking.order.shape[0]
    stacked = grad_out.new_empty((num_in, c_in), dtype=acc) if need_input else None
    grad_w = weight.new_zeros(weight.shape, dtype=acc) if need_weight else None
    items = _stack_items(stacking, transposed)
    views = _row_views(stacked, items) if stacked is not None else [None] * len(items)

    def part(_: int, work: Sequence[tuple[int, _Chunk, torch.Tensor, Any]]) -> dict:
        # This part's weight gradient block of each stack, (C_in, p·C_out), over its chunks.
        blocks: dict[int, torch.Tensor] = {}
        gathers, rows = _Gathers(grad_out), _Gathers(features)
        for i, chunk, w, out in work:
            gathered = gathers.chunk(chunk)
            if out is not None:
                _mm_into(out, gathered, w)
            if grad_w is not None:
                x = rows.rows(chunk.rows)
                if i in blocks:
                    _add_mm(blocks[i], x, gathered)
                else:
                    blocks[i] = _matmul(x, gathered, acc)
        return blocks

    work = [(i, chunk, w, v) for (i, chunk, w), v in zip(items, views)]
    parts = _chunk_parts(part, work, grad_out, num_in)
    if grad_w is not None:
        for i, stack in enumerate(stacking.stacks):
            block = _sum_in_order([blocks[i] for blocks in parts if i in blocks])
            if block is not None:
                # The offsets of one stack are distinct: a collision-free index_add_ on any
                # device. Its (p, C_in, C_out) source made contiguous first: index_add_ of the
                # transposed view takes a strided path several times as slow as the copy.
                p = stack.sources.shape[1]
                per_offset = block.view(c_in, p, c_out).transpose(0, 1).contiguous()
                grad_w.index_add_(0, stack.offsets, per_offset)
    grad_in = None
    if stacked is not None:
        stacked[stacking.rest :].zero_()
        grad_in = stacked.index_select(0, stacking.position)
    _backward_run(
        grad_in,
        grad_w,
        grad_out,
        features,
        transposed,
        stacking.run,
        False,
        _Scratch(grad_out.device),
    )
    return (
        None if grad_in is None else grad_in.to(grad_out.dtype),
        None if grad_w is None else grad_w.to(weight.dtype),
    )


def _backward_run(
    grad_in: Optional[torch.Tensor],
    grad_w: Optional[torch.Tensor],
    grad_out: torch.Tensor,
    features: torch.Tensor,
    transposed: torch.Tensor,
    run: _PairRun,
    swap: bool,
    scratch: _Scratch,
) -> None:
    """Both gradients' sums over the run's pairs ``(s, d)``: ``s`` a row of ``grad_out``.

    ``grad_in[d] += grad_out[s] @ transposed[k]`` and ``grad_w[k] += features[d]ᵀ @
    grad_out[s]`` (either may be None); ``(s, d)`` as in :func:`_sum_run`. One gather of
    ``grad_out`` per batch of offsets serves both.
    """
    sources, destinations = (run.second, run.first) if swap else (run.first, run.second)
    c_in = transposed.shape[2]
    weights = transposed.unbind(0)
    for a, b, offsets, sizes in run.batches(grad_out.shape[1] + 2 * c_in):
        blocks = scratch.gather(0, grad_out, sources[a:b]).split(sizes)
        if grad_in is not None:
            _add_products(grad_in, destinations[a:b], blocks, weights, offsets, sizes, scratch)
        if grad_w is not None:
            rows = scratch.gather(2, features, destinations[a:b])
            for k, x, f in zip(offsets, blocks, rows.split(sizes)):
                _add_mm(grad_w[k], f.t(), x)


def _weight_grad(
    features: torch.Tensor,
    grad_out: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    plan: _Plan,
) -> torch.Tensor:
    """(K, C_in, C_out) ``grad_W[k] = features[in_rows_k]ᵀ @ grad_out[out_rows_k]``, grouped."""
    grad = torch.zeros_like(weight)
    if kmap.identity_offset >= 0:
        torch.mm(features.t(), grad_out, out=grad[kmap.identity_offset])
    groups = _groups(plan, kmap)
    if not groups:
        return grad
    padded_in, padded_out = _with_zero_row(features), _with_zero_row(grad_out)
    for group in groups:
        g, p = group.in_rows.shape
        a = padded_in.index_select(0, group.in_rows.reshape(-1)).view(g, p, -1)
        b = padded_out.index_select(0, group.out_rows.reshape(-1)).view(g, p, -1)
        # Padding rows are zero on both sides: they add nothing to any offset's gradient.
        # index_put_ without accumulation: deterministic on every device (the offsets are distinct).
        grad.index_put_((group.offset_index,), torch.bmm(a.transpose(1, 2), b))
    return grad


def _backward_loop(
    features: torch.Tensor,
    grad_out: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    plan: _Plan,
    need_input: bool,
    need_weight: bool,
) -> tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """Both gradients of the loop strategy, offset by offset, from one gather of ``grad_out``.

    ``grad_out[out_rows_k]`` is the left operand of the input gradient's product and the right
    one of the weight gradient's, so each offset gathers it once for both. The input gradient is
    :func:`_sum_loop` with ``transpose=True`` (same products, same order of additions); the
    weight gradient is one ``features[in_rows_k]ᵀ @ grad_out[out_rows_k]`` per offset.
    """
    grad_in = grad_w = None
    if need_input:
        grad_in = _identity_start(grad_out, weight, kmap, kmap.num_in, True, dump_row=False)
    if need_weight:
        grad_w = torch.zeros_like(weight)
        if kmap.identity_offset >= 0:
            torch.mm(features.t(), grad_out, out=grad_w[kmap.identity_offset])
    transposed = weight.transpose(1, 2)
    run, scratch = plan.pair_run(), _Scratch(grad_out.device)
    _backward_run(grad_in, grad_w, grad_out, features, transposed, run, True, scratch)
    if grad_in is not None:
        grad_in = grad_in.to(features.dtype)
    return grad_in, grad_w


def _apply(
    source: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    plan: _Plan,
    rows: int,
    *,
    transpose: bool,
    strategy: str,
    deterministic: bool,
) -> torch.Tensor:
    if strategy == "loop":
        out = _sum_loop(source, weight, kmap, plan, rows, transpose)
    elif strategy == "stacked":
        stacking = _stacked(plan, kmap, transpose)
        table = None if transpose else _dense_table(plan, kmap, source.shape[1])
        if stacking is not None:
            out = _sum_stacked(source, weight, stacking, transpose)
        elif table is not None:
            out = _sum_dense(source, weight, table)
        else:
            out = _sum_loop(source, weight, kmap, plan, rows, transpose)
    else:
        # The Triton kernel's atomics add in any order: the deterministic mode stays with torch.
        fused = strategy == "triton" and not deterministic
        out = _sum_grouped(source, weight, kmap, plan, rows, transpose, deterministic, fused)
    if out.shape[0] != rows:
        # Drop the grouped sums' dump row in place (a contiguous buffer's first rows): the result
        # must not be a view, or autograd would forbid the caller's in-place bias addition.
        out = out.resize_(rows, out.shape[1])
    return out.to(source.dtype)


class _SparseConv(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        features: torch.Tensor,
        weight: torch.Tensor,
        kmap: TorchKernelMap,
        strategy: str,
        deterministic: bool,
    ) -> torch.Tensor:
        plan = _plan(kmap)
        ctx.save_for_backward(features, weight)
        ctx.kmap, ctx.plan, ctx.strategy, ctx.deterministic = kmap, plan, strategy, deterministic
        return _apply(
            features,
            weight,
            kmap,
            plan,
            kmap.num_out,
            transpose=False,
            strategy=strategy,
            deterministic=deterministic,
        )

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[Any, ...]:
        features, weight = ctx.saved_tensors
        kmap: TorchKernelMap = ctx.kmap
        grad_out = grad_out.to(features.dtype)
        if grad_out.stride(-1) != 1 or ctx.strategy not in ("loop", "stacked"):
            # The loop and stacked sums gather and multiply a row-strided view (the gradient of
            # one part of a concatenation) as it is; the Triton kernels assume packed rows.
            grad_out = grad_out.contiguous()
        grad_in = grad_w = None
        stacking = _stacked(ctx.plan, kmap, True) if ctx.strategy == "stacked" else None
        if stacking is not None:
            grad_in, grad_w = _backward_stacked(
                features, grad_out, weight, stacking, *ctx.needs_input_grad[:2]
            )
            return grad_in, grad_w, None, None, None
        stacked = ctx.strategy == "stacked"
        table = _dense_table(ctx.plan, kmap, features.shape[1]) if stacked else None
        if table is not None and not ctx.needs_input_grad[0]:
            # The stem's case: its input (colours) needs no gradient; an input gradient through
            # a dense kernel takes the loop below (a scatter of every padded pair).
            grad_w = _weight_grad_dense(features, grad_out, weight, table)
            return None, grad_w, None, None, None
        if ctx.strategy in ("loop", "stacked"):
            grad_in, grad_w = _backward_loop(
                features, grad_out, weight, kmap, ctx.plan, *ctx.needs_input_grad[:2]
            )
            return grad_in, grad_w, None, None, None
        if ctx.needs_input_grad[0]:
            grad_in = _apply(
                grad_out,
                weight,
                kmap,
                ctx.plan,
                kmap.num_in,
                transpose=True,
                strategy=ctx.strategy,
                deterministic=ctx.deterministic,
            )
        if ctx.needs_input_grad[1]:
            grad_w = _weight_grad(features, grad_out, weight, kmap, ctx.plan)
        return grad_in, grad_w, None, None, None


def _check(
    features: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    bias: Optional[torch.Tensor],
    backend: str,
) -> None:
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if not isinstance(features, torch.Tensor) or not features.is_floating_point():
        raise TypeError(f"features must be a floating-point tensor, got {_describe(features)}")
    if not isinstance(weight, torch.Tensor) or not weight.is_floating_point():
        raise TypeError(f"weight must be a floating-point tensor, got {_describe(weight)}")
    if features.ndim != 2:
        raise ValueError(f"features must have shape (M_in, C_in), got {tuple(features.shape)}")
    if weight.ndim != 3:
        raise ValueError(f"weight must have shape (K, C_in, C_out), got {tuple(weight.shape)}")
    if weight.shape[0] != kmap.volume:
        raise ValueError(f"weight has {weight.shape[0]} offsets, the kernel map {kmap.volume}")
    if features.shape[0] != kmap.num_in:
        raise ValueError(f"features have {features.shape[0]} rows, the kernel map {kmap.num_in}")
    if weight.shape[1] != features.shape[1]:
        raise ValueError(
            f"weight has C_in = {weight.shape[1]} but features have {features.shape[1]} channels"
        )
    if bias is not None and tuple(bias.shape) != (weight.shape[2],):
        raise ValueError(f"bias must have shape ({weight.shape[2]},), got {tuple(bias.shape)}")
    for name, tensor in (("weight", weight), ("kernel map", kmap.in_rows)):
        if tensor.device != features.device:
            raise ValueError(f"{name} is on {tensor.device} but the features on {features.device}")


def _check_triton(features: torch.Tensor, weight: torch.Tensor) -> None:
    if features.dtype not in (torch.float16, torch.bfloat16, torch.float32):
        raise TypeError(
            f'backend="triton" needs float16, bfloat16 or float32 operands, got {features.dtype}'
        )
    if not triton_conv.available(features.device):
        raise ValueError(
            f'backend="triton" needs CUDA tensors and Triton (or TRITON_INTERPRET=1 set before '
            f"Triton's first import), got features on {features.device}"
        )


def _strategy(backend: str, device_type: str) -> str:
    """The strategy ``backend`` runs on a ``device_type`` tensor ("auto" resolved)."""
    if backend != "auto":
        return backend
    if _AUTO is not None:
        return _AUTO
    return "grouped" if device_type == "cuda" else "stacked"


def _describe(value: Any) -> str:
    if isinstance(value, torch.Tensor):
        return f"a tensor of dtype {value.dtype}"
    return type(value).__name__


def sparse_conv(
    features: torch.Tensor,
    weight: torch.Tensor,
    kmap: TorchKernelMap,
    bias: Optional[torch.Tensor] = None,
    *,
    backend: str = "auto",
    deterministic: Optional[bool] = None,
) -> torch.Tensor:
    """Sparse convolution of ``features`` over the pairs of ``kmap``.

    Args:
        features: (M_in, C_in) float input features (rows of the map's input coordinates).
        weight: (K, C_in, C_out) kernel, K = the map's offset count (MinkowskiEngine layout).
        kmap: the kernel map, on the features' device (int32 or int64 indices).
        bias: optional (C_out,) bias.
        backend: ``"grouped"`` (offsets grouped by pair count: one gather, bmm and scatter per
            group), ``"loop"`` (one of each per offset), ``"stacked"`` (output rows grouped by
            their set of offsets: one gather and one deep matmul per chunk of rows, no
            scatter), ``"triton"`` (the grouped plan with a fused Triton kernel per group;
            CUDA, 16/32-bit floats), or ``"auto"``: what :func:`use_implementation` set, else
            grouped on CUDA and stacked elsewhere (the faster on each; see the module
            docstring).
        deterministic: bitwise reproducible sums (see the module docstring); None follows
            ``torch.are_deterministic_algorithms_enabled()``.

    Returns:
        (M_out, C_out) output features in the operands' dtype: under ``torch.autocast`` the
        autocast dtype (float16/bfloat16; the matmuls run in it, the scatter-add accumulates in
        float32), else the features' dtype.

    Raises:
        TypeError: non-float features or weight, their dtypes differ outside autocast, or
            float64 operands with ``"triton"``.
        ValueError: shapes that do not match each other or the map, an unknown backend,
            tensors on different devices, or ``"triton"`` where Triton cannot run.
    """
    _check(features, weight, kmap, bias, backend)
    device_type = features.device.type
    if torch.is_autocast_enabled(device_type):
        dtype = torch.get_autocast_dtype(device_type)
        features, weight = features.to(dtype), weight.to(dtype)
        bias = None if bias is None else bias.to(dtype)
    elif weight.dtype != features.dtype:
        raise TypeError(
            f"features dtype {features.dtype} differs from the weight's {weight.dtype} "
            "(cast the model or the features, or use torch.autocast)"
        )
    if deterministic is None:
        deterministic = torch.are_deterministic_algorithms_enabled()
    strategy = _strategy(backend, device_type)
    if strategy == "triton":
        _check_triton(features, weight)
    if _COUNTER is not None:
        for rows in _plan(kmap).counts:
            _add_flops(rows, weight.shape[1], weight.shape[2])
    with torch.autocast(device_type, enabled=False):
        out = _SparseConv.apply(features.contiguous(), weight, kmap, strategy, bool(deterministic))
    if bias is not None:
        out = out.add_(bias)  # in place: the sum's backward needs neither operand
    return out


def linear(
    features: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None
) -> torch.Tensor:
    """A 1×1×1 convolution: ``features @ weight[0] (+ bias)``, weight (1, C_in, C_out)."""
    _add_flops(features.shape[0], weight.shape[1], weight.shape[2])
    if bias is None:
        return features @ weight[0]
    # addmm: the broadcast bias copied into the output, the GEMM adding its products to it.
    return torch.addmm(bias, features, weight[0])


__all__ = ["FlopCounter", "count_flops", "linear", "sparse_conv", "use_implementation"]
