"""Training augmentations on :class:`ggsd.data.Scene` records (OpenScene's set).

Each transform is a callable ``(scene, rng) -> scene`` taking an explicit
``np.random.Generator``, so a sample's augmentation is a pure function of its seed (the engine
seeds per (run seed, epoch, scene index): results do not depend on workers or resumption).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from ggsd.config import AugmentConfig
from ggsd.data.scene import Scene


class Transform(Protocol):
    """A seeded scene → scene augmentation."""

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """The augmented scene (``rng`` supplies every random choice)."""
        ...


def _with_points(scene: Scene, points: np.ndarray, linear: np.ndarray | None = None) -> Scene:
    normals = scene.normals
    if normals is not None and linear is not None:
        normals = normals @ np.linalg.inv(linear).T  # normals transform by the inverse transpose
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        normals = normals.astype(np.float32)
    return scene.replace(points=points.astype(np.float32), normals=normals)


@dataclass(frozen=True)
class RandomRotateZ:
    """Rotation by a uniform angle about the gravity (z) axis, around the scene centre."""

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """Applies the transform with draws from ``rng``."""
        angle = rng.uniform(0.0, 2.0 * np.pi)
        c, s = np.cos(angle), np.sin(angle)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        centre = scene.points.mean(axis=0)
        return _with_points(scene, (scene.points - centre) @ rotation.T + centre, rotation)


@dataclass(frozen=True)
class RandomFlip:
    """Mirrors x and y independently with probability 1/2 each."""

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """Applies the transform with draws from ``rng``."""
        signs = np.where(rng.random(2) < 0.5, -1.0, 1.0)
        linear = np.diag([signs[0], signs[1], 1.0])
        centre = scene.points.mean(axis=0)
        return _with_points(scene, (scene.points - centre) @ linear + centre, linear)


@dataclass(frozen=True)
class RandomScale:
    """Isotropic scaling by a factor uniform in [low, high]."""

    low: float = 0.9
    high: float = 1.1

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """Applies the transform with draws from ``rng``."""
        factor = rng.uniform(self.low, self.high)
        centre = scene.points.mean(axis=0)
        return _with_points(scene, (scene.points - centre) * factor + centre)


def _box_blur(values: np.ndarray, axis: int) -> np.ndarray:
    """3-tap mean along ``axis`` with zero padding (``np.convolve(..., mode="same")``)."""
    padded = np.pad(values, [(1, 1) if a == axis else (0, 0) for a in range(values.ndim)])
    n = values.shape[axis]
    return (
        np.take(padded, range(0, n), axis=axis)
        + np.take(padded, range(1, n + 1), axis=axis)
        + np.take(padded, range(2, n + 2), axis=axis)
    ) / 3.0


@dataclass(frozen=True)
class ElasticDistortion:
    """Smooth random displacement field (the MinkowskiEngine/OpenScene elastic distortion).

    Gaussian noise on a grid of ``granularity`` metres is blurred three times along each axis
    and trilinearly interpolated at the points; displacements are scaled by ``magnitude``.
    OpenScene uses two passes, (0.2 m, 0.4) and (0.8 m, 1.6).
    """

    granularity: float = 0.2
    magnitude: float = 0.4

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """Applies the transform with draws from ``rng``."""
        points = scene.points.astype(np.float64)
        low = points.min(axis=0) - 3 * self.granularity
        shape = ((points.max(axis=0) - low) // self.granularity).astype(int) + 4
        noise = rng.standard_normal((*shape, 3))
        for _ in range(3):
            for axis in range(3):
                noise = _box_blur(noise, axis)
        cell = (points - low) / self.granularity
        base = np.clip(np.floor(cell).astype(int), 0, shape - 2)
        frac = cell - base
        disp = np.zeros_like(points)
        for corner in range(8):
            bits = np.array([(corner >> a) & 1 for a in range(3)])
            weight = np.prod(np.where(bits, frac, 1.0 - frac), axis=1)
            idx = base + bits
            disp += weight[:, None] * noise[idx[:, 0], idx[:, 1], idx[:, 2]]
        return _with_points(scene, points + disp * self.magnitude)


@dataclass(frozen=True)
class ColorJitter:
    """Additive Gaussian colour noise (std in [0, 1] colour units), clipped to [0, 1]."""

    std: float = 0.05

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """Applies the transform with draws from ``rng``."""
        if scene.colors is None or self.std <= 0:
            return scene
        noisy = scene.colors + rng.normal(0.0, self.std, size=scene.colors.shape)
        return scene.replace(colors=np.clip(noisy, 0.0, 1.0).astype(np.float32))


@dataclass(frozen=True)
class RandomCrop:
    """Keeps the ``max_points`` points nearest (in x, y) to a random point, when larger."""

    max_points: int

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """Applies the transform with draws from ``rng``."""
        n = scene.num_points
        if self.max_points <= 0 or n <= self.max_points:
            return scene
        centre = scene.points[rng.integers(n), :2]
        distance = np.linalg.norm(scene.points[:, :2] - centre, axis=1)
        keep = np.sort(np.argpartition(distance, self.max_points - 1)[: self.max_points])
        return scene.select(keep)


@dataclass(frozen=True)
class Compose:
    """Applies transforms in order."""

    transforms: Sequence[Transform] = ()

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        """Applies the transform with draws from ``rng``."""
        for transform in self.transforms:
            scene = transform(scene, rng)
        return scene


def build_transforms(augment: AugmentConfig, *, train: bool, max_points: int = 0) -> Compose:
    """The training pipeline of ``augment`` (``train=False``: only the crop, if any)."""
    steps: list[Transform] = []
    if max_points > 0:
        steps.append(RandomCrop(max_points))
    if not train:
        return Compose(tuple(steps))
    if augment.elastic:
        steps += [ElasticDistortion(0.2, 0.4), ElasticDistortion(0.8, 1.6)]
    if augment.rotate_z:
        steps.append(RandomRotateZ())
    if augment.flip:
        steps.append(RandomFlip())
    if augment.scale_min != 1.0 or augment.scale_max != 1.0:
        steps.append(RandomScale(augment.scale_min, augment.scale_max))
    if augment.color_jitter > 0:
        steps.append(ColorJitter(augment.color_jitter))
    return Compose(tuple(steps))
