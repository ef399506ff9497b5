"""The training dataset: scenes from a source, augmented with per-sample seeds."""

from __future__ import annotations

from typing import Any, Callable, Optional, Protocol, Sequence

import numpy as np
import torch

from ggsd.data.scene import Scene
from ggsd.train.transforms import Compose


class SceneSource(Protocol):
    """What the engine reads scenes from (e.g. :class:`ggsd.data.OpenSceneDataset`)."""

    def __len__(self) -> int: ...

    def load(self, index: int, rng: Optional[np.random.Generator] = None) -> Scene:
        """Scene ``index``; ``rng`` draws its fused-feature chunk (training)."""
        ...


class DistillationDataset(torch.utils.data.Dataset):
    """The scenes of a source, augmented reproducibly.

    Sample ``i`` has a fused-feature chunk and augmentations drawn from a generator seeded by
    ``(seed, epoch, i)``: a sample is the same whatever the worker, process count, or whether the
    run was resumed. Call :meth:`set_epoch` before each epoch's loader.
    """

    def __init__(
        self,
        source: SceneSource,
        transforms: Compose,
        *,
        seed: int = 0,
        train: bool = True,
    ) -> None:
        self.source = source
        self.transforms = transforms
        self.seed = int(seed)
        self.train = train
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch whose seeds the next samples use."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.source)

    def rng(self, index: int) -> np.random.Generator:
        """The generator of sample ``index`` in the current epoch."""
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def __getitem__(self, index: int) -> Scene:
        rng = self.rng(index)
        scene = self.source.load(index, rng if self.train else None)
        return self.transforms(scene, rng)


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
) -> torch.utils.data.DataLoader:
    """A loader over this process's share of ``dataset`` for the current epoch.

    Shuffled loaders always use a :class:`~torch.utils.data.distributed.DistributedSampler`
    (``num_replicas=1`` in a single process): its permutation depends only on
    ``(dataset.seed, epoch)`` and process ``r`` takes every ``world_size``-th index, so the
    union of the processes' ``batch_size // world_size`` batches is exactly the single-process
    global batch.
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
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        collate_fn=collate_fn,
        num_workers=num_workers,
        drop_last=drop_last,
        pin_memory=torch.cuda.is_available(),
        persistent_workers=False,
    )
