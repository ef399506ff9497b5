"""The dataset stage: scenes → augmented samples → batches on the training device.

One module per step, in the order a sample takes them (PyTorch's ``torch.utils.data`` split):

* :mod:`ggsd.loader.transforms`: the training augmentations, callables ``(scene, rng) -> scene``
  (:func:`~ggsd.loader.transforms.build_transforms` from a config);
* :mod:`ggsd.loader.dataset`: :class:`~ggsd.loader.dataset.DistillationDataset`, the scenes of a
  source with per-sample seeds;
* :mod:`ggsd.loader.batch`: :class:`~ggsd.loader.batch.DistillBatch` and
  :func:`~ggsd.loader.batch.collate` (voxelization, sparse input, per-point supervision);
* :mod:`ggsd.loader.dataloader`: :func:`~ggsd.loader.dataloader.make_loader`, the
  ``DataLoader`` of a process's share, with its shared-memory or pipe transport.

It builds the model's input (:class:`ggsd.nn.SparseTensor`), so it sits above ``ggsd.nn`` and
below the training loop (``ggsd.train``), evaluation and prediction, which use it.
"""

from ggsd.loader.batch import DistillBatch, collate, input_channels
from ggsd.loader.dataloader import make_loader
from ggsd.loader.dataset import DistillationDataset, SceneSource
from ggsd.loader.transforms import Compose, build_transforms

__all__ = [
    "Compose",
    "DistillBatch",
    "DistillationDataset",
    "SceneSource",
    "build_transforms",
    "collate",
    "input_channels",
    "make_loader",
]
