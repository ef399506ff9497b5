"""SYNTHETIC procedurally generated scenes (clearly synthetic: no real scan is involved).

* :func:`generate_indoor_scene`: a seeded room — floor, four walls, ceiling, a door, windows,
  pictures, and furniture (tables, chairs, sofas, beds, cabinets, desks, bookshelves, toilets,
  sinks, counters) plus small tail objects (boxes, lamps, pillows) — as a triangle mesh of boxes
  with per-face NYU40 ids and colours, and points sampled on its surface.

The outdoor street with its ray-cast LiDAR sweep (nuScenes style) is in
:mod:`ggsd.data.synthetic_lidar`; it builds its mesh with the helpers here.

Difficulty of the scene itself: ``color_noise`` (per-point RGB noise σ), per-object colour jitter
around each class's base colour (classes share similar palettes: wood tables/desks/cabinets/
bookshelves, fabric sofas/beds/pillows), and ``clutter`` (how many tail objects). All randomness
comes from ``np.random.default_rng(seed)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ggsd import geom
from ggsd._validate import float_array, positive_int
from ggsd.data.labels import IGNORE_INDEX, get_label_set
from ggsd.data.scene import Scene
from ggsd.errors import ConfigError

# NYU40 ids of the indoor classes used here.
WALL, FLOOR, CABINET, BED, CHAIR, SOFA, TABLE, DOOR, WINDOW, BOOKSHELF = (
    1,
    2,
    3,
    4,
    5,
    6,
    7,
    8,
    9,
    10,
)
PICTURE, COUNTER, DESK, PILLOW, CEILING, BOX, TOILET, SINK, LAMP = (
    11,
    12,
    14,
    18,
    22,
    29,
    33,
    34,
    35,
)

# Base RGB per class (in [0, 1]); similar materials on purpose.
_WOOD = (0.55, 0.38, 0.22)
_INDOOR_COLORS = {
    WALL: (0.85, 0.83, 0.78), FLOOR: (0.50, 0.42, 0.35), CEILING: (0.93, 0.93, 0.92),
    CABINET: _WOOD, TABLE: (0.60, 0.42, 0.25), DESK: (0.58, 0.40, 0.26),
    BOOKSHELF: (0.50, 0.34, 0.20),
    DOOR: (0.62, 0.45, 0.30), WINDOW: (0.70, 0.80, 0.90), PICTURE: (0.45, 0.30, 0.35),
    CHAIR: (0.30, 0.30, 0.35), SOFA: (0.40, 0.45, 0.55), BED: (0.75, 0.72, 0.70),
    PILLOW: (0.80, 0.78, 0.74), TOILET: (0.95, 0.95, 0.95), SINK: (0.90, 0.90, 0.92),
    COUNTER: (0.70, 0.68, 0.65), BOX: (0.65, 0.50, 0.32), LAMP: (0.90, 0.85, 0.60),
}  # fmt: skip


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class SyntheticScene:
    """A SYNTHETIC scene: its mesh and points sampled on it.

    Attributes:
        name: ``"synthetic_indoor_<seed>"`` / ``"synthetic_outdoor_<seed>"``.
        mesh_vertices: (V, 3) float32 vertex positions, metres (z up, floor at z = 0).
        mesh_faces: (F, 3) int64 triangles, counter-clockwise seen from outside.
        face_dataset_ids: (F,) int64 NYU40 id (indoor) or index in
            :data:`ggsd.data.synthetic_lidar.OUTDOOR_VOCABULARY` (outdoor) per face.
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


# --- mesh building ---------------------------------------------------------------------------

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


class _MeshBuilder:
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
    ) -> None:
        lo_a, hi_a = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        v = lo_a + _CUBE_V * (hi_a - lo_a)
        if yaw and center is not None:
            c, s = np.cos(yaw), np.sin(yaw)
            xy = v[:, :2] - center
            v[:, :2] = np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], 1)
            v[:, :2] += center
        self.add(v, _CUBE_F, dataset_id, color, inst)

    def quad(self, corners: np.ndarray, dataset_id: int, color: np.ndarray, inst: int) -> None:
        """A planar quad (4, 3) whose corners run counter-clockwise seen from its front side."""
        self.add(np.asarray(corners, np.float64), np.array([[0, 1, 2], [0, 2, 3]]), dataset_id,
                 color, inst)  # fmt: skip

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.concatenate(self.vertices).astype(np.float32),
            np.concatenate(self.faces),
            np.concatenate(self.ids),
            np.concatenate(self.colors).astype(np.float32),
            np.concatenate(self.instances),
        )


def _jitter(
    rng: np.random.Generator, base: tuple[float, float, float], amount: float
) -> np.ndarray:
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


# --- indoor ----------------------------------------------------------------------------------


def _place(
    rng: np.random.Generator,
    occupied: list[tuple[float, float, float, float]],
    size: tuple[float, float],
    room: tuple[float, float],
    against_wall: bool,
    tries: int = 40,
) -> Optional[tuple[float, float, float, float, int]]:
    """A free axis-aligned footprint (x0, y0, x1, y1) and the wall side it faces (0..3)."""
    w, d = size
    for _ in range(tries):
        side = int(rng.integers(4))
        fw, fd = (w, d) if side in (0, 2) else (d, w)
        if against_wall:
            if side == 0:  # against y = 0
                x0, y0 = rng.uniform(0.1, room[0] - fw - 0.1), 0.02
            elif side == 2:  # against y = max
                x0, y0 = rng.uniform(0.1, room[0] - fw - 0.1), room[1] - fd - 0.02
            elif side == 1:  # against x = max
                x0, y0 = room[0] - fw - 0.02, rng.uniform(0.1, room[1] - fd - 0.1)
            else:
                x0, y0 = 0.02, rng.uniform(0.1, room[1] - fd - 0.1)
        else:
            if room[0] - fw - 0.6 <= 0.6 or room[1] - fd - 0.6 <= 0.6:
                return None
            x0, y0 = rng.uniform(0.6, room[0] - fw - 0.6), rng.uniform(0.6, room[1] - fd - 0.6)
        rect = (x0, y0, x0 + fw, y0 + fd)
        if rect[2] > room[0] or rect[3] > room[1] or rect[0] < 0 or rect[1] < 0:
            continue
        if all(rect[2] + 0.1 < o[0] or o[2] + 0.1 < rect[0] or rect[3] + 0.1 < o[1]
               or o[3] + 0.1 < rect[1] for o in occupied):  # fmt: skip
            occupied.append(rect)
            return (*rect, side)
    return None


def _furniture(
    mb: _MeshBuilder,
    kind: int,
    rect: tuple[float, float, float, float],
    rng: np.random.Generator,
    inst: int,
    clutter: list[tuple[float, float, float, float, float]],
) -> int:
    """Adds one piece of furniture of NYU40 class ``kind`` in footprint ``rect``.

    Returns the next free instance id; ``clutter`` collects tops where small objects may stand.
    """
    x0, y0, x1, y1 = rect
    col = _jitter(rng, _INDOOR_COLORS[kind], 0.06)
    if kind in (TABLE, DESK):
        h = rng.uniform(0.70, 0.78)
        mb.box((x0, y0, h - 0.04), (x1, y1, h), kind, col, inst)
        leg = 0.05
        for lx, ly in ((x0, y0), (x1 - leg, y0), (x0, y1 - leg), (x1 - leg, y1 - leg)):
            mb.box((lx, ly, 0), (lx + leg, ly + leg, h - 0.04), kind, col * 0.8, inst)
        if kind == DESK:  # a drawer block under one side
            mb.box((x1 - 0.4, y0, 0), (x1 - 0.05, y1, h - 0.04), kind, col * 0.9, inst)
        clutter.append((x0, y0, x1, y1, h))
    elif kind == CHAIR:
        h = rng.uniform(0.42, 0.48)
        mb.box((x0, y0, h - 0.05), (x1, y1, h), kind, col, inst)
        leg = 0.04
        for lx, ly in ((x0, y0), (x1 - leg, y0), (x0, y1 - leg), (x1 - leg, y1 - leg)):
            mb.box((lx, ly, 0), (lx + leg, ly + leg, h - 0.05), kind, col * 0.7, inst)
        if rng.random() < 0.5:
            mb.box((x0, y1 - 0.05, h), (x1, y1, h + 0.45), kind, col, inst)
        else:
            mb.box((x1 - 0.05, y0, h), (x1, y1, h + 0.45), kind, col, inst)
    elif kind == SOFA:
        mb.box((x0, y0, 0), (x1, y1, 0.42), kind, col, inst)
        mb.box((x0, y1 - 0.2, 0.42), (x1, y1, 0.85), kind, col * 0.95, inst)
        mb.box((x0, y0, 0.42), (x0 + 0.18, y1 - 0.2, 0.62), kind, col, inst)
        mb.box((x1 - 0.18, y0, 0.42), (x1, y1 - 0.2, 0.62), kind, col, inst)
    elif kind == BED:
        mb.box((x0, y0, 0), (x1, y1, 0.30), kind, _jitter(rng, _WOOD, 0.05), inst)
        mb.box((x0 + 0.03, y0 + 0.03, 0.30), (x1 - 0.03, y1 - 0.03, 0.52), kind, col, inst)
        mb.box((x0, y1 - 0.06, 0), (x1, y1, 1.0), kind, _jitter(rng, _WOOD, 0.05), inst)
        inst += 1
        for k in range(int(rng.integers(1, 3))):  # pillows (tail class) near the headboard
            px = x0 + 0.1 + k * (x1 - x0) / 2
            pcol = _jitter(rng, _INDOOR_COLORS[PILLOW], 0.05)
            mb.box((px, y1 - 0.5, 0.52), (px + 0.55, y1 - 0.1, 0.64), PILLOW, pcol, inst)
            inst += 1
        return inst
    elif kind in (CABINET, BOOKSHELF):
        h = rng.uniform(0.8, 1.1) if kind == CABINET else rng.uniform(1.6, 2.1)
        mb.box((x0, y0, 0), (x1, y1, h), kind, col, inst)
        if kind == BOOKSHELF:  # shelf boards sticking out a little in front
            for z in np.arange(0.35, h - 0.1, 0.38):
                mb.box((x0 - 0.01, y0 - 0.02, z), (x1 + 0.01, y0 + 0.02, z + 0.03), kind, col * 0.8,
                       inst)  # fmt: skip
        else:
            clutter.append((x0, y0, x1, y1, h))
    elif kind == COUNTER:
        mb.box((x0, y0, 0), (x1, y1, 0.86), CABINET, _jitter(rng, _WOOD, 0.05), inst)
        mb.box((x0 - 0.02, y0 - 0.02, 0.86), (x1 + 0.02, y1 + 0.02, 0.90), COUNTER, col, inst + 1)
        inst += 1
        clutter.append((x0, y0, x1, y1, 0.90))
    elif kind == TOILET:
        mb.box((x0 + 0.05, y0, 0), (x1 - 0.05, y1 - 0.2, 0.40), kind, col, inst)
        mb.box((x0, y1 - 0.2, 0), (x1, y1, 0.80), kind, col, inst)
    elif kind == SINK:
        mb.box((x0, y0, 0.78), (x1, y1, 0.86), kind, col, inst)
        mb.box((x0 + 0.15, y0 + 0.15, 0), (x1 - 0.15, y1 - 0.15, 0.78), kind, col * 0.9, inst)
    return inst + 1


_FURNITURE = (
    # class, (width, depth) range, against a wall
    (TABLE, ((0.9, 1.6), (0.7, 1.0)), False),
    (CHAIR, ((0.42, 0.5), (0.42, 0.5)), False),
    (CHAIR, ((0.42, 0.5), (0.42, 0.5)), False),
    (SOFA, ((1.6, 2.2), (0.8, 0.95)), True),
    (BED, ((1.4, 1.8), (1.9, 2.1)), True),
    (CABINET, ((0.6, 1.2), (0.45, 0.6)), True),
    (DESK, ((1.1, 1.5), (0.6, 0.75)), True),
    (BOOKSHELF, ((0.8, 1.2), (0.3, 0.4)), True),
    (COUNTER, ((1.2, 2.0), (0.6, 0.65)), True),
    (TOILET, ((0.4, 0.45), (0.65, 0.7)), True),
    (SINK, ((0.5, 0.6), (0.45, 0.5)), True),
)


def generate_indoor_scene(
    seed: int,
    num_points: int = 200_000,
    *,
    label_set: str = "scannet20",
    color_noise: float = 0.03,
    clutter: int = 4,
    ceiling: bool = True,
    scanned: bool = True,
) -> SyntheticScene:
    """A SYNTHETIC room, deterministic in ``seed``.

    Args:
        seed: the generator's seed.
        num_points: surface samples N.
        label_set: label space of ``labels`` / ``face_labels``: ``"scannet20"`` (NYU40 → the 20
            benchmark classes; ceiling, pillows, boxes, lamps → 255) or ``"nyu40"`` (id − 1).
        color_noise: σ of per-point RGB noise.
        clutter: maximum number of small tail objects (boxes, lamps) on tables and cabinets.
        ceiling: include the ceiling (NYU40 class, ignored in ScanNet20).
        scanned: keep only surfaces in line of sight of a hand-held scan through the room
            (:func:`scanner_eyes`, :func:`sample_visible_surface`), as a real scan; ``False``
            samples every face, hidden ones included (the bottom of a cabinet on the floor).

    Returns:
        The mesh and its surface points; room of 3.5–7.5 m × 3.5–7.5 m × 2.5–3.0 m, z up.
    """
    if label_set not in ("scannet20", "nyu40"):
        raise ConfigError(f"label_set must be 'scannet20' or 'nyu40', got {label_set!r}")
    if num_points < 1:
        raise ConfigError(f"num_points must be >= 1, got {num_points}")
    rng = np.random.default_rng(seed)
    room = (float(rng.uniform(3.5, 7.5)), float(rng.uniform(3.5, 7.5)))
    height = float(rng.uniform(2.5, 3.0))
    mb = _MeshBuilder()
    # Room structure as single inward-facing quads: a scan only sees their inner side.
    rx, ry, hz = room[0], room[1], height
    floor_col = _jitter(rng, _INDOOR_COLORS[FLOOR], 0.08)
    mb.quad(np.array([[0, 0, 0], [rx, 0, 0], [rx, ry, 0], [0, ry, 0]]), FLOOR, floor_col, 0)
    wall_col = _jitter(rng, _INDOOR_COLORS[WALL], 0.04)
    for a, b in (((0, 0), (rx, 0)), ((rx, 0), (rx, ry)), ((rx, ry), (0, ry)), ((0, ry), (0, 0))):
        corners = np.array([[*a, 0], [*a, hz], [*b, hz], [*b, 0]], dtype=np.float64)
        mb.quad(corners, WALL, wall_col, 0)
    if ceiling:
        ceil_col = _jitter(rng, _INDOOR_COLORS[CEILING], 0.02)
        mb.quad(
            np.array([[0, 0, hz], [0, ry, hz], [rx, ry, hz], [rx, 0, hz]]), CEILING, ceil_col, 0
        )
    inst = 1
    # Door on wall y = 0, windows and pictures on the other walls: thin boxes in front of them.
    dx = float(rng.uniform(0.3, room[0] - 1.3))
    mb.box((dx, 0, 0), (dx + 0.9, 0.04, 2.05), DOOR, _jitter(rng, _INDOOR_COLORS[DOOR], 0.06), inst)
    inst += 1
    for _ in range(int(rng.integers(1, 3))):
        wx = float(rng.uniform(0.3, room[0] - 1.5))
        col = _jitter(rng, _INDOOR_COLORS[WINDOW], 0.05)
        mb.box((wx, room[1] - 0.03, 0.9), (wx + 1.2, room[1], 2.1), WINDOW, col, inst)
        inst += 1
    for _ in range(int(rng.integers(1, 4))):
        py = float(rng.uniform(0.3, room[1] - 1.0))
        w, h = rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.6)
        z0 = float(rng.uniform(1.2, 1.6))
        col = _jitter(rng, _INDOOR_COLORS[PICTURE], 0.15)
        side_x = 0.0 if rng.random() < 0.5 else room[0] - 0.02
        mb.box((side_x, py, z0), (side_x + 0.02, py + w, z0 + h), PICTURE, col, inst)
        inst += 1
    occupied: list[tuple[float, float, float, float]] = [(dx, 0.0, dx + 0.9, 0.9)]  # door swing
    tops: list[tuple[float, float, float, float, float]] = []
    order = rng.permutation(len(_FURNITURE))
    for i in order:
        kind, (wr, dr), wall = _FURNITURE[i]
        if rng.random() < 0.2:  # not every room has everything
            continue
        size = (float(rng.uniform(*wr)), float(rng.uniform(*dr)))
        placed = _place(rng, occupied, size, room, wall)
        if placed is None:
            continue
        inst = _furniture(mb, kind, placed[:4], rng, inst, tops)
    for _ in range(min(clutter, 2 * len(tops))):
        if not tops:
            break
        x0, y0, x1, y1, h = tops[int(rng.integers(len(tops)))]
        kind = BOX if rng.random() < 0.6 else LAMP
        sx = float(rng.uniform(0.15, 0.35))
        if x1 - x0 < sx + 0.05 or y1 - y0 < sx + 0.05:
            continue
        cx, cy = rng.uniform(x0, x1 - sx), rng.uniform(y0, y1 - sx)
        col = _jitter(rng, _INDOOR_COLORS[kind], 0.08)
        if kind == BOX:
            mb.box((cx, cy, h), (cx + sx, cy + sx * 0.8, h + rng.uniform(0.1, 0.3)), BOX, col, inst)
        else:
            mb.box((cx + sx / 2 - 0.02, cy + sx / 2 - 0.02, h), (cx + sx / 2 + 0.02,
                   cy + sx / 2 + 0.02, h + 0.35), LAMP, col * 0.6, inst)  # fmt: skip
            mb.box((cx, cy, h + 0.35), (cx + sx, cy + sx, h + 0.55), LAMP, col, inst)
        inst += 1
    vertices, faces, ids, face_colors, face_inst = mb.build()
    table = _indoor_table(label_set)
    sampled = None
    if scanned:
        eyes = scanner_eyes(room, np.random.default_rng([seed, 11]))
        sampled = sample_visible_surface(vertices, faces, num_points, eyes, rng)
    return _finish(
        f"synthetic_indoor_{seed}", vertices, faces, ids, table[ids], face_colors, face_inst,
        num_points, rng, color_noise, label_set, sampled,
    )  # fmt: skip


def _indoor_table(label_set: str) -> np.ndarray:
    ids = np.arange(41)
    return get_label_set(label_set).remap_dataset_ids(ids)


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


def scanner_eyes(
    room: tuple[float, float], rng: np.random.Generator, count: int = 24
) -> np.ndarray:
    """(count, 3) seeded positions of a hand-held scan through a room of ``room`` (x, y) metres.

    They lie over the central 60 % of the floor plan (where
    :func:`ggsd.data.synthetic_teacher.render_frames` puts its cameras), from knee to head
    height (0.5–1.8 m).
    """
    x = rng.uniform(0.2 * room[0], 0.8 * room[0], count)
    y = rng.uniform(0.2 * room[1], 0.8 * room[1], count)
    return np.stack([x, y, rng.uniform(0.5, 1.8, count)], axis=1)


def _finish(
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


__all__ = [
    "IGNORE_INDEX",
    "SyntheticScene",
    "generate_indoor_scene",
    "sample_surface",
]
