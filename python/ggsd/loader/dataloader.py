"""The loader of a :class:`~ggsd.loader.dataset.DistillationDataset` and its two transports.

:func:`make_loader` moves batches from the workers to the main process by one of two transports:

* ``"shm"``: torch's default, every tensor of a batch placed in shared memory (``/dev/shm``) by
  the worker and mapped by the main process (no copy, but ``/dev/shm`` must hold every batch in
  flight: a container's default 64 MB does not hold one ScanNet batch);
* ``"pipe"``: the worker pickles the batch with its tensors as plain NumPy buffers
  (:class:`PipeBatch`) and sends the bytes through its result pipe; the main process (or the
  pin-memory thread) rebuilds the tensors. One copy more, no shared memory at all.
"""

from __future__ import annotations

import io
import pickle
import shutil
from typing import Any, Callable, Iterator, Optional, Sequence

import torch

from ggsd.data.scene import Scene
from ggsd.loader.dataset import DistillationDataset

TRANSPORTS = ("auto", "shm", "pipe")
"""Values of :func:`make_loader`'s ``transport``."""

SHM_HEADROOM = 2
"""``transport="auto"`` picks shared memory only when ``/dev/shm`` has this many times the bytes
of the batches in flight free (``num_workers × prefetch_factor × batch_bytes``)."""

DEFAULT_BATCH_BYTES = 256 << 20
"""``batch_bytes`` assumed by ``transport="auto"`` when not given: a ScanNet batch of 8 scenes
at 2 cm without kernel maps (coordinates, inverse map, float16 teacher features of a chunk)."""


class _NumpyPickler(pickle.Pickler):
    """Pickles CPU tensors as NumPy arrays (raw bytes in the stream, never shared memory)."""

    def reducer_override(self, obj: Any) -> Any:
        if type(obj) is torch.Tensor and obj.device.type == "cpu" and not obj.requires_grad:
            try:
                array = obj.numpy()
            except TypeError:  # a dtype NumPy lacks (bfloat16): torch's own byte pickling
                return NotImplemented
            return torch.from_numpy, (array,)
        return NotImplemented


class PipeBatch:
    """A collated batch as pickled bytes, for the ``"pipe"`` transport.

    The bytes cross the worker → main process pipe as any picklable object; tensors are stored
    as NumPy buffers, so nothing goes through ``/dev/shm``. :meth:`unpack` rebuilds the batch
    (tensors shared between objects, such as a transposed map's rows, stay shared).

    Attributes:
        payload: the pickled batch.
    """

    __slots__ = ("payload",)

    def __init__(self, batch: Any) -> None:
        buffer = io.BytesIO()
        _NumpyPickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(batch)
        self.payload = buffer.getvalue()

    def unpack(self) -> Any:
        """The batch, with fresh tensors in ordinary memory."""
        return pickle.loads(self.payload)

    def pin_memory(self) -> Any:
        """The batch, pinned (``DataLoader(pin_memory=True)`` calls this in its pin thread)."""
        return torch.utils.data._utils.pin_memory.pin_memory(self.unpack())

    def __getstate__(self) -> bytes:
        return self.payload

    def __setstate__(self, state: bytes) -> None:
        self.payload = state


class _PipeCollate:
    """``collate_fn`` then :class:`PipeBatch` (a class, so that spawned workers can pickle it)."""

    def __init__(self, collate_fn: Callable[[Sequence[Scene]], Any]) -> None:
        self.collate_fn = collate_fn

    def __call__(self, scenes: Sequence[Scene]) -> PipeBatch:
        return PipeBatch(self.collate_fn(scenes))


class PipeDataLoader(torch.utils.data.DataLoader):
    """A DataLoader whose workers send :class:`PipeBatch` bytes; it yields the unpacked batches."""

    def __iter__(self) -> Iterator[Any]:  # type: ignore[override]
        for item in super().__iter__():
            yield item.unpack() if isinstance(item, PipeBatch) else item


def resolve_transport(
    transport: str,
    *,
    num_workers: int,
    batch_bytes: Optional[int] = None,
    prefetch_factor: int = 2,
    shm_path: str = "/dev/shm",
) -> str:
    """The transport :func:`make_loader` uses: ``"shm"`` or ``"pipe"`` (``"shm"`` without workers).

    ``"auto"`` is ``"pipe"`` when ``shm_path`` is missing or has less than
    :data:`SHM_HEADROOM` × ``num_workers`` × ``prefetch_factor`` × ``batch_bytes`` free
    (default ``batch_bytes``: :data:`DEFAULT_BATCH_BYTES`), else ``"shm"``.

    Raises:
        ValueError: ``transport`` not one of :data:`TRANSPORTS`, or a negative ``batch_bytes``.
    """
    if transport not in TRANSPORTS:
        raise ValueError(f"transport must be one of {TRANSPORTS}, got {transport!r}")
    if batch_bytes is not None and batch_bytes < 0:
        raise ValueError(f"batch_bytes must be >= 0, got {batch_bytes}")
    if num_workers == 0:
        return "shm"  # batches stay in the main process: no transport at all
    if transport != "auto":
        return transport
    size = DEFAULT_BATCH_BYTES if batch_bytes is None else batch_bytes
    try:
        free = shutil.disk_usage(shm_path).free
    except OSError:
        return "pipe"
    return "shm" if free >= SHM_HEADROOM * num_workers * prefetch_factor * size else "pipe"


def make_loader(
    dataset: DistillationDataset,
    *,
    batch_size: int,
    collate_fn: Callable[[Sequence[Scene]], Any],
    shuffle: bool,
    num_workers: int = 0,
    rank: int = 0,
    world_size: int = 1,
    drop_last: bool = False,
    transport: str = "auto",
    batch_bytes: Optional[int] = None,
    pin_memory: Optional[bool] = None,
    timeout: float = 0.0,
) -> torch.utils.data.DataLoader:
    """A loader over this process's share of ``dataset`` for the current epoch.

    Shuffled loaders always use a :class:`~torch.utils.data.distributed.DistributedSampler`
    (``num_replicas=1`` in a single process): its permutation depends only on
    ``(dataset.seed, epoch)`` and process ``r`` takes every ``world_size``-th index, so the
    union of the processes' ``batch_size // world_size`` batches is exactly the single-process
    global batch.

    Args:
        dataset: the scenes.
        batch_size: scenes per batch in this process.
        collate_fn: scenes → batch (e.g. :func:`ggsd.loader.batch.collate` with its options).
        shuffle: draw a new permutation per epoch.
        num_workers: worker processes (0: load in the main process).
        rank: this process's rank in a distributed run.
        world_size: number of processes.
        drop_last: drop the last incomplete batch.
        transport: how workers hand batches over: ``"shm"`` (shared memory), ``"pipe"`` (bytes
            through the worker's pipe: works with a small ``/dev/shm``) or ``"auto"``
            (:func:`resolve_transport`).
        batch_bytes: expected size of one batch, for ``"auto"``.
        pin_memory: pin batches for asynchronous copies; default: when CUDA is available.
        timeout: seconds to wait for a worker's batch before raising (0: forever). With
            ``"shm"`` a full ``/dev/shm`` makes the worker's queue thread fail and the main
            process wait forever; a timeout turns that into an error.

    Returns:
        A :class:`~torch.utils.data.DataLoader` (a :class:`PipeDataLoader` for ``"pipe"``);
        iterating it yields ``collate_fn``'s batches with either transport.
    """
    sampler: Optional[torch.utils.data.Sampler[int]] = None
    if shuffle or world_size > 1:
        distributed: torch.utils.data.distributed.DistributedSampler[int]
        distributed = torch.utils.data.distributed.DistributedSampler(
            dataset,
            num_replicas=world_size,
            rank=rank,
            shuffle=shuffle,
            seed=dataset.seed,
            drop_last=drop_last,
        )
        distributed.set_epoch(dataset.epoch)
        sampler = distributed
    pipe = resolve_transport(transport, num_workers=num_workers, batch_bytes=batch_bytes) == "pipe"
    loader_class = PipeDataLoader if pipe else torch.utils.data.DataLoader
    return loader_class(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        collate_fn=_PipeCollate(collate_fn) if pipe else collate_fn,
        num_workers=num_workers,
        drop_last=drop_last,
        pin_memory=torch.cuda.is_available() if pin_memory is None else bool(pin_memory),
        persistent_workers=False,
        timeout=timeout if num_workers else 0.0,
    )
