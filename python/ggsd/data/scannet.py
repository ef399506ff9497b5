"""Raw ScanNet scenes (meshes, labels, RGB-D frames) and generic point-cloud / mesh files.

A ScanNet scene folder (as ScanNet's ``download-scannet.py`` and its SensReader export it)::

    <scene>/<scene>_vh_clean_2.ply          mesh, vertex x y z red green blue (uint8)
    <scene>/<scene>_vh_clean_2.labels.ply   same vertices, property ``label`` = NYU40 id
    <scene>/color/<i>.jpg                   RGB frames
    <scene>/depth/<i>.png                   uint16 depth, millimetres (0 = invalid)
    <scene>/pose/<i>.txt                    4×4 camera-to-world (may contain -inf: skipped)
    <scene>/intrinsic/intrinsic_depth.txt   4×4 (upper-left 3×3 used), for 640×480 depth

OpenScene's 2D preprocessing keeps the same ``color``/``depth``/``pose`` structure (320×240).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ggsd._types import PathLike
from ggsd.data.labels import nyu40_to_index, nyu40_to_scannet20
from ggsd.data.openscene import read_scene_3d
from ggsd.data.scene import Scene, mesh_vertex_normals
from ggsd.errors import ConfigError, DataError
from ggsd.fusion import Frame  # the one concrete frame record (re-exported here)
from ggsd.geom.camera import scale_intrinsics  # one implementation (re-exported here)

#: ScanNet's default depth intrinsics (fx = fy, cx, cy) at 640 × 480 (DESIGN.md).
SCANNET_DEPTH_INTRINSICS = np.array(
    [[577.870605, 0.0, 319.5], [0.0, 577.870605, 239.5], [0.0, 0.0, 1.0]]
)
#: The image size (height, width) the depth intrinsics refer to.
SCANNET_DEPTH_SIZE = (480, 640)
#: ScanNet depth PNGs store millimetres.
SCANNET_DEPTH_SCALE = 1000.0


# --- PLY / meshes ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class PlyContents:
    """The vertex and face data of a PLY file.

    Attributes:
        vertices: (V, 3) float32 positions.
        colors: (V, 3) float32 in [0, 1] (from uint8 ``red green blue``), or None.
        normals: (V, 3) float32 from ``nx ny nz``, or None.
        labels: (V,) int64 from a ``label`` property, or None.
        faces: (F, 3) int64 triangle indices, or None (polygons are fan-triangulated).
    """

    vertices: np.ndarray
    colors: Optional[np.ndarray]
    normals: Optional[np.ndarray]
    labels: Optional[np.ndarray]
    faces: Optional[np.ndarray]


def read_ply(path: PathLike) -> PlyContents:
    """Reads a PLY point cloud or mesh with plyfile (ASCII or binary)."""
    from plyfile import PlyData, PlyParseError

    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such file")
    try:
        ply = PlyData.read(str(p))
    except (PlyParseError, ValueError, OSError, IndexError) as err:
        raise DataError(f"{p}: not a readable PLY file: {err}") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise DataError(f"{p}: no 'vertex' element (elements: {names})")
    v = ply["vertex"].data
    props = set(v.dtype.names or ())
    if not {"x", "y", "z"} <= props:
        raise DataError(f"{p}: vertex element lacks x, y, z (has {sorted(props)})")
    # Checked as the float32 values kept: a float64 coordinate beyond ±3.4e38 becomes inf.
    with np.errstate(over="ignore", invalid="ignore"):
        vertices = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float32)
    _check_rows_finite(p, "vertex coordinates", vertices)
    colors = None
    if {"red", "green", "blue"} <= props:
        rgb = np.stack([v["red"], v["green"], v["blue"]], 1)
        scale = 255.0 if np.issubdtype(rgb.dtype, np.integer) else 1.0
        with np.errstate(over="ignore", invalid="ignore"):
            colors = rgb.astype(np.float32) / scale
        _check_rows_finite(p, "vertex colours", colors)  # clipping would keep a NaN
        colors = np.clip(colors, 0.0, 1.0)
    normals = None
    if {"nx", "ny", "nz"} <= props:
        with np.errstate(over="ignore", invalid="ignore"):
            normals = np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(np.float32)
        _check_rows_finite(p, "vertex normals", normals)
    labels = None
    if "label" in props:
        raw = np.asarray(v["label"])
        if np.issubdtype(raw.dtype, np.floating) and not (
            np.isfinite(raw).all() and (raw == np.round(raw)).all()
        ):
            raise DataError(f"{p}: vertex labels must be integers")
        labels = raw.astype(np.int64)
    faces = None
    if "face" in names and len(ply["face"].data):
        fdata = ply["face"].data
        key = next((k for k in ("vertex_indices", "vertex_index") if k in fdata.dtype.names), None)
        if key is None:
            raise DataError(f"{p}: face element lacks vertex_indices (has {fdata.dtype.names})")
        faces = _triangulate(fdata[key])
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise DataError(f"{p}: face indices out of range 0..{len(vertices) - 1}")
    return PlyContents(vertices, colors, normals, labels, faces)


def _check_rows_finite(path: Path, what: str, array: np.ndarray) -> None:
    """Raises :class:`DataError` naming the file and the first row holding a NaN or inf."""
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path}: {what} must be finite (no NaN/inf); vertex {row} holds {array[row]} "
            f"({int(bad.sum())} bad of {array.shape[0]})"
        )


def _scene(path: Path, *args: Any, **kwargs: Any) -> Scene:
    """``Scene(*args, **kwargs)``, an invalid value reported as a DataError naming ``path``.

    The record's own checks do not know the file.
    """
    from ggsd.errors import GeomError

    try:
        scene = Scene(*args, **kwargs)
    except (GeomError, TypeError) as err:
        raise DataError(f"{path}: {err}") from None
    if scene.num_points == 0:
        raise DataError(f"{path}: the point cloud is empty (0 points)")
    return scene


def _triangulate(polygons: np.ndarray) -> np.ndarray:
    """(F, 3) int64 triangles from PLY face lists; polygons are fan-triangulated."""
    lengths = np.fromiter((len(poly) for poly in polygons), np.int64, len(polygons))
    if lengths.size and (lengths == 3).all():
        return np.stack(list(polygons)).astype(np.int64)  # the common case: all triangles
    tris = [[poly[0], poly[i], poly[i + 1]] for poly in polygons for i in range(1, len(poly) - 1)]
    return np.asarray(tris, np.int64).reshape(-1, 3)


def read_point_cloud(path: PathLike, name: Optional[str] = None) -> Scene:
    """Reads a user's scan (point cloud or mesh) as a :class:`Scene`.

    ``.ply`` is read with plyfile (colours, normals, ``label`` and faces when present; mesh vertex
    normals are computed from the faces); ``.pth`` as an OpenScene 3D file; every other format
    Open3D reads (``.pcd``, ``.xyz``, ``.obj``, ``.off``, ``.glb``, …) through Open3D, an optional
    dependency (``pip install "ggsd[open3d]"``). Point clouds without normals keep ``normals=None``.
    """
    p = Path(path)
    scene_name = name or p.stem
    suffix = p.suffix.lower()
    if suffix == ".pth":
        return read_scene_3d(p, scene_name)
    if suffix == ".ply":
        ply = read_ply(p)
        normals = ply.normals
        if normals is None and ply.faces is not None and len(ply.faces):
            normals = mesh_vertex_normals(ply.vertices, ply.faces)
        return _scene(p, ply.vertices, ply.colors, normals, ply.labels, name=scene_name)
    if not p.is_file():
        raise DataError(f"{p}: no such file")
    try:
        import open3d as o3d
    except (ImportError, OSError) as err:
        raise DataError(
            f"{p}: reading {suffix or 'this'} files needs Open3D "
            f"(pip install 'ggsd[open3d]'): {err}"
        ) from None
    mesh = o3d.io.read_triangle_mesh(p) if suffix in _MESH_SUFFIXES else None
    if mesh is not None and len(mesh.triangles):
        vertices = np.asarray(mesh.vertices, np.float32)
        colors = np.asarray(mesh.vertex_colors, np.float32) if mesh.has_vertex_colors() else None
        faces = np.asarray(mesh.triangles, np.int64)
        return _scene(p, vertices, colors, mesh_vertex_normals(vertices, faces), name=scene_name)
    cloud = o3d.io.read_point_cloud(p)
    if not len(cloud.points):
        raise DataError(f"{p}: Open3D read no points")
    return _scene(
        p,
        np.asarray(cloud.points, np.float32),
        np.clip(np.asarray(cloud.colors, np.float32), 0, 1) if cloud.has_colors() else None,
        np.asarray(cloud.normals, np.float32) if cloud.has_normals() else None,
        name=scene_name,
    )


_MESH_SUFFIXES = {".obj", ".off", ".glb", ".gltf", ".stl", ".fbx"}


def read_scannet_scene(
    scene_dir: PathLike, *, label_set: str = "scannet20", name: Optional[str] = None
) -> Scene:
    """Reads ``<scene>_vh_clean_2.ply`` (+ ``.labels.ply``) of a raw ScanNet scene.

    Args:
        scene_dir: the scene folder (``…/scans/scene0000_00``).
        label_set: ``"scannet20"`` (NYU40 → ScanNet20 benchmark indices, others 255) or
            ``"nyu40"`` (NYU40 id − 1, 0 → 255).
        name: scene name (default: the folder name).

    Returns:
        Points = mesh vertices (metres), colours in [0, 1], area-weighted vertex normals from
        the mesh faces, labels when the ``.labels.ply`` exists.
    """
    d = Path(scene_dir)
    scene_name = name or d.name
    mesh_path = d / f"{scene_name}_vh_clean_2.ply"
    if not mesh_path.is_file():
        found = sorted(d.glob("*_vh_clean_2.ply"))
        if len(found) != 1:
            raise DataError(f"{d}: no {scene_name}_vh_clean_2.ply")
        mesh_path = found[0]
    if label_set not in ("scannet20", "nyu40"):
        raise ConfigError(f"label_set must be 'scannet20' or 'nyu40', got {label_set!r}")
    ply = read_ply(mesh_path)
    normals = (
        mesh_vertex_normals(ply.vertices, ply.faces)
        if ply.faces is not None and len(ply.faces)
        else ply.normals
    )
    labels = None
    label_path = mesh_path.with_name(mesh_path.name[: -len(".ply")] + ".labels.ply")
    if label_path.is_file():
        lab = read_ply(label_path)
        if lab.labels is None:
            raise DataError(f"{label_path}: no 'label' vertex property")
        if lab.labels.shape[0] != ply.vertices.shape[0]:
            raise DataError(
                f"{label_path}: {lab.labels.shape[0]} labels for {ply.vertices.shape[0]} vertices"
            )
        mapper = nyu40_to_scannet20 if label_set == "scannet20" else nyu40_to_index
        labels = mapper(lab.labels)
    return _scene(mesh_path, ply.vertices, ply.colors, normals, labels, name=scene_name)


def read_scannet_label_map(path: PathLike) -> dict[str, tuple[int, int]]:
    """Reads ScanNet's ``scannetv2-labels.combined.tsv``: raw category → (ScanNet id, NYU40 id).

    The ScanNet id (column ``id``) is the space of ScanNet200's ``VALID_CLASS_IDS_200``.
    """
    import csv

    p = Path(path)
    try:
        with open(p, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
    except OSError as err:
        raise DataError(f"{p}: cannot read the label map: {err}") from None
    if not rows or not {"raw_category", "id", "nyu40id"} <= set(rows[0]):
        raise DataError(f"{p}: expected the columns raw_category, id, nyu40id")
    out = {}
    for row in rows:
        try:
            out[row["raw_category"]] = (int(row["id"]), int(row["nyu40id"] or 0))
        except ValueError:
            raise DataError(f"{p}: non-integer id in row {row['raw_category']!r}") from None
    return out


def read_scannet_aggregated_labels(
    scene_dir: PathLike,
    label_map: PathLike,
    *,
    label_set: str = "scannet200",
    name: Optional[str] = None,
) -> np.ndarray:
    """Per-vertex labels of ``<scene>_vh_clean_2.ply`` from ScanNet's instance annotations.

    Reads ``<scene>.aggregation.json`` (object ``segGroups`` with a raw ``label`` and their
    ``segments``) and ``<scene>_vh_clean_2.0.010000.segs.json`` (``segIndices`` per vertex), maps
    raw categories through ``label_map`` (``scannetv2-labels.combined.tsv``), then to
    ``label_set``: ``"scannet200"`` (ScanNet ids), ``"scannet20"`` or ``"nyu40"`` (NYU40 ids).
    Vertices in no annotated object, or of a category outside the set, get 255.

    Returns:
        (V,) int64 class indices.
    """
    import json

    from ggsd.data.labels import SCANNET200

    d = Path(scene_dir)
    scene_name = name or d.name
    if label_set not in ("scannet200", "scannet20", "nyu40"):
        raise ConfigError(f"label_set must be scannet200, scannet20 or nyu40, got {label_set!r}")
    mapping = read_scannet_label_map(label_map)
    paths = [
        d / f"{scene_name}.aggregation.json",
        d / f"{scene_name}_vh_clean_2.0.010000.segs.json",
    ]
    docs = []
    for path in paths:
        try:
            docs.append(json.loads(path.read_text()))
        except FileNotFoundError:
            raise DataError(f"{path}: no such file") from None
        except (OSError, json.JSONDecodeError) as err:
            raise DataError(f"{path}: not valid JSON: {err}") from None
    aggregation, segs = docs
    try:
        seg_indices = np.asarray(segs["segIndices"], np.int64)
        groups = [
            (g["label"], np.asarray(g["segments"], np.int64)) for g in aggregation["segGroups"]
        ]
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(f"{d}: malformed ScanNet annotation JSON: {err}") from None
    raw = np.zeros(seg_indices.shape[0], np.int64)  # 0 = unannotated in both id spaces
    column = 0 if label_set == "scannet200" else 1
    for label, segments in groups:
        ids = mapping.get(label)
        if ids is None:
            raise DataError(f"{paths[0]}: raw category {label!r} is not in {label_map}")
        raw[np.isin(seg_indices, segments)] = ids[column]
    if label_set == "scannet200":
        return SCANNET200.remap_dataset_ids(raw)
    return nyu40_to_scannet20(raw) if label_set == "scannet20" else nyu40_to_index(raw)


# --- RGB-D frames ----------------------------------------------------------------------------


def read_image(path: PathLike) -> np.ndarray:
    """Reads an image with Pillow: (H, W, 3) uint8 for colour, (H, W) uint16/uint8 for depth."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    try:
        with Image.open(p) as img:
            if img.mode in ("I;16", "I;16B", "I;16L", "I"):
                return np.asarray(img).astype(np.uint16)
            if img.mode == "L":
                return np.asarray(img)
            return np.asarray(img.convert("RGB"))
    except FileNotFoundError:
        raise DataError(f"{p}: no such file") from None
    except (UnidentifiedImageError, OSError, ValueError) as err:
        raise DataError(f"{p}: not a readable image: {err}") from None


def read_matrix(path: PathLike, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated text matrix (pose / intrinsics) of ``shape``, float64."""
    p = Path(path)
    try:
        m = np.loadtxt(p, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as err:
        raise DataError(f"{p}: not a numeric matrix: {err}") from None
    if m.shape != shape:
        raise DataError(f"{p}: expected a {shape[0]}×{shape[1]} matrix, got {m.shape}")
    return m


def _frame_key(stem: str) -> tuple[int, str]:
    return (int(stem), stem) if stem.isdigit() else (1 << 62, stem)


def iter_frames(
    scene_dir: PathLike,
    *,
    every: int = 20,
    load_color: bool = True,
    depth_scale: float = SCANNET_DEPTH_SCALE,
    intrinsics: Optional[Any] = None,
    intrinsics_size: tuple[int, int] = SCANNET_DEPTH_SIZE,
) -> Iterator[Frame]:
    """Yields every ``every``-th RGB-D frame of a ScanNet-style scene folder, in frame order.

    Frames whose pose is missing or not finite (ScanNet marks lost tracking with ``-inf``) are
    skipped; the count of every-k-th selection is over all colour frames, as OpenScene's.

    Args:
        scene_dir: the folder with ``color/``, ``depth/``, ``pose/`` (and ``intrinsic/``).
        every: keep frames 0, k, 2k, … (the paper uses 20 on ScanNet).
        load_color: read the JPEGs (False: ``color`` is None, faster for depth-only work).
        depth_scale: raw depth units per metre (1000 for ScanNet, 4000 for Matterport).
        intrinsics: 3×3 depth intrinsics at ``intrinsics_size``; default
            ``intrinsic/intrinsic_depth.txt`` if present, else ScanNet's defaults.
        intrinsics_size: (height, width) the intrinsics refer to (640 × 480 for ScanNet).

    Yields:
        :class:`Frame` with intrinsics rescaled to the depth image's actual size.
    """
    d = Path(scene_dir)
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ConfigError(f"every must be an int >= 1, got {every!r}")
    color_dir, depth_dir, pose_dir = d / "color", d / "depth", d / "pose"
    for sub in (depth_dir, pose_dir):
        if not sub.is_dir():
            raise DataError(f"{sub}: no such folder")
    if intrinsics is None:
        path = d / "intrinsic" / "intrinsic_depth.txt"
        base = read_matrix(path, (4, 4))[:3, :3] if path.is_file() else SCANNET_DEPTH_INTRINSICS
    else:
        base = np.asarray(intrinsics, np.float64)
        if base.shape != (3, 3):
            raise DataError(f"intrinsics must be 3×3, got {base.shape}")
    source = color_dir if color_dir.is_dir() else depth_dir
    stems = sorted((f.stem for f in source.iterdir() if f.suffix.lower() in _IMAGE_SUFFIXES),
                   key=_frame_key)  # fmt: skip
    for i, stem in enumerate(stems):
        if i % every:
            continue
        pose_path = pose_dir / f"{stem}.txt"
        if not pose_path.is_file():
            continue
        pose = read_matrix(pose_path, (4, 4))
        if not np.isfinite(pose).all():
            continue
        raw = read_image(depth_dir / f"{stem}.png")
        if raw.ndim != 2:
            raise DataError(f"{depth_dir / (stem + '.png')}: depth must be single-channel")
        depth = raw.astype(np.float32) / np.float32(depth_scale)
        color = None
        if load_color:
            matches = [color_dir / f"{stem}{s}" for s in (".jpg", ".png", ".jpeg")]
            color_path = next((m for m in matches if m.is_file()), matches[0])
            color = read_image(color_path)
            if color.ndim != 3:
                raise DataError(f"{color_path}: colour image must be RGB")
        k = scale_intrinsics(base, intrinsics_size, (depth.shape[0], depth.shape[1]))
        yield Frame(stem, color, depth, pose, k)


_IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}


__all__ = [
    "SCANNET_DEPTH_INTRINSICS",
    "SCANNET_DEPTH_SCALE",
    "SCANNET_DEPTH_SIZE",
    "Frame",
    "PlyContents",
    "iter_frames",
    "read_image",
    "read_matrix",
    "read_ply",
    "read_point_cloud",
    "read_scannet_aggregated_labels",
    "read_scannet_label_map",
    "read_scannet_scene",
    "scale_intrinsics",
]
