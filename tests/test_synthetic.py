"""ggsd.synthetic: pinned scenes (the benchmark data must not drift) and the fixtures."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from ggsd.errors import ConfigError
from ggsd.synthetic.lidar import LidarSpec
from ggsd.synthetic.mesh import MeshBuilder, face_normals, sample_surface
from ggsd.synthetic.rooms import (
    BOX,
    BOX_ROOM,
    CEILING,
    FLOOR,
    WALL,
    box_room_area,
    box_room_cloud,
    box_room_mesh,
    furnished_room_cloud,
    generate_indoor_scene,
    room_cameras,
)
from ggsd.synthetic.streets import box_street_sweep, generate_outdoor_scene


def _digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()[:16]


# Values of the generators as the demo and bench_ablation measured them (seeded; recorded when
# the generators moved into ggsd.synthetic, whose move left every array bitwise the same).
# Integer arrays are pinned exactly, float arrays by their float64 sum and one row.
INDOOR_INTS = {
    "mesh_faces": "3da9b0c212e77538",
    "face_dataset_ids": "421b285ca888513b",
    "face_instances": "9c089ecf82e4df24",
    "labels": "2e071be63afa29fb",
    "instances": "cbb34ca836c52039",
}
OUTDOOR_INTS = {
    "mesh_faces": "04f2d5cc1f6ca153",
    "face_dataset_ids": "fcf260424fa7f439",
    "face_instances": "1baddab861a8d47d",
    "labels": "8f377eacb69a50b9",
    "instances": "26d45805388d338f",
}


def test_indoor_scene_is_pinned() -> None:
    scene = generate_indoor_scene(3, 3000)
    assert {k: _digest(getattr(scene, k)) for k in INDOOR_INTS} == INDOOR_INTS
    sums = [float(getattr(scene, k).astype(np.float64).sum()) for k in
            ("mesh_vertices", "points", "colors", "normals")]  # fmt: skip
    np.testing.assert_allclose(sums, [1777.9270547628403, 16595.31083097891, 6272.053937830031,
                                      -36.0], rtol=1e-9, atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(scene.points[0], [3.4782521724700928, 2.6247456073760986, 0.9])
    np.testing.assert_allclose(scene.colors[-1], [0.8041282296, 0.8382395506, 0.7854317427])


def test_outdoor_scene_is_pinned() -> None:
    scene = generate_outdoor_scene(2, lidar=LidarSpec(azimuth_steps=360, range_noise=0.02))
    assert {k: _digest(getattr(scene, k)) for k in OUTDOOR_INTS} == OUTDOOR_INTS
    assert len(scene.points) == 11036
    sums = [float(getattr(scene, k).astype(np.float64).sum()) for k in
            ("mesh_vertices", "points", "normals")]  # fmt: skip
    np.testing.assert_allclose(sums, [2090.591643229127, 13068.475722999538, 6164.0], rtol=1e-9)
    np.testing.assert_allclose(scene.points[0], [3.130472183227539, 0.0, -0.007378953974694014])


def test_box_street_sweep_sees_ground_and_objects() -> None:
    sweep = box_street_sweep(8000, seed=2)
    assert sweep.points.shape == (8000, 3) and sweep.points.dtype == np.float32
    assert sweep.labels.dtype == np.int64 and sweep.colors.dtype == np.uint8
    ground = sweep.labels == 0
    assert 0.3 < ground.mean() < 0.9  # the road and many objects both return
    np.testing.assert_allclose(sweep.points[ground, 2], 0.0, atol=0.05)  # 1 cm range noise
    assert len(np.unique(sweep.labels)) > 10
    assert np.linalg.norm(sweep.points - [0, 0, 1.8], axis=1).max() < 50.0 + 0.1
    assert _digest(sweep.labels) == _digest(box_street_sweep(8000, seed=2).labels)
    assert _digest(sweep.labels) != _digest(box_street_sweep(8000, seed=3).labels)
    with pytest.raises(ConfigError, match="num_points"):
        box_street_sweep(0)


def test_furnished_room_cloud_is_a_scaled_fixed_layout() -> None:
    room = furnished_room_cloud(5000, seed=0)
    assert room.points.shape == (5000, 3) and room.colors.dtype == np.uint8
    small = furnished_room_cloud(5000, size=(3.0, 2.5, 2.4), seed=0)
    assert np.array_equal(np.unique(room.labels), np.unique(small.labels))  # same furniture
    assert small.points[:, :2].max() < 3.0 + 0.02 < room.points[:, :2].max()
    np.testing.assert_allclose(np.linalg.norm(room.normals, axis=1), 1.0, rtol=1e-6)
    with pytest.raises(ConfigError, match="num_points"):
        furnished_room_cloud(0)


def test_box_room_mesh_and_cameras() -> None:
    vertices, faces = box_room_mesh(4000)
    assert vertices.dtype == np.float64 and faces.dtype == np.int64
    assert 3000 < len(faces) < 5500
    np.testing.assert_allclose(vertices.max(0), BOX_ROOM)
    points = sample_surface(vertices, faces, 2000, np.random.default_rng(0))[0]
    assert points.shape == (2000, 3) and (points >= -1e-9).all()
    poses = room_cameras(3, seed=2)
    assert len(poses) == 3
    for pose in poses:
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
        assert 1.2 <= pose[2, 3] <= 1.8
    with pytest.raises(ConfigError, match="num_triangles"):
        box_room_mesh(0)


def test_box_room_cloud_samples_the_box_room_uniformly() -> None:
    # 6 × 5 × 3 m: floor 30 + walls 66 + boxes (0.96 + 3.2) + (1.12 + 7.04) m², ceiling 30.
    assert box_room_area() == pytest.approx(108.32)
    assert box_room_area(ceiling=True) == pytest.approx(138.32)
    assert box_room_area((3.0, 2.5, 1.5)) == pytest.approx(108.32 / 4)  # area ∝ scale²
    room = box_room_cloud(20_000, seed=3)
    assert room.points.shape == (20_000, 3) and room.colors.dtype == np.uint8
    assert (room.points >= 0).all() and (room.points <= np.array(BOX_ROOM) + 1e-6).all()
    np.testing.assert_allclose(np.linalg.norm(room.normals, axis=1), 1.0, rtol=1e-6)
    shares = {label: np.mean(room.labels == label) for label in (FLOOR, WALL, BOX)}
    assert shares[FLOOR] == pytest.approx(30 / 108.32, abs=0.01)
    assert shares[WALL] == pytest.approx(66 / 108.32, abs=0.01)
    assert shares[BOX] == pytest.approx(12.32 / 108.32, abs=0.01)
    small = box_room_cloud(5_000, size=(2.0, 1.6, 1.2), seed=3, ceiling=True)
    assert small.points.max(0) == pytest.approx([2.0, 1.6, 1.2], abs=0.01)
    assert (small.labels == CEILING).any()
    assert _digest(room.points) == _digest(box_room_cloud(20_000, seed=3).points)
    assert _digest(room.points) != _digest(box_room_cloud(20_000, seed=4).points)
    with pytest.raises(ConfigError, match="num_points"):
        box_room_cloud(0)
    with pytest.raises(ConfigError, match="size"):
        box_room_cloud(10, size=(1.0, 0.0, 1.0))


def test_tessellated_box_faces_outwards_and_keeps_its_area() -> None:
    lo, hi = np.array([1.0, 2.0, 0.0]), np.array([2.0, 2.5, 0.8])
    for spacing in (None, 0.1):
        mb = MeshBuilder()
        mb.box(tuple(lo), tuple(hi), 3, np.ones(3), 1, spacing=spacing)
        vertices, faces, ids, _, instances = mb.build()
        tri = vertices[faces].astype(np.float64)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        np.testing.assert_allclose(0.5 * np.linalg.norm(cross, axis=1).sum(), 3.4, rtol=1e-6)
        outward = ((tri.mean(1) - (lo + hi) / 2) * cross).sum(1)
        assert (outward > 0).all()
        assert (ids == 3).all() and (instances == 1).all()
    assert len(faces) > 200  # 0.1 m quads: (10·5 + 5·8 + 10·8)·2 sides·2 triangles
    np.testing.assert_allclose(face_normals(vertices, faces)[:1], [[0.0, 0.0, -1.0]], atol=1e-6)
    with pytest.raises(ConfigError, match="spacing"):
        MeshBuilder().box((0, 0, 0), (1, 1, 1), 0, np.ones(3), 0, spacing=0.0)
