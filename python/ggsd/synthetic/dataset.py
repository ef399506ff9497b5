"""SYNTHETIC datasets written in OpenScene's layout, read by the same training path as real data.

* :func:`write_synthetic_dataset`: generated rooms (:mod:`ggsd.synthetic.rooms`) in the ScanNet
  layout under the prefix :data:`INDOOR_DATASET`, with the simulated teacher fused onto them and
  VCCS superpoints (``configs/synthetic_indoor.toml``; the demo and the ablation benchmark).
* :func:`write_synthetic_outdoor_dataset`: generated streets (:mod:`ggsd.synthetic.streets`) in
  the nuScenes layout under :data:`OUTDOOR_DATASET`, with outdoor superpoints computed by
  :func:`ggsd.prepare.prepare_dataset` (``configs/synthetic_outdoor.toml``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm.auto import tqdm

from ggsd import geom
from ggsd._types import PathLike
from ggsd._validate import positive_int
from ggsd.data.labels import get_label_set
from ggsd.data.openscene import (
    features_path,
    scene_3d_path,
    superpoints_path,
    write_fused_features,
    write_scene_3d,
    write_superpoints,
)
from ggsd.prepare import prepare_dataset
from ggsd.synthetic.lidar import LidarSpec
from ggsd.synthetic.rooms import generate_indoor_scene
from ggsd.synthetic.streets import generate_outdoor_scene
from ggsd.synthetic.teacher import (
    SimulatedTeacher,
    TeacherNoise,
    fuse_outdoor,
    fuse_synthetic,
    outdoor_teacher,
)
from ggsd.text import TextEncoder, write_embedding_file

#: The dataset prefixes and teacher name of the synthetic benchmarks' OpenScene layouts.
INDOOR_DATASET = "synthetic"
OUTDOOR_DATASET = "synthetic_outdoor"
TEACHER = "minilm"


@dataclass(frozen=True)
class SyntheticDataset:
    """What :func:`write_synthetic_dataset` wrote."""

    root: Path
    train: tuple[str, ...]
    val: tuple[str, ...]
    coverage: float  # mean share of points seen by at least one view


def write_random_class_embeddings(
    path: PathLike, label_set: str, dim: int, rng: np.random.Generator
) -> np.ndarray:
    """Writes an embedding file of random unit vectors, one per class of ``label_set``.

    Every class name and every prompt name is a key (a prompt gets its class's vector), so the
    file serves ``text.encoder = "file"`` for training and evaluation alike; a SYNTHETIC stand-in
    for a text encoder in tests and benchmarks.

    Returns:
        (K, dim) float32 class embeddings, in class order.
    """
    labels = get_label_set(label_set)
    dim = positive_int("dim", dim)
    embedding = rng.normal(size=(labels.num_classes, dim)).astype(np.float32)
    embedding /= np.linalg.norm(embedding, axis=1, keepdims=True)
    by_name = {n: embedding[labels.class_index(n)] for n in labels.class_names}
    for prompt, k in zip(labels.prompt_names, labels.prompt_to_class):
        by_name[prompt] = embedding[k]
    names = sorted(by_name)
    write_embedding_file(path, names, np.stack([by_name[n] for n in names]))
    return embedding


def write_synthetic_dataset(
    root: PathLike,
    encoder: TextEncoder,
    *,
    train_scenes: int = 16,
    val_scenes: int = 4,
    num_points: int = 20_000,
    num_frames: int = 15,
    image_size: tuple[int, int] = (120, 160),
    noise: Optional[TeacherNoise] = None,
    superpoint_voxel_size: float = 0.1,
    superpoint_color_weight: float = 1.0,
    ceiling: bool = False,
    seed: int = 0,
    progress: bool = True,
) -> SyntheticDataset:
    """Writes a SYNTHETIC indoor benchmark in the OpenScene layout under ``root``.

    ``synthetic_3d/{train,val}/synthetic_room_<k>.pth`` (points, colours in [-1, 1], ScanNet20
    labels), ``synthetic_multiview_minilm/<scene>_0.pt`` (the simulated teacher fused onto the
    points) and ``synthetic_superpoints/<scene>.pt`` (VCCS). Scenes are seeded by
    ``(seed, index)``; files are written atomically. The rooms are *scanned*: only surfaces in
    line of sight of a hand-held scan are sampled
    (:func:`ggsd.synthetic.rooms.generate_indoor_scene`), and, as in most ScanNet scans, without a
    ceiling unless ``ceiling``.

    ``superpoint_voxel_size`` (metres) is VCCS's voxel: it must not be finer than the point
    spacing, or the 26-neighbour adjacency falls apart and superpoints stop following surfaces.
    The default 0.1 suits the benchmark's 10k–20k-point rooms (5–9 cm spacing): on 10k-point
    rooms the superpoints' label purity is 0.95 at 0.1 m against 0.90 at 0.05 m; the paper's
    0.02 m is for ScanNet's 2–4 cm vertex spacing. ``superpoint_color_weight`` is VCCS's
    ``w_color``: doors, windows and pictures lie in their wall's plane and differ from it only in
    colour. Measured on the benchmark's 16 training rooms, with the generator's normals: purity
    0.957 at ``w_color`` 0.2 (PCL's default) against 0.967 at 1.0, and the superpoint vote of a
    60-epoch geometry-guided model's predictions — stage 2's pseudo-labels — loses 1.4 mIoU
    against its raw argmax at 0.2 (55.9 → 54.5: door 77.7 → 68.3, window 83.2 → 71.4) but gains
    1.0 at 1.0 (→ 56.9).
    """
    root = Path(root)
    teacher = SimulatedTeacher(encoder, noise or TeacherNoise())
    names: dict[str, list[str]] = {"train": [], "val": []}
    coverage = []
    jobs = [("train", i) for i in range(train_scenes)] + [
        ("val", train_scenes + i) for i in range(val_scenes)
    ]
    for split, index in tqdm(jobs, desc="synthetic scenes", disable=not progress, leave=False):
        scene_seed = seed * 100_003 + index
        synthetic = generate_indoor_scene(scene_seed, num_points, ceiling=ceiling)
        name = f"synthetic_room_{index:03d}"
        scene = synthetic.to_scene().replace(name=name)
        write_scene_3d(scene_3d_path(root, INDOOR_DATASET, split, name), scene)
        features, mask = fuse_synthetic(
            synthetic, teacher, num_frames=num_frames, image_size=image_size, seed=scene_seed
        )
        write_fused_features(features_path(root, INDOOR_DATASET, TEACHER, name, 0), features, mask)
        params = {
            "method": "vccs",
            "voxel_size": superpoint_voxel_size,
            "seed_spacing": geom.VCCS_DEFAULTS.seed_spacing,
            "w_color": superpoint_color_weight,
        }
        ids = geom.vccs(
            scene.points,
            scene.colors,
            scene.normals,
            voxel_size=superpoint_voxel_size,
            w_color=superpoint_color_weight,
        )
        write_superpoints(superpoints_path(root, INDOOR_DATASET, name), ids, params)
        names[split].append(name)
        coverage.append(float(mask.mean()))
    return SyntheticDataset(
        root, tuple(names["train"]), tuple(names["val"]), float(np.mean(coverage))
    )


def write_synthetic_outdoor_dataset(
    root: PathLike,
    encoder: TextEncoder,
    *,
    train_scenes: int = 16,
    val_scenes: int = 4,
    lidar: Optional[LidarSpec] = None,
    image_size: tuple[int, int] = (90, 160),
    noise: Optional[TeacherNoise] = None,
    seed: int = 0,
    progress: bool = True,
) -> SyntheticDataset:
    """Writes a SYNTHETIC outdoor benchmark in the OpenScene nuScenes layout under ``root``.

    ``synthetic_outdoor_3d/{train,val}/synthetic_street_<k>.pth`` (points, the scalar 0 for
    colours, nuScenes16 labels), ``synthetic_outdoor_multiview_minilm/<scene>.pt`` (the
    simulated teacher fused from six cameras) and ``synthetic_outdoor_superpoints/<scene>.pt``
    (the outdoor recipe, through :func:`ggsd.prepare.prepare_dataset`). Scenes are seeded by
    ``(seed, index)``; files are written atomically.
    """
    root = Path(root)
    teacher = outdoor_teacher(encoder, noise)
    names: dict[str, list[str]] = {"train": [], "val": []}
    coverage = []
    jobs = [("train", i) for i in range(train_scenes)] + [
        ("val", train_scenes + i) for i in range(val_scenes)
    ]
    for split, index in tqdm(jobs, desc="synthetic streets", disable=not progress, leave=False):
        scene_seed = seed * 100_003 + index
        synthetic = generate_outdoor_scene(scene_seed, lidar=lidar)
        name = f"synthetic_street_{index:03d}"
        scene = synthetic.to_scene().replace(name=name, colors=None)
        write_scene_3d(scene_3d_path(root, OUTDOOR_DATASET, split, name), scene)
        features, mask = fuse_outdoor(synthetic, teacher, image_size=image_size, seed=scene_seed)
        write_fused_features(
            features_path(root, OUTDOOR_DATASET, TEACHER, name, None), features, mask
        )
        names[split].append(name)
        coverage.append(float(mask.mean()))
    splits = [s for s in ("train", "val") if names[s]]
    prepare_dataset(
        root, OUTDOOR_DATASET, splits=splits, superpoints="outdoor", workers=1, progress=False
    )
    return SyntheticDataset(
        root, tuple(names["train"]), tuple(names["val"]), float(np.mean(coverage))
    )


__all__ = [
    "INDOOR_DATASET",
    "OUTDOOR_DATASET",
    "TEACHER",
    "SyntheticDataset",
    "write_synthetic_dataset",
    "write_synthetic_outdoor_dataset",
]
