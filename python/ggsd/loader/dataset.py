"""The training dataset: scenes from a source, augmented reproducibly with per-sample seeds."""

from __future__ import annotations

from typing import Optional, Protocol

import numpy as np
import torch

from ggsd.data.scene import Scene
from ggsd.loader.transforms import Compose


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
