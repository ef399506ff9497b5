"""SYNTHETIC scene records and mesh tools shared by the room and street generators.

* :class:`SyntheticScene`: a generated mesh (per-face class, colour, instance) and points
  sampled on it (or a LiDAR's returns from it).
* :class:`MeshBuilder`: boxes and quads accumulated into one triangle mesh.
* :func:`sample_surface`, :func:`sample_visible_surface`: area-uniform surface samples, all of
  them or only those in line of sight of a scanner.
* :func:`finish_scene`: samples (or given points) → a :class:`SyntheticScene` with noisy colours.
* :func:`face_normals`, :func:`jitter_color`, :func:`look_at` (a camera pose).

All randomness comes from a ``np.random.Generator`` the caller seeds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ggsd import geom
from ggsd._validate import float_array, positive_int
from ggsd.data.scene import Scene
from ggsd.errors import ConfigError


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class SyntheticScene:
    """A SYNTHETIC scene: its mesh and points sampled on it.

    Attributes:
        name: ``"synthetic_indoor_<seed>"`` / ``"synthetic_outdoor_<seed>"``.
        mesh_vertices: (V, 3) float32 vertex positions, metres (z up, floor at z = 0).
        mesh_faces: (F, 3) int64 triangles, counter-clockwise seen from outside.
        face_dataset_ids: (F,) int64 NYU40 id (indoor) or index in
            :data:`ggsd.synthetic.streets.OUTDOOR_VOCABULARY` (outdoor) per face.
        face_labels: (F,) int64 class index per face in ``label_set`` (255 = not in it).
        face_colors: (F, 3) float32 RGB in [0, 1].
        face_instances: (F,) int64 object id per face (0 = room structure / ground).
        points: (N, 3) float32 surface samples (outdoor: LiDAR returns), metres.
        colors: (N, 3) float32 in [0, 1] (face colour + noise).
        normals: (N, 3) float32 unit face normals.
        labels: (N,) int64 class index in ``label_set`` (255 = ignore).
        instances: (N,) int64 object id per point.
        label_set: the label set name (``"scannet20"``, ``"nyu40"``, ``"nuscenes16"``).
    """

    name: str
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    face_dataset_ids: np.ndarray
    face_labels: np.ndarray
    face_colors: np.ndarray
    face_instances: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    instances: np.ndarray
    label_set: str

    def to_scene(self) -> Scene:
        """The points as a :class:`Scene` (no features, no superpoints)."""
        return Scene(self.points, self.colors, self.normals, self.labels, name=self.name)


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class LabelledCloud:
    """A labelled SYNTHETIC point cloud without a mesh (the superpoint fixtures).

    Attributes:
        points: (N, 3) float32 metres.
        colors: (N, 3) uint8 RGB (constant grey for a LiDAR sweep, which has no colour).
        normals: (N, 3) float32 unit (zero for a LiDAR sweep).
        labels: (N,) int64 class (room) or object (sweep: 0 = ground) id.
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    labels: np.ndarray


# Unit cube corners and 12 outward-facing (counter-clockwise) triangles.
_CUBE_V = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=np.float64,
)
_CUBE_F = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
    dtype=np.int64,
)  # fmt: skip


def _grid(
    origin: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle as a grid of quads of about ``spacing`` metres, two triangles each.

    Triangles run counter-clockwise seen from the side ``edge_u × edge_v`` points to.
    """
    if not spacing > 0:
        raise ConfigError(f"spacing must be > 0, got {spacing}")
    nu = max(1, round(np.linalg.norm(edge_u) / spacing))
    nv = max(1, round(np.linalg.norm(edge_v) / spacing))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = origin + a.reshape(-1, 1) * edge_u + b.reshape(-1, 1) * edge_v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    q0, q1 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    q2, q3 = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([q0, q1, q2], 1), np.stack([q0, q2, q3], 1)])
    return vertices, faces.astype(np.int64)


def _grid_box(lo: np.ndarray, hi: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The six sides of the box ``lo``–``hi`` as grids (:func:`_grid`), facing outwards."""
    dx, dy, dz = np.diag(hi - lo)
    sides = ((lo, dy, dx), (lo + dz, dx, dy), (lo, dx, dz), (lo + dy, dz, dx), (lo, dz, dy),
             (lo + dx, dy, dz))  # fmt: skip
    vertices, faces, offset = [], [], 0
    for origin, u, v in sides:
        grid_v, grid_f = _grid(origin, u, v, spacing)
        vertices.append(grid_v)
        faces.append(grid_f + offset)
        offset += len(grid_v)
    return np.concatenate(vertices), np.concatenate(faces)


class MeshBuilder:
    """Accumulates boxes and quads into one mesh with a class id, colour and instance per face."""

    def __init__(self) -> None:
        self.vertices: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.ids: list[np.ndarray] = []
        self.colors: list[np.ndarray] = []
        self.instances: list[np.ndarray] = []
        self.count = 0

    def add(
        self, vertices: np.ndarray, faces: np.ndarray, dataset_id: int, color: np.ndarray, inst: int
    ) -> None:
        """Appends vertices (V, 3) and faces (F, 3), all faces of class ``dataset_id``."""
        self.vertices.append(vertices)
        self.faces.append(faces + self.count)
        self.count += len(vertices)
        self.ids.append(np.full(len(faces), dataset_id, np.int64))
        self.colors.append(np.broadcast_to(np.asarray(color, np.float64), (len(faces), 3)))
        self.instances.append(np.full(len(faces), inst, np.int64))

    def box(
        self,
        lo: tuple[float, float, float],
        hi: tuple[float, float, float],
        dataset_id: int,
        color: np.ndarray,
        inst: int,
        yaw: float = 0.0,
        center: Optional[tuple[float, float]] = None,
        *,
        spacing: Optional[float] = None,
    ) -> None:
        """A box from ``lo`` to ``hi`` (metres), turned by ``yaw`` about ``center``.

        ``spacing``: split each side into a grid of quads of about this many metres (a mesh of
        a chosen triangle count, :func:`ggsd.synthetic.rooms.box_room_mesh`); ``None``: two
        triangles per side.
        """
        lo_a, hi_a = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if spacing is None:
            v, f = lo_a + _CUBE_V * (hi_a - lo_a), _CUBE_F
        else:
            v, f = _grid_box(lo_a, hi_a, spacing)
        if yaw and center is not None:
            c, s = np.cos(yaw), np.sin(yaw)
            xy = v[:, :2] - center
            v[:, :2] = np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], 1)
            v[:, :2] += center
        self.add(v, f, dataset_id, color, inst)

    def quad(self, corners: np.ndarray, dataset_id: int, color: np.ndarray, inst: int) -> None:
        """A planar quad (4, 3) whose corners run counter-clockwise seen from its front side."""
        self.add(np.asarray(corners, np.float64), np.array([[0, 1, 2], [0, 2, 3]]), dataset_id,
                 color, inst)  # fmt: skip

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The mesh.

        Returns:
            ``(vertices (V, 3) float32, faces (F, 3) int64, ids (F,) int64, colours (F, 3)
            float32, instances (F,) int64)``.
        """
        return (
            np.concatenate(self.vertices).astype(np.float32),
            np.concatenate(self.faces),
            np.concatenate(self.ids),
            np.concatenate(self.colors).astype(np.float32),
            np.concatenate(self.instances),
        )


def jitter_color(
    rng: np.random.Generator, base: tuple[float, float, float], amount: float
) -> np.ndarray:
    """(3,) float64 RGB: ``base`` plus N(0, ``amount``) per channel, clipped to [0.02, 0.98]."""
    return np.clip(np.asarray(base) + rng.normal(0.0, amount, 3), 0.02, 0.98)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, num_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform points on a triangle mesh.

    Returns:
        ``(points (N, 3) float64, face index (N,) int64, unit face normals (N, 3) float64)``.
    """
    v = vertices.astype(np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    face = rng.choice(len(faces), size=num_points, p=area / area.sum())
    r1, r2 = rng.random(num_points), rng.random(num_points)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    points = w[:, :1] * a[face] + w[:, 1:2] * b[face] + w[:, 2:] * c[face]
    normals = cross[face] / np.maximum(2.0 * area[face], 1e-12)[:, None]
    return points, face, normals


def sample_visible_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    num_points: int,
    eyes: np.ndarray,
    rng: np.random.Generator,
    *,
    tolerance: float = 0.01,
    max_rounds: int = 8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform points on the part of a mesh a scanner at ``eyes`` has in line of sight.

    A real scan (a ScanNet mesh, a LiDAR sweep) only contains surfaces its sensor saw: no
    cabinet bottom lying on the floor, no back of a picture against the wall, no wall behind a
    bookshelf. Candidates from :func:`sample_surface` are kept when the ray from at least one
    eye reaches them before any other surface (within ``tolerance`` metres); rounds of
    candidates are drawn until ``num_points`` are visible, and exactly that many are kept.

    Args:
        vertices: (V, 3) mesh vertices, metres.
        faces: (F, 3) triangle vertex indices.
        num_points: N, points to return.
        eyes: (E, 3) scanner positions, metres.
        rng: the random generator (seeded by the caller).
        tolerance: slack of the line-of-sight test, metres.
        max_rounds: candidate rounds before giving up.

    Returns:
        As :func:`sample_surface`, for N visible points.

    Raises:
        ConfigError: no eye, or fewer than ``num_points`` visible points after ``max_rounds``
            rounds (the eyes see almost nothing of the mesh).
        ShapeError, ValueError: ``eyes`` not (E, 3) finite floats; ``num_points`` < 1.
    """
    num_points = positive_int("num_points", num_points)
    eyes = float_array("eyes", eyes, (None, 3), np.float64)
    if len(eyes) == 0:
        raise ConfigError("eyes must hold at least one scanner position, got none")
    caster = geom.MeshRaycaster(vertices, faces)
    kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    total = 0
    for _ in range(max_rounds):
        points, face, normals = sample_surface(vertices, faces, 2 * num_points, rng)
        seen = np.zeros(len(points), bool)
        for eye in eyes:
            todo = np.flatnonzero(~seen)
            ray = points[todo] - eye
            length = np.linalg.norm(ray, axis=1)
            ok = length > tolerance
            todo, ray, length = todo[ok], ray[ok], length[ok]
            hits = caster.cast_rays(eye, ray / length[:, None])
            seen[todo[hits.distances >= length - tolerance]] = True
        kept.append((points[seen], face[seen], normals[seen]))
        total += int(seen.sum())
        if total >= num_points:
            break
    if total < num_points:
        raise ConfigError(
            f"only {total} of the requested {num_points} points are visible from the scanner"
        )
    points, face, normals = (np.concatenate(parts) for parts in zip(*kept))
    pick = np.sort(rng.choice(len(points), size=num_points, replace=False))
    return points[pick], face[pick], normals[pick]


def finish_scene(
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    ids: np.ndarray,
    face_labels: np.ndarray,
    face_colors: np.ndarray,
    face_inst: np.ndarray,
    num_points: int,
    rng: np.random.Generator,
    color_noise: float,
    label_set: str,
    points_faces: Optional[tuple[np.ndarray, np.ndarray, np.ndarray]] = None,
) -> SyntheticScene:
    """The scene of a built mesh (:meth:`MeshBuilder.build`) and its points.

    ``points_faces`` (points (N, 3), hit face (N,), normals (N, 3)) are the points; ``None``
    samples ``num_points`` with :func:`sample_surface`. Colours are the face colours with a
    per-point brightness factor and RGB noise of σ ``color_noise``, clipped to [0, 1].
    """
    points, face, normals = (
        sample_surface(vertices, faces, num_points, rng) if points_faces is None else points_faces
    )
    shade = 1.0 + rng.normal(0.0, 0.5 * color_noise, (len(points), 1))  # brightness variation
    colors = np.clip(face_colors[face] * shade + rng.normal(0, color_noise, (len(points), 3)), 0, 1)
    return SyntheticScene(
        name=name,
        mesh_vertices=vertices,
        mesh_faces=faces,
        face_dataset_ids=ids,
        face_labels=face_labels.astype(np.int64),
        face_colors=face_colors,
        face_instances=face_inst,
        points=points.astype(np.float32),
        colors=colors.astype(np.float32),
        normals=normals.astype(np.float32),
        labels=face_labels[face].astype(np.int64),
        instances=face_inst[face],
        label_set=label_set,
    )


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) float64 unit normals of the triangles ``faces`` (F, 3) of ``vertices`` (V, 3)."""
    v = vertices[faces].astype(np.float64)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-world pose at ``eye`` looking at ``target`` (x right, y down, z ahead)."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight up or down
        right = np.array([1.0, 0.0, 0.0])
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


__all__ = [
    "LabelledCloud",
    "MeshBuilder",
    "SyntheticScene",
    "face_normals",
    "finish_scene",
    "jitter_color",
    "look_at",
    "sample_surface",
    "sample_visible_surface",
]
