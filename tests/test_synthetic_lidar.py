"""The SYNTHETIC outdoor benchmark: ray-cast LiDAR, six cameras, nuScenes layout, training."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ggsd import geom
from ggsd.config import load_config
from ggsd.data.labels import NUSCENES16
from ggsd.data.openscene import OpenSceneDataset, read_superpoints, superpoints_path
from ggsd.errors import ConfigError
from ggsd.eval.evaluate import evaluate
from ggsd.synthetic.dataset import OUTDOOR_DATASET as DATASET
from ggsd.synthetic.dataset import TEACHER, write_synthetic_outdoor_dataset
from ggsd.synthetic.lidar import LidarSpec, lidar_sweep
from ggsd.synthetic.streets import (
    OUTDOOR_VOCABULARY,
    VOCABULARY_TO_CLASS,
    camera_rig,
    generate_outdoor_scene,
)
from ggsd.synthetic.teacher import SimulatedTeacher, TeacherNoise, outdoor_teacher
from ggsd.text import MiniLMTextEncoder
from ggsd.train.checkpoint import load_model
from ggsd.train.engine import train

CONFIG = Path(__file__).resolve().parents[1] / "python/ggsd/configs/synthetic_outdoor.toml"
CLEAN = TeacherNoise(0, 3, 0, 0, 0, 0, 0, 0, 0)
SMALL = LidarSpec(azimuth_steps=256)  # ~7.5k points per sweep (the default sweep has ~33k)


@pytest.fixture(scope="module")
def encoder() -> MiniLMTextEncoder:
    return MiniLMTextEncoder()


@pytest.fixture(scope="module")
def outdoor(tmp_path_factory: pytest.TempPathFactory, encoder: MiniLMTextEncoder) -> Path:
    root = tmp_path_factory.mktemp("outdoor")
    write_synthetic_outdoor_dataset(
        root, encoder, train_scenes=2, val_scenes=2, lidar=SMALL, progress=False
    )
    return root


def _overrides(root: Path, *extra: str) -> list[str]:
    return [f'data.root="{root}"', "experiment.device=cpu", *extra]


def test_vocabulary_maps_to_nuscenes16() -> None:
    assert len(OUTDOOR_VOCABULARY) == NUSCENES16.num_prompts + 1
    assert OUTDOOR_VOCABULARY[-1] == "sky" and VOCABULARY_TO_CLASS[-1] == 255
    for word, k in zip(OUTDOOR_VOCABULARY, VOCABULARY_TO_CLASS[:-1]):
        assert NUSCENES16.prompt_to_class[NUSCENES16.prompt_names.index(word)] == k


def test_lidar_points_lie_on_their_hit_triangles() -> None:
    scene = generate_outdoor_scene(4, lidar=SMALL)
    assert scene.label_set == "nuscenes16"
    # The sweep is a pure function of the mesh: recast it and check every return.
    sweep = lidar_sweep(geom.MeshRaycaster(scene.mesh_vertices, scene.mesh_faces), SMALL)
    np.testing.assert_array_equal(sweep.points, scene.points)
    np.testing.assert_array_equal(scene.labels, scene.face_labels[sweep.triangle_ids])
    assert 0.5 * 32 * 256 < len(scene.points) <= 32 * 256  # most rays return
    v = scene.mesh_vertices.astype(np.float64)[scene.mesh_faces[sweep.triangle_ids]]
    p = scene.points.astype(np.float64)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.abs(((p - v[:, 0]) * n).sum(1)).max() < 2e-3  # on the triangle's plane (float32)
    # Inside the triangle: barycentric coordinates in [0, 1] (within float32 slack).
    e1, e2, d = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], p - v[:, 0]
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d1, d2 = (d * e1).sum(1), (d * e2).sum(1)
    den = d11 * d22 - d12**2
    b1, b2 = (d22 * d1 - d12 * d2) / den, (d11 * d2 - d12 * d1) / den
    assert min(b1.min(), b2.min(), (1 - b1 - b2).min()) > -1e-3
    # Rings: each point lies on one of the 32 beams, within range, and the sky is never hit.
    rel = p - SMALL.origin
    elevation = np.rad2deg(np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1])))
    beams = np.linspace(-30, 10, 32)
    assert np.abs(elevation[:, None] - beams[None]).min(1).max() < 1e-2
    assert np.linalg.norm(rel, axis=1).max() <= SMALL.max_range + 1e-3
    assert (scene.labels != 255).all()
    names = {NUSCENES16.class_names[k] for k in np.unique(scene.labels)}
    assert {"driveable surface", "sidewalk", "terrain", "car", "manmade", "vegetation"} <= names
    # Normals face the sensor.
    assert ((scene.normals * rel).sum(1) <= 1e-6).all()


def test_lidar_occludes_and_is_deterministic() -> None:
    scene = generate_outdoor_scene(1, lidar=SMALL)
    again = generate_outdoor_scene(1, lidar=SMALL)
    np.testing.assert_array_equal(scene.points, again.points)
    other = generate_outdoor_scene(2, lidar=SMALL)
    assert not np.array_equal(scene.points[:100], other.points[:100])
    # A ray-cast sweep has one return per ray: no two points along one firing direction.
    rel = scene.points.astype(np.float64) - SMALL.origin
    unit = np.round(rel / np.linalg.norm(rel, axis=1, keepdims=True), 4)
    assert len(np.unique(unit, axis=0)) == len(unit)


def test_lidar_spec_checks_and_range_noise() -> None:
    with pytest.raises(ConfigError, match="beams"):
        LidarSpec(beams=0)
    with pytest.raises(ConfigError, match="elevation"):
        LidarSpec(min_elevation_deg=20.0)
    noisy = LidarSpec(azimuth_steps=64, range_noise=0.02)
    scene = generate_outdoor_scene(0, lidar=noisy)
    exact = generate_outdoor_scene(0, lidar=dataclasses.replace(noisy, range_noise=0.0))
    assert 0 < np.abs(scene.points - exact.points).max() < 0.2


def test_camera_rig_surrounds_the_ego() -> None:
    rig = camera_rig((90, 160))
    assert len(rig) == 6
    headings = [np.degrees(np.arctan2(pose[1, 2], pose[0, 2])) % 360 for _, _, pose in rig]
    assert sorted(np.round(headings)) == [0, 55, 110, 180, 250, 305]
    # 70° horizontal field of view: together the six cover the full circle.
    k = rig[0][1]
    assert np.isclose(2 * np.degrees(np.arctan(80 / k[0, 0])), 70.0)


def test_outdoor_teacher_renders_sky_and_street(encoder: MiniLMTextEncoder) -> None:
    from ggsd.synthetic.teacher import render_frame

    scene = generate_outdoor_scene(0, lidar=SMALL)
    caster = geom.MeshRaycaster(scene.mesh_vertices, scene.mesh_faces)
    name, k, pose = camera_rig((45, 80))[0]
    frame = render_frame(scene, caster, k, pose, (45, 80), name)
    assert (frame.triangle_ids >= 0).all()  # the sky box closes the world
    words = {OUTDOOR_VOCABULARY[i] for i in np.unique(scene.face_dataset_ids[frame.triangle_ids])}
    assert {"sky", "road"} <= words
    teacher = outdoor_teacher(encoder, CLEAN)
    feats = teacher(frame, scene, np.random.default_rng(0), np.arange(len(OUTDOOR_VOCABULARY)))
    assert feats.shape == (teacher.channels, 23, 40)
    with pytest.raises(ConfigError, match="vocabulary_ids"):
        SimulatedTeacher(encoder, vocabulary=("road", "sky"), vocabulary_ids=(0,))


def test_nuscenes_layout_round_trip(outdoor: Path) -> None:
    assert (outdoor / f"{DATASET}_3d" / "train").is_dir()
    ds = OpenSceneDataset(outdoor, DATASET, "val", TEACHER, superpoints=True)
    assert ds.names == ["synthetic_street_002", "synthetic_street_003"]
    scene = ds.load(0)
    assert scene.colors is None  # nuScenes has no colours
    # One feature file per scene (<scene>.pt), like OpenScene's nuScenes features.
    assert ds.feature_paths[0][0].name == "synthetic_street_002.pt"
    expected = generate_outdoor_scene(2, lidar=SMALL)
    np.testing.assert_array_equal(scene.points, expected.points)
    np.testing.assert_array_equal(scene.labels, expected.labels)
    assert scene.feature_mask is not None and scene.features is not None
    assert scene.feature_mask.sum() == len(scene.features) and scene.features.shape[1] == 384
    assert 0.5 < scene.feature_mask.mean() < 1.0  # the cameras miss the ground under the car
    sp = read_superpoints(superpoints_path(outdoor, DATASET, scene.name), scene.num_points)
    assert sp.params["method"] == "outdoor" and sp.params["plane_threshold"] == 0.2
    np.testing.assert_array_equal(sp.superpoint_ids, geom.outdoor_superpoints(scene.points))


def test_fused_outdoor_teacher_is_above_chance_and_below_truth(
    outdoor: Path, tmp_path: Path, encoder: MiniLMTextEncoder
) -> None:
    write_synthetic_outdoor_dataset(
        tmp_path, encoder, train_scenes=2, val_scenes=2, lidar=SMALL, noise=CLEAN, progress=False
    )
    miou = {}
    for name, root in (("noisy", outdoor), ("clean", tmp_path)):
        config = load_config(CONFIG, _overrides(root))
        # The teacher's quality on the points it sees (unseen ones are no prediction, not wrong).
        report = evaluate(
            None, config, mode="fusion", split="val", unseen="skip", encoder=encoder, progress=False
        )
        miou[name] = report.scores.miou
    chance = 1 / 8  # ~8 nuScenes16 classes present per street
    assert miou["noisy"] > 2 * chance  # clearly above chance
    assert miou["noisy"] < 0.6  # clearly below the ground truth (1.0)
    assert miou["clean"] > miou["noisy"] + 0.15  # the difficulty knobs do what they say
    # Without an occlusion test even a perfect teacher is not perfect (nuScenes' fusion).
    assert miou["clean"] < 0.98


def test_outdoor_config_trains_and_evaluates(
    outdoor: Path, tmp_path: Path, encoder: MiniLMTextEncoder
) -> None:
    config = load_config(
        CONFIG,
        _overrides(
            outdoor,
            f'experiment.output_dir="{tmp_path / "run"}"',
            "experiment.deterministic=true",
            "train.stage1_epochs=1",
            "train.stage2_epochs=0",
            # The config's data path (ones input, outdoor superpoints, nuScenes16 prompts) on
            # one scene per split and the half-width network: a test, not a training run.
            "data.max_scenes=1",
            "model.backbone=MinkUNet14S",
        ),
    )
    assert config.data.voxel_size == 0.05 and config.data.input_features == "ones"
    assert config.data.superpoints == "outdoor" and config.data.label_set == "nuscenes16"
    result = train(config, progress=False)
    assert len(result.history) == 1 and np.isfinite(result.history[0]["pixel"])
    model, saved = load_model(result.checkpoint)
    report = evaluate(model, saved, mode="distill", encoder=encoder, progress=False)
    # Every labelled point of the one validation street is predicted and scored.
    street = OpenSceneDataset(outdoor, DATASET, "val", TEACHER).load(0)
    assert report.coverage == 1.0
    assert report.scores.num_points == int((street.labels != 255).sum())
    assert 0.0 <= report.scores.miou <= 1.0


def test_cli_writes_the_outdoor_dataset(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from ggsd.cli import main

    argv = ["synthetic", "outdoor", str(tmp_path), "--train-scenes", "1", "--val-scenes", "1"]
    assert main([*argv, "--azimuth-steps", "64", "--quiet"]) == 0
    assert "1 train + 1 val scenes" in capsys.readouterr().out
    for split, index in (("train", 0), ("val", 1)):
        name = f"synthetic_street_{index:03d}"
        assert (tmp_path / f"{DATASET}_3d" / split / f"{name}.pth").is_file()
        assert (tmp_path / f"{DATASET}_multiview_{TEACHER}" / f"{name}.pt").is_file()
        assert superpoints_path(tmp_path, DATASET, name).is_file()
