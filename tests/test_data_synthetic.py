"""SYNTHETIC scenes: determinism, class coverage, geometry consistency."""

from __future__ import annotations

import numpy as np
import pytest

from ggsd.data.labels import NYU40, SCANNET20
from ggsd.errors import ConfigError
from ggsd.synthetic import mesh, rooms


def _same(a: mesh.SyntheticScene, b: mesh.SyntheticScene) -> bool:
    return all(
        np.array_equal(getattr(a, f), getattr(b, f))
        for f in (
            "mesh_vertices",
            "mesh_faces",
            "face_labels",
            "face_colors",
            "points",
            "colors",
            "normals",
            "labels",
        )
    )


def test_indoor_deterministic_and_seed_dependent() -> None:
    a = rooms.generate_indoor_scene(3, 5000)
    assert _same(a, rooms.generate_indoor_scene(3, 5000))
    assert not _same(a, rooms.generate_indoor_scene(4, 5000))
    assert a.name == "synthetic_indoor_3"


def test_indoor_classes_and_geometry() -> None:
    seen_nyu: set[int] = set()
    seen_20: set[int] = set()
    for seed in range(8):
        s = rooms.generate_indoor_scene(seed, 20_000)
        assert s.points.shape == (20_000, 3) and s.points.dtype == np.float32
        assert s.colors.min() >= 0 and s.colors.max() <= 1
        np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1, atol=1e-5)
        labels = set(np.unique(s.labels).tolist())
        assert labels <= set(range(20)) | {255}
        assert len(labels - {255}) >= 8  # floor, wall, door, window, picture and furniture
        # Labels follow the faces; the NYU40 → ScanNet20 map is the benchmark's.
        np.testing.assert_array_equal(
            s.face_labels, SCANNET20.remap_dataset_ids(s.face_dataset_ids)
        )
        seen_nyu |= set(np.unique(s.face_dataset_ids).tolist())
        seen_20 |= labels - {255}
        # Every point lies on the mesh's bounding box and the room is z-up from 0.
        lo, hi = s.mesh_vertices.min(0), s.mesh_vertices.max(0)
        assert (s.points >= lo - 1e-4).all() and (s.points <= hi + 1e-4).all()
        assert abs(float(s.points[:, 2].min())) < 1e-6
        scene = s.to_scene()
        assert scene.num_points == 20_000 and scene.name == s.name
    assert len(seen_20) >= 12, sorted(seen_20)
    tail = {18, 29, 35}  # pillow, box, lamp (NYU40 ids)
    assert tail <= seen_nyu, sorted(seen_nyu)


def test_indoor_points_on_their_faces() -> None:
    s = rooms.generate_indoor_scene(1, 3000)
    # Independent check: each floor point sits at z = 0 with normal +z; wall points face inwards.
    floor = s.labels == SCANNET20.class_index("floor")
    np.testing.assert_allclose(s.points[floor, 2], 0, atol=1e-6)
    np.testing.assert_allclose(
        s.normals[floor], np.tile([0, 0, 1], (int(floor.sum()), 1)), atol=1e-6
    )
    wall = s.labels == SCANNET20.class_index("wall")
    centre = np.array([*s.mesh_vertices[:, :2].mean(0), 1.0])
    assert (((centre - s.points[wall]) * s.normals[wall]).sum(1) > 0).all()


def test_indoor_nyu40_label_space() -> None:
    s = rooms.generate_indoor_scene(2, 4000, label_set="nyu40")
    np.testing.assert_array_equal(s.face_labels, s.face_dataset_ids - 1)  # NYU40 id − 1
    assert set(np.unique(s.labels).tolist()) <= set(np.unique(s.face_labels).tolist())
    ceiling = NYU40.class_index("ceiling")
    assert (s.labels == ceiling).any()
    with pytest.raises(ConfigError):
        rooms.generate_indoor_scene(0, 10, label_set="coco")


def test_visible_sampling_drops_hidden_surfaces() -> None:
    # A unit cube resting on a 4 × 4 m floor, seen from one eye above a floor corner: the cube's
    # bottom, the floor under it and the faces turned away from the eye are hidden.
    cube = mesh.MeshBuilder()
    cube.quad(
        np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]]), rooms.FLOOR, np.ones(3), 0
    )
    cube.box((0, 0, 0), (1, 1, 1), rooms.CABINET, np.ones(3), 1)
    vertices, faces, ids, _, _ = cube.build()
    eye = np.array([[-1.9, -1.9, 2.5]])
    rng = np.random.default_rng(0)
    points, face, _ = mesh.sample_visible_surface(vertices, faces, 4000, eye, rng)
    assert points.shape == (4000, 3)
    on_cube = ids[face] == rooms.CABINET
    # Independent oracle: only the cube faces x = 0, y = 0 and z = 1 face the eye (up to the
    # test's 1 cm tolerance at their edges).
    p = points[on_cube]
    front = (p[:, 0] < 0.01) | (p[:, 1] < 0.01) | (p[:, 2] > 0.99)
    assert front.all() and on_cube.sum() > 100

    def under_cube(q: np.ndarray) -> np.ndarray:
        inside = (q[:, 0] > 0.01) & (q[:, 0] < 0.99) & (q[:, 1] > 0.01) & (q[:, 1] < 0.99)
        return inside & (q[:, 2] < 1e-6)

    assert not under_cube(points).any()
    # Without the visibility test, the floor under the cube and the cube's bottom are sampled.
    everything = mesh.sample_surface(vertices, faces, 4000, np.random.default_rng(0))[0]
    assert under_cube(everything).sum() > 50
    with pytest.raises(ConfigError, match="eyes"):
        mesh.sample_visible_surface(vertices, faces, 10, np.zeros((0, 3)), rng)
    with pytest.raises(Exception, match="eyes"):
        mesh.sample_visible_surface(vertices, faces, 10, np.array([[0.0, np.nan, 1.0]]), rng)
    with pytest.raises(Exception, match="eyes"):
        mesh.sample_visible_surface(vertices, faces, 10, np.zeros((2, 2)), rng)
    # From inside the cube only its 6 m² of the 22 m² are in sight: one round of 2N candidates
    # cannot give N visible points.
    with pytest.raises(ConfigError, match="visible"):
        mesh.sample_visible_surface(
            vertices, faces, 1000, np.array([[0.5, 0.5, 0.5]]), rng, max_rounds=1
        )


def test_scanned_room_has_almost_no_hidden_object_bottoms() -> None:
    def bottoms(scene: mesh.SyntheticScene) -> int:
        # Points of objects (not floor) on the floor plane, facing down: never seen by a scan.
        obj = scene.labels != SCANNET20.class_index("floor")
        return int((obj & (scene.points[:, 2] < 1e-4) & (scene.normals[:, 2] < -0.9)).sum())

    full = rooms.generate_indoor_scene(5, 20_000, scanned=False)
    scanned = rooms.generate_indoor_scene(5, 20_000)
    # What is left lies within the 1 cm line-of-sight tolerance of a visible edge.
    assert bottoms(full) > 200
    assert bottoms(scanned) < bottoms(full) / 10
    np.testing.assert_array_equal(full.mesh_faces, scanned.mesh_faces)  # same room
