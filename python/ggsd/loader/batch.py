"""Batches of scenes for distillation: the sparse input plus per-point supervision.

A :class:`DistillBatch` is built on the CPU in a ``DataLoader`` worker by :func:`collate` (which
voxelizes and, given ``map_keys``, builds the kernel maps the model needs, in Rust) and moved to
the training device with :meth:`DistillBatch.to`. It holds plain tensors and dataclasses, so it
pickles. For a GPU run it travels lean: no kernel maps (``map_keys=()``: they are built on the
device by ``batch.input.precompute(model)`` after :meth:`DistillBatch.to`), float16 teacher
features (the losses upcast them on the device), int32 superpoint ids and voxel indices, and
:meth:`DistillBatch.pin_memory` so that ``DataLoader(pin_memory=True)`` pins every tensor.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Sequence, Union

import numpy as np
import torch

from ggsd.data.scene import Scene
from ggsd.errors import DataError
from ggsd.nn import MapKey, SparseTensor


@dataclass(frozen=True)
class DistillBatch:
    """B scenes concatenated (N points in all, M of them with a fused 2D feature).

    Attributes:
        input: stride-1 sparse tensor of the voxelized points, with the kernel maps of
            ``collate``'s ``map_keys`` (none by default).
        features_2d: (M, C) float16 fused teacher features of the masked points, in point order
            (the datasets store them in float16; :mod:`ggsd.losses` upcasts on the device).
        feature_mask: (N,) bool, points with a fused feature.
        superpoint_ids: (N,) int32 superpoint per point, unique across the batch (points without a
            superpoint get singleton ids; the losses renumber them to int64 on the device).
        labels: (N,) int64 ground truth with 255 = ignore, or None.
        point_offsets: (B + 1,) boundaries of each scene's points.
        names: scene names.
    """

    input: SparseTensor
    features_2d: torch.Tensor
    feature_mask: torch.Tensor
    superpoint_ids: torch.Tensor
    labels: Optional[torch.Tensor]
    point_offsets: tuple[int, ...]
    names: tuple[str, ...]

    @property
    def num_points(self) -> int:
        """N."""
        return int(self.feature_mask.shape[0])

    def to(self, device: Union[str, torch.device], non_blocking: bool = False) -> DistillBatch:
        """A new batch with every tensor on ``device``."""

        def move(t: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
            return None if t is None else t.to(device, non_blocking=non_blocking)

        return replace(
            self,
            input=self.input.to(device, non_blocking=non_blocking),
            features_2d=self.features_2d.to(device, non_blocking=non_blocking),
            feature_mask=self.feature_mask.to(device, non_blocking=non_blocking),
            superpoint_ids=self.superpoint_ids.to(device, non_blocking=non_blocking),
            labels=move(self.labels),
        )

    def pin_memory(self) -> DistillBatch:
        """A copy with every tensor in page-locked memory (kernel maps included).

        ``DataLoader(pin_memory=True)`` calls it on each batch (the batch is neither a tensor nor
        a sequence, so torch's pin-memory thread uses this method), so that
        ``to("cuda", non_blocking=True)`` overlaps the copy with compute. Needs CUDA.
        """
        return replace(
            self,
            input=self.input.pin_memory(),
            features_2d=self.features_2d.pin_memory(),
            feature_mask=self.feature_mask.pin_memory(),
            superpoint_ids=self.superpoint_ids.pin_memory(),
            labels=None if self.labels is None else self.labels.pin_memory(),
        )


def input_features(scene: Scene, kind: str) -> np.ndarray:
    """(N, 1) constant ones (OpenScene's input) or (N, 3) colours in [0, 1]."""
    if kind == "ones":
        return np.ones((scene.num_points, 1), np.float32)
    if kind == "color":
        if scene.colors is None:
            raise DataError(f"scene {scene.name} has no colours but data.input_features = color")
        return np.asarray(scene.colors, np.float32)
    raise ValueError(f'input features must be "ones" or "color", got {kind!r}')


def input_channels(kind: str) -> int:
    """Input width of the network for ``data.input_features``."""
    return {"ones": 1, "color": 3}[kind]


def _global_superpoints(scenes: Sequence[Scene]) -> np.ndarray:
    parts, next_id = [], 0
    for scene in scenes:
        ids = scene.superpoint_ids
        if ids is None:
            ids = np.full(scene.num_points, -1, np.int64)
        ids = np.array(ids, np.int64)
        missing = ids < 0
        base = int(ids.max()) + 1 if (~missing).any() else 0
        ids[missing] = base + np.arange(int(missing.sum()))
        parts.append(ids + next_id)
        next_id += int(ids.max()) + 1 if ids.size else 0
    total = np.concatenate(parts) if parts else np.zeros(0, np.int64)
    if total.size and total.max() > np.iinfo(np.int32).max:
        raise DataError(f"superpoint ids reach {total.max()}, more than int32 holds")
    return total.astype(np.int32)


def collate(
    scenes: Sequence[Scene],
    *,
    voxel_size: float,
    input_kind: str = "ones",
    map_keys: Sequence[MapKey] = (),
    require_features: bool = True,
) -> DistillBatch:
    """Concatenates scenes into a :class:`DistillBatch`, building the kernel maps ``map_keys``.

    Args:
        scenes: the scenes, in batch order.
        voxel_size: voxel edge in metres.
        input_kind: ``"ones"`` or ``"color"`` network input (:func:`input_features`).
        map_keys: kernel maps to build now, in Rust (a CPU run's workers). Empty (the default):
            the batch carries no maps and ``batch.to(device).input.precompute(model)`` builds
            them on the device (torch maps on CUDA).
        require_features: refuse scenes without fused 2D features.

    Raises:
        DataError: a scene without fused features when ``require_features``, or feature widths
            that differ between scenes.
    """
    if not scenes:
        raise DataError("cannot collate an empty list of scenes")
    widths = set()
    features, masks = [], []
    for scene in scenes:
        if scene.features is None or scene.feature_mask is None:
            if require_features:
                raise DataError(f"scene {scene.name} has no fused 2D features")
            masks.append(np.zeros(scene.num_points, bool))
            continue
        widths.add(int(scene.features.shape[1]))
        raw = np.asarray(scene.features)
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is refused just below
            half = raw.astype(np.float16, copy=False)
        if raw.dtype != np.float16 and not np.isfinite(half).all():
            raise DataError(
                f"scene {scene.name} has fused features that are not finite in float16 "
                "(NaN/inf, or beyond ±65504)"
            )
        features.append(half)
        masks.append(np.asarray(scene.feature_mask, bool))
    if len(widths) > 1:
        raise DataError(f"scenes have fused features of different widths {sorted(widths)}")
    width = widths.pop() if widths else 0
    sparse = SparseTensor.from_points(
        [s.points for s in scenes],
        [input_features(s, input_kind) for s in scenes],
        voxel_size=voxel_size,
    ).precompute(map_keys)
    labels = None
    if all(s.labels is not None for s in scenes):
        labels = torch.from_numpy(np.concatenate([np.asarray(s.labels, np.int64) for s in scenes]))
    return DistillBatch(
        input=sparse,
        features_2d=torch.from_numpy(
            np.concatenate(features) if features else np.zeros((0, width), np.float16)
        ),
        feature_mask=torch.from_numpy(np.concatenate(masks)),
        superpoint_ids=torch.from_numpy(_global_superpoints(scenes)),
        labels=labels,
        point_offsets=sparse.point_offsets,
        names=tuple(s.name for s in scenes),
    )
