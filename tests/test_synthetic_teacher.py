"""The SYNTHETIC benchmark: rendered frames, the simulated teacher, fusion, OpenScene layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ggsd import geom
from ggsd.config import load_config
from ggsd.data.openscene import OpenSceneDataset
from ggsd.eval.evaluate import evaluate
from ggsd.synthetic.dataset import write_synthetic_dataset
from ggsd.synthetic.mesh import look_at
from ggsd.synthetic.rooms import generate_indoor_scene
from ggsd.synthetic.teacher import SimulatedTeacher, TeacherNoise, render_frames
from ggsd.text import MiniLMTextEncoder

CLEAN = TeacherNoise(0, 3, 0, 0, 0, 0, 0, 0, 0)


@pytest.fixture(scope="module")
def encoder() -> MiniLMTextEncoder:
    return MiniLMTextEncoder()


def test_look_at_convention() -> None:
    pose = look_at(np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0]))
    # Camera z looks along +x, camera x (image right) is world -y, camera y (image down) is -z.
    np.testing.assert_allclose(pose[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 1], [0, 0, -1], atol=1e-12)


def test_frames_see_the_room(encoder: MiniLMTextEncoder) -> None:
    scene = generate_indoor_scene(3, 5000)
    frames = list(render_frames(scene, 4, (60, 80), seed=1))
    assert len(frames) == 4
    for f in frames:
        assert f.color.shape == (60, 80, 3) and f.color.dtype == np.uint8
        assert (f.triangle_ids >= 0).mean() > 0.9  # inside a closed room almost every ray hits
        # Depth agrees with projecting the room's points. A point in the view lies on the surface
        # its pixel sees (relative depth difference < 5 %) or behind it (occluded), never in front
        # of it, but at depth edges, where its pixel's centre sees past the point's surface.
        proj = geom.project_points(scene.points, f.intrinsics, f.world_to_camera, (60, 80))
        rows, cols = proj.pixels[proj.visible].T
        z = proj.depth[proj.visible]
        behind = (z - f.depth[rows, cols]) / z  # > 0: occluded by a nearer surface
        assert len(z) > 100
        assert np.mean(behind > -0.05) > 0.97
        assert np.mean(np.abs(behind) < 0.05) > 0.5
    teacher = SimulatedTeacher(encoder, CLEAN)
    feats = teacher(frames[0], scene, np.random.default_rng(0), np.arange(40))
    assert feats.shape == (teacher.channels, 30, 40)


def _fusion_miou(root: Path, encoder: MiniLMTextEncoder) -> float:
    config = load_config(
        None,
        [
            f'data.root="{root}"',
            "data.dataset=synthetic",
            "data.teacher=minilm",
            "text.encoder=minilm",
            "model.out_channels=384",
        ],
    )
    return evaluate(
        None, config, mode="fusion", split="val", unseen="skip", encoder=encoder, progress=False
    ).scores.miou  # the teacher's quality on the points it sees


def test_fused_teacher_is_above_chance_and_below_truth(tmp_path: Path, encoder) -> None:
    kw = dict(train_scenes=1, val_scenes=2, num_points=4000, num_frames=10, progress=False)
    noisy = write_synthetic_dataset(tmp_path / "noisy", encoder, **kw)
    write_synthetic_dataset(tmp_path / "clean", encoder, noise=CLEAN, **kw)
    assert 0.2 < noisy.coverage <= 1.0
    ds = OpenSceneDataset(tmp_path / "noisy", "synthetic", "val", "minilm", superpoints=True)
    scene = ds.load(0)
    assert scene.feature_mask is not None and scene.feature_mask.sum() == len(scene.features)
    # The stored superpoints are VCCS on the generated room (val room 0 is room index 1, seed 1,
    # without a ceiling) at the writer's 10 cm voxels and colour weight 1.
    room = generate_indoor_scene(1, 4000, ceiling=False).to_scene()
    np.testing.assert_array_equal(scene.points, room.points)
    direct = geom.vccs(room.points, room.colors, room.normals, voxel_size=0.1, w_color=1.0)
    np.testing.assert_array_equal(scene.superpoint_ids, direct)
    noisy_miou = _fusion_miou(tmp_path / "noisy", encoder)
    clean_miou = _fusion_miou(tmp_path / "clean", encoder)
    chance = 1 / 13  # ~13 classes present per room
    assert noisy_miou > 2 * chance  # clearly above chance
    assert noisy_miou < 0.8  # clearly below the ground truth (1.0)
    assert clean_miou > noisy_miou + 0.15  # the difficulty knobs do what they say
