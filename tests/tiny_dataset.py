"""A tiny OpenScene-layout dataset for engine tests (SYNTHETIC): generated rooms, a noisy
one-hot "teacher" in a 16-d embedding space, VCCS superpoints, and an embeddings file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ggsd import geom
from ggsd.data.openscene import (
    features_path,
    scene_3d_path,
    superpoints_path,
    write_fused_features,
    write_scene_3d,
    write_superpoints,
)
from ggsd.synthetic.dataset import write_random_class_embeddings
from ggsd.synthetic.rooms import generate_indoor_scene

DIM = 16


def make_tiny_dataset(
    root: Path, *, train: int = 4, val: int = 2, points: int = 2500, seed: int = 0
) -> Path:
    """Writes ``<root>/synthetic_3d/{train,val}``, features, superpoints and ``embeddings.pt``."""
    rng = np.random.default_rng(seed)
    class_emb = write_random_class_embeddings(root / "embeddings.pt", "scannet20", DIM, rng)
    for split, count in (("train", train), ("val", val)):
        for i in range(count):
            scene = generate_indoor_scene(seed * 100 + i + (0 if split == "train" else 50), points)
            s = scene.to_scene()
            name = f"room{split}{i:02d}"
            s = s.replace(name=name)
            write_scene_3d(scene_3d_path(root, "synthetic", split, name), s)
            mask = rng.random(s.num_points) < 0.8
            gt = np.where(s.labels == 255, 0, s.labels)
            feats = class_emb[gt[mask]] + 0.3 * rng.normal(size=(int(mask.sum()), DIM))
            write_fused_features(
                features_path(root, "synthetic", "tiny", name, 0), feats.astype(np.float16), mask
            )
            sp = geom.vccs(s.points, s.colors, s.normals, voxel_size=0.05, seed_spacing=0.4)
            write_superpoints(superpoints_path(root, "synthetic", name), sp, {"voxel_size": 0.05})
    return root


def tiny_overrides(root: Path, output: Path) -> list[str]:
    """``--set`` overrides of a fast CPU run on :func:`make_tiny_dataset`."""
    return [
        f'data.root="{root}"',
        "data.dataset=synthetic",
        "data.teacher=tiny",
        "data.voxel_size=0.05",
        "data.num_workers=0",
        "data.augment.elastic=false",
        "model.backbone=MinkUNet14A",
        f"model.out_channels={DIM}",
        "text.encoder=file",
        f'text.weights="{root / "embeddings.pt"}"',
        "train.stage1_epochs=2",
        "train.stage2_epochs=1",
        "train.batch_size=2",
        "train.lr=1e-3",
        "train.ema_momentum=0.9",
        f'experiment.output_dir="{output}"',
        "experiment.deterministic=true",
        "experiment.device=cpu",
    ]
