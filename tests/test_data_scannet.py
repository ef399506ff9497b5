"""Raw ScanNet scenes, frames and generic point-cloud files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from plyfile import PlyData, PlyElement

from ggsd.data import scannet as S
from ggsd.data.labels import nyu40_to_scannet20
from ggsd.errors import ConfigError, DataError


def _write_mesh(path: Path, vertices, colors, faces, labels=None, text=False) -> None:
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if labels is not None:
        fields += [("label", "u2")]
    v = np.empty(len(vertices), dtype=fields)
    v["x"], v["y"], v["z"] = vertices.T
    if colors is not None:
        v["red"], v["green"], v["blue"] = colors.T
    if labels is not None:
        v["label"] = labels
    elements = [PlyElement.describe(v, "vertex")]
    if faces is not None:
        f = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
        f["vertex_indices"] = faces
        elements.append(PlyElement.describe(f, "face"))
    PlyData(elements, text=text).write(str(path))


def _pyramid():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], np.float32)
    f = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    return v, f


def test_read_scannet_scene(tmp_path: Path, rng: np.random.Generator) -> None:
    d = tmp_path / "scene0007_00"
    d.mkdir()
    v, f = _pyramid()
    colors = rng.integers(0, 256, (5, 3)).astype(np.uint8)
    nyu = np.array([1, 2, 22, 39, 0])
    _write_mesh(d / "scene0007_00_vh_clean_2.ply", v, colors, f)
    _write_mesh(d / "scene0007_00_vh_clean_2.labels.ply", v, colors, f, labels=nyu)
    s = S.read_scannet_scene(d)
    assert s.name == "scene0007_00"
    np.testing.assert_array_equal(s.points, v)
    np.testing.assert_allclose(s.colors, colors / 255.0, atol=1e-6)
    np.testing.assert_array_equal(s.labels, [0, 1, 255, 19, 255])
    np.testing.assert_array_equal(s.labels, nyu40_to_scannet20(nyu))
    np.testing.assert_allclose(s.normals[4], [0, 0, 1], atol=1e-6)  # apex: symmetric sides
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1, atol=1e-6)
    np.testing.assert_array_equal(
        S.read_scannet_scene(d, label_set="nyu40").labels, [0, 1, 21, 38, 255]
    )
    with pytest.raises(ConfigError):
        S.read_scannet_scene(d, label_set="coco")
    _write_mesh(d / "scene0007_00_vh_clean_2.labels.ply", v[:4], colors[:4], None, labels=nyu[:4])
    with pytest.raises(DataError, match="4 labels for 5 vertices"):
        S.read_scannet_scene(d)


def test_read_point_cloud_formats(tmp_path: Path, o3d) -> None:
    v, f = _pyramid()
    _write_mesh(tmp_path / "a.ply", v, None, f, text=True)
    s = S.read_point_cloud(tmp_path / "a.ply")
    assert s.colors is None and s.normals is not None and s.name == "a"
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v.astype(np.float64)),
        o3d.utility.Vector3iVector(f.astype(np.int32)),
    )
    o3d.io.write_triangle_mesh(str(tmp_path / "b.obj"), mesh)
    b = S.read_point_cloud(tmp_path / "b.obj")
    assert b.num_points == 5
    # OBJ export may reorder vertices: compare each vertex's normal by position.
    order = [int(np.flatnonzero((v == p).all(1))[0]) for p in b.points]
    np.testing.assert_allclose(b.normals, s.normals[order], atol=1e-6)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v.astype(np.float64)))
    o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), pc)
    np.testing.assert_allclose(S.read_point_cloud(tmp_path / "c.pcd").points, v)


def test_read_ply_errors(tmp_path: Path) -> None:
    (tmp_path / "junk.ply").write_text("not a ply")
    with pytest.raises(DataError, match=r"junk\.ply"):
        S.read_point_cloud(tmp_path / "junk.ply")
    with pytest.raises(DataError, match="no such file"):
        S.read_point_cloud(tmp_path / "none.ply")


def _frames(root: Path, n: int, rng: np.random.Generator, size=(240, 320)) -> dict:
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    depth_mm = {}
    for i in range(n):
        Image.fromarray(rng.integers(0, 256, (*size, 3), dtype=np.uint8)).save(
            root / "color" / f"{i}.jpg"
        )
        d = rng.integers(0, 5000, size).astype(np.uint16)
        Image.fromarray(d).save(root / "depth" / f"{i}.png")
        depth_mm[i] = d
        pose = np.eye(4)
        pose[:3, 3] = [i, 0, 0]
        if i == 2:
            pose[0, 0] = -np.inf  # lost tracking
        np.savetxt(root / "pose" / f"{i}.txt", pose)
    k = np.eye(4)
    k[0, 0] = k[1, 1] = 500.0
    k[0, 2], k[1, 2] = 319.5, 239.5
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", k)
    return depth_mm


def test_iter_frames(tmp_path: Path, rng: np.random.Generator) -> None:
    depth_mm = _frames(tmp_path, 12, rng)
    frames = list(S.iter_frames(tmp_path, every=1))
    assert [f.name for f in frames] == [str(i) for i in range(12) if i != 2]  # numeric order
    f0 = frames[0]
    assert f0.color.shape == (240, 320, 3) and f0.color.dtype == np.uint8
    np.testing.assert_allclose(f0.depth, depth_mm[0] / 1000.0, rtol=1e-6)
    assert f0.depth.dtype == np.float32 and f0.image_size == (240, 320)
    # 640×480 intrinsics rescaled to 320×240 keeping pixel centres aligned.
    np.testing.assert_allclose(f0.intrinsics, [[250, 0, 159.5], [0, 250, 119.5], [0, 0, 1]])
    np.testing.assert_allclose(frames[3].camera_to_world[:3, 3], [4, 0, 0])
    np.testing.assert_allclose(
        frames[3].world_to_camera @ frames[3].camera_to_world, np.eye(4), atol=1e-12
    )
    every5 = [f.name for f in S.iter_frames(tmp_path, every=5, load_color=False)]
    assert every5 == ["0", "5", "10"]
    assert next(S.iter_frames(tmp_path, every=5, load_color=False)).color is None
    with pytest.raises(ConfigError, match="every"):
        next(S.iter_frames(tmp_path, every=0))
    (tmp_path / "pose" / "5.txt").write_text("1 2 3")
    with pytest.raises(DataError, match=r"5\.txt: expected a 4×4 matrix"):
        list(S.iter_frames(tmp_path, every=5))


def test_scale_intrinsics_round_trip() -> None:
    k = S.SCANNET_DEPTH_INTRINSICS
    half = S.scale_intrinsics(k, (480, 640), (240, 320))
    np.testing.assert_allclose(S.scale_intrinsics(half, (240, 320), (480, 640)), k)
    # A pixel centre maps to the same ray: pixel (u, v) at full size ↔ ((u+0.5)/2-0.5, …).
    ray = np.linalg.solve(k, [100.0, 50.0, 1.0])
    ray_half = np.linalg.solve(half, [(100 + 0.5) / 2 - 0.5, (50 + 0.5) / 2 - 0.5, 1.0])
    np.testing.assert_allclose(ray, ray_half)


def test_scannet200_labels_from_aggregation(tmp_path: Path) -> None:
    import json

    d = tmp_path / "scene0003_00"
    d.mkdir()
    tsv = tmp_path / "scannetv2-labels.combined.tsv"
    tsv.write_text(
        "id\traw_category\tcategory\tcount\tnyu40id\n"
        "2\tchair\tchair\t100\t5\n"
        "13\tpillow\tpillow\t50\t18\n"
        "1191\tmattress\tmattress\t3\t4\n"
        "12\twhatever\twhatever\t1\t40\n"
    )
    seg_indices = [7, 7, 3, 3, 9, 5, 5, 11]
    (d / "scene0003_00_vh_clean_2.0.010000.segs.json").write_text(
        json.dumps({"segIndices": seg_indices})
    )
    groups = [
        {"label": "chair", "segments": [7]},
        {"label": "pillow", "segments": [3]},
        {"label": "mattress", "segments": [5]},
        {"label": "whatever", "segments": [11]},
    ]
    (d / "scene0003_00.aggregation.json").write_text(json.dumps({"segGroups": groups}))
    got = S.read_scannet_aggregated_labels(d, tsv)
    # ScanNet200 indices: chair = 1, pillow = 11, mattress = 199; id 12 is not in ScanNet200.
    np.testing.assert_array_equal(got, [1, 1, 11, 11, 255, 199, 199, 255])
    np.testing.assert_array_equal(
        S.read_scannet_aggregated_labels(d, tsv, label_set="scannet20"),
        [4, 4, 255, 255, 255, 3, 3, 255],
    )
    np.testing.assert_array_equal(
        S.read_scannet_aggregated_labels(d, tsv, label_set="nyu40"),
        [4, 4, 17, 17, 255, 3, 3, 39],
    )
    groups.append({"label": "unicorn", "segments": [9]})
    (d / "scene0003_00.aggregation.json").write_text(json.dumps({"segGroups": groups}))
    with pytest.raises(DataError, match="unicorn"):
        S.read_scannet_aggregated_labels(d, tsv)


def test_quad_faces_are_triangulated(tmp_path: Path) -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    vert = np.empty(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vert["x"], vert["y"], vert["z"] = v.T
    face = np.empty(1, dtype=[("vertex_indices", "i4", (4,))])
    face["vertex_indices"] = [[0, 1, 2, 3]]
    PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")]).write(
        str(tmp_path / "q.ply")
    )
    ply = S.read_ply(tmp_path / "q.ply")
    np.testing.assert_array_equal(ply.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(S.read_point_cloud(tmp_path / "q.ply").normals, [[0, 0, 1]] * 4)


# --- bad values in point-cloud files (issue #17) ---------------------------------------------


def _write_cloud(path: Path, **columns: np.ndarray) -> Path:
    n = len(next(iter(columns.values())))
    v = np.empty(n, dtype=[(k, a.dtype.str) for k, a in columns.items()])
    for k, a in columns.items():
        v[k] = a
    PlyData([PlyElement.describe(v, "vertex")]).write(str(path))
    return path


def _xyz(n: int = 4, dtype: str = "f4") -> dict[str, np.ndarray]:
    return {k: np.arange(n, dtype=dtype) for k in ("x", "y", "z")}


def test_ply_coordinates_that_overflow_float32_name_file_and_vertex(tmp_path: Path) -> None:
    cols = _xyz(dtype="f8")
    cols["y"][2] = 1e39
    path = _write_cloud(tmp_path / "huge.ply", **cols)
    with pytest.raises(DataError, match=r"huge\.ply: vertex coordinates must be finite.*vertex 2"):
        S.read_point_cloud(path)


@pytest.mark.parametrize("what", ["colours", "normals"])
def test_ply_nan_colours_or_normals_name_the_file(tmp_path: Path, what: str) -> None:
    cols = _xyz()
    names = ("red", "green", "blue") if what == "colours" else ("nx", "ny", "nz")
    for k in names:
        cols[k] = np.full(4, 0.5, np.float32)
    cols[names[1]][3] = np.nan
    path = _write_cloud(tmp_path / "bad.ply", **cols)
    with pytest.raises(DataError, match=rf"bad\.ply: vertex {what} must be finite.*vertex 3"):
        S.read_point_cloud(path)


def test_ply_fractional_labels_and_empty_clouds_are_refused(tmp_path: Path) -> None:
    cols = {**_xyz(), "label": np.array([1.0, 2.5, 3.0, 4.0], np.float32)}
    with pytest.raises(DataError, match=r"lab\.ply: vertex labels must be integers"):
        S.read_point_cloud(_write_cloud(tmp_path / "lab.ply", **cols))
    with pytest.raises(DataError, match=r"empty\.ply: the point cloud is empty"):
        S.read_point_cloud(_write_cloud(tmp_path / "empty.ply", **_xyz(0)))
