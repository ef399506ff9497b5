"""SYNTHETIC indoor rooms (clearly synthetic: no real scan is involved).

* :func:`generate_indoor_scene`: a seeded room — floor, four walls, ceiling, a door, windows,
  pictures, and furniture (tables, chairs, sofas, beds, cabinets, desks, bookshelves, toilets,
  sinks, counters) plus small tail objects (boxes, lamps, pillows) — as a triangle mesh of boxes
  with per-face NYU40 ids and colours, and points sampled on its surface (by default only where
  a hand-held scan through the room sees it). The demo's and the synthetic benchmark's rooms.
* :func:`furnished_room_cloud`: a room with a *fixed*, size-scaled layout and one distinct colour
  per class, as a labelled point cloud: the superpoint tests' and benchmark's fixture, where a
  purity threshold must not move with a random layout or shared palettes.
* :func:`box_room_mesh`, :func:`room_cameras`: a plain 6 × 5 × 3 m room with two boxes,
  tessellated to a chosen triangle count, and camera poses inside it (geometry and fusion
  benchmarks; sample it with :func:`ggsd.synthetic.mesh.sample_surface`).
* :func:`box_room_cloud`: that room, scaled to any size, as a point cloud of a chosen point count
  with one colour per surface (the network tests and the sparse-convolution benchmark).

Difficulty of :func:`generate_indoor_scene`: ``color_noise`` (per-point RGB noise σ), per-object
colour jitter around each class's base colour (classes share similar palettes: wood
tables/desks/cabinets/bookshelves, fabric sofas/beds/pillows), and ``clutter`` (how many tail
objects). All randomness comes from ``np.random.default_rng(seed)``.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np

from ggsd.data.labels import get_label_set
from ggsd.errors import ConfigError
from ggsd.synthetic.mesh import (
    LabelledCloud,
    MeshBuilder,
    SyntheticScene,
    finish_scene,
    jitter_color,
    sample_visible_surface,
)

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
    mb: MeshBuilder,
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
    col = jitter_color(rng, _INDOOR_COLORS[kind], 0.06)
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
        mb.box((x0, y0, 0), (x1, y1, 0.30), kind, jitter_color(rng, _WOOD, 0.05), inst)
        mb.box((x0 + 0.03, y0 + 0.03, 0.30), (x1 - 0.03, y1 - 0.03, 0.52), kind, col, inst)
        mb.box((x0, y1 - 0.06, 0), (x1, y1, 1.0), kind, jitter_color(rng, _WOOD, 0.05), inst)
        inst += 1
        for k in range(int(rng.integers(1, 3))):  # pillows (tail class) near the headboard
            px = x0 + 0.1 + k * (x1 - x0) / 2
            pcol = jitter_color(rng, _INDOOR_COLORS[PILLOW], 0.05)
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
        mb.box((x0, y0, 0), (x1, y1, 0.86), CABINET, jitter_color(rng, _WOOD, 0.05), inst)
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
    mb = MeshBuilder()
    # Room structure as single inward-facing quads: a scan only sees their inner side.
    rx, ry, hz = room[0], room[1], height
    floor_col = jitter_color(rng, _INDOOR_COLORS[FLOOR], 0.08)
    mb.quad(np.array([[0, 0, 0], [rx, 0, 0], [rx, ry, 0], [0, ry, 0]]), FLOOR, floor_col, 0)
    wall_col = jitter_color(rng, _INDOOR_COLORS[WALL], 0.04)
    for a, b in (((0, 0), (rx, 0)), ((rx, 0), (rx, ry)), ((rx, ry), (0, ry)), ((0, ry), (0, 0))):
        corners = np.array([[*a, 0], [*a, hz], [*b, hz], [*b, 0]], dtype=np.float64)
        mb.quad(corners, WALL, wall_col, 0)
    if ceiling:
        ceil_col = jitter_color(rng, _INDOOR_COLORS[CEILING], 0.02)
        mb.quad(
            np.array([[0, 0, hz], [0, ry, hz], [rx, ry, hz], [rx, 0, hz]]), CEILING, ceil_col, 0
        )
    inst = 1
    # Door on wall y = 0, windows and pictures on the other walls: thin boxes in front of them.
    dx = float(rng.uniform(0.3, room[0] - 1.3))
    mb.box(
        (dx, 0, 0),
        (dx + 0.9, 0.04, 2.05),
        DOOR,
        jitter_color(rng, _INDOOR_COLORS[DOOR], 0.06),
        inst,
    )
    inst += 1
    for _ in range(int(rng.integers(1, 3))):
        wx = float(rng.uniform(0.3, room[0] - 1.5))
        col = jitter_color(rng, _INDOOR_COLORS[WINDOW], 0.05)
        mb.box((wx, room[1] - 0.03, 0.9), (wx + 1.2, room[1], 2.1), WINDOW, col, inst)
        inst += 1
    for _ in range(int(rng.integers(1, 4))):
        py = float(rng.uniform(0.3, room[1] - 1.0))
        w, h = rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.6)
        z0 = float(rng.uniform(1.2, 1.6))
        col = jitter_color(rng, _INDOOR_COLORS[PICTURE], 0.15)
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
        col = jitter_color(rng, _INDOOR_COLORS[kind], 0.08)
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
    return finish_scene(
        f"synthetic_indoor_{seed}", vertices, faces, ids, table[ids], face_colors, face_inst,
        num_points, rng, color_noise, label_set, sampled,
    )  # fmt: skip


def _indoor_table(label_set: str) -> np.ndarray:
    ids = np.arange(41)
    return get_label_set(label_set).remap_dataset_ids(ids)


def scanner_eyes(
    room: tuple[float, float], rng: np.random.Generator, count: int = 24
) -> np.ndarray:
    """(count, 3) seeded positions of a hand-held scan through a room of ``room`` (x, y) metres.

    They lie over the central 60 % of the floor plan (where
    :func:`ggsd.synthetic.teacher.render_frames` puts its cameras), from knee to head
    height (0.5–1.8 m).
    """
    x = rng.uniform(0.2 * room[0], 0.8 * room[0], count)
    y = rng.uniform(0.2 * room[1], 0.8 * room[1], count)
    return np.stack([x, y, rng.uniform(0.5, 1.8, count)], axis=1)


# --- the superpoint fixture: a fixed layout --------------------------------------------------


def _box_faces(lo, hi, skip_bottom=True):
    """(origin, u, v, normal) of the faces of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    faces = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        for side, corner in ((-1, lo), (1, hi)):
            if skip_bottom and axis == 2 and side == -1:
                continue
            origin = lo.copy()
            origin[axis] = corner[axis]
            u = np.zeros(3)
            u[a] = size[a]
            v = np.zeros(3)
            v[b] = size[b]
            normal = np.zeros(3)
            normal[axis] = side
            faces.append((origin, u, v, normal))
    return faces


def _rectangle_areas(surfaces: Sequence[tuple[Any, ...]]) -> np.ndarray:
    """Area, m², of each ``(origin, u, v, …)`` rectangle."""
    return np.array([np.linalg.norm(np.cross(u, v)) for _, u, v, *_ in surfaces])


def _sample_rectangles(
    surfaces: Sequence[tuple[Any, ...]], num_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``num_points`` area-uniform points on ``(origin, u, v, normal, label, rgb)`` rectangles.

    Returns:
        ``(points, normals, labels, rgb)`` rows, rectangle by rectangle.
    """
    areas = _rectangle_areas(surfaces)
    draw = rng.multinomial(num_points, areas / areas.sum())
    chunks = []
    for (origin, u, v, normal, label, rgb), k in zip(surfaces, draw):
        ab = rng.random((k, 2))
        p = origin + ab[:, :1] * u + ab[:, 1:] * v
        chunks.append((p, np.repeat(normal[None], k, 0), np.full(k, label), np.tile(rgb, (k, 1))))
    points, normals, labels, rgb = (np.concatenate([c[i] for c in chunks]) for i in range(4))
    return points, normals, labels, rgb


def furnished_room_cloud(
    num_points: int = 200_000,
    *,
    size: tuple[float, float, float] = (6.0, 5.0, 2.8),
    seed: int = 0,
    color_noise: float = 8.0,
    position_noise: float = 0.002,
) -> LabelledCloud:
    """A room of ``size`` metres with furniture, ``num_points`` surface points (SYNTHETIC).

    Furniture boxes are placed at fixed fractions of the room size (so a smaller room is a
    scaled copy); a small box stands on the table; every class has its own colour. Hidden
    surfaces (the floor under furniture, faces inside another box) are not sampled.

    Args:
        num_points: N, points kept (fewer if fewer are visible).
        size: (x, y, z) room size, metres.
        seed: the generator's seed.
        color_noise: σ of the RGB noise, in uint8 units.
        position_noise: σ of the Gaussian position noise, metres.

    Returns:
        Colours uint8, face normals, NYU40 ids as labels.
    """
    if num_points < 1:
        raise ConfigError(f"num_points must be >= 1, got {num_points}")
    rng = np.random.default_rng(seed)
    w, d, h = size
    s = min(w / 6.0, d / 5.0)  # furniture scale

    def at(fx, fy, sx, sy, sz, z0=0.0):
        lo = np.array([fx * w, fy * d, z0])
        return lo, lo + np.array([sx * s, sy * s, sz * s])

    boxes = [  # (lo, hi, label, rgb)
        (*at(0.02, 0.05, 2.0, 1.6, 0.55), BED, (200, 60, 60)),
        (*at(0.55, 0.5, 1.4, 0.8, 0.75), TABLE, (150, 100, 50)),
        (*at(0.52, 0.3, 0.45, 0.45, 0.9), CHAIR, (40, 160, 60)),
        (*at(0.8, 0.02, 0.5, 1.8, 0.8), CABINET, (220, 200, 60)),
        (*at(0.05, 0.8, 2.0, 0.8, 0.7), SOFA, (60, 80, 200)),
        (*at(0.45, 0.88, 0.9, 0.35, 1.9), BOOKSHELF, (120, 60, 160)),
    ]
    table = boxes[1]
    lo_small = np.array([table[0][0] + 0.3 * s, table[0][1] + 0.2 * s, table[1][2]])
    boxes.append((lo_small, lo_small + np.array([0.3, 0.25, 0.2]) * s, BOX, (240, 130, 200)))

    x, y, z = np.eye(3)
    surfaces = [  # (origin, u, v, normal, label, rgb)
        (np.zeros(3), w * x, d * y, z, FLOOR, (170, 170, 160)),
        (np.zeros(3), w * x, h * z, y, WALL, (230, 225, 215)),
        (d * y, w * x, h * z, -y, WALL, (225, 230, 215)),
        (np.zeros(3), d * y, h * z, x, WALL, (215, 225, 230)),
        (w * x, d * y, h * z, -x, WALL, (230, 215, 225)),
    ]
    for lo, hi, label, rgb in boxes:
        for origin, u, v, normal in _box_faces(lo, hi):
            surfaces.append((origin, u, v, normal, label, rgb))

    points, normals, labels, rgb = _sample_rectangles(surfaces, int(num_points * 1.35), rng)
    rgb = rgb.astype(float)
    # Hidden: strictly inside (or on the bottom/contact face of) a box of another object.
    visible = np.ones(len(points), bool)
    for lo, hi, label, _ in boxes:
        inside = np.all((points > lo - 1e-9) & (points < hi - 1e-9), axis=1)
        inside |= np.all(points[:, :2] > lo[:2], axis=1) & np.all(points[:, :2] < hi[:2], axis=1)
        inside &= (points[:, 2] >= lo[2] - 1e-9) & (points[:, 2] < hi[2] - 1e-9)
        visible &= ~(inside & (labels != label))
    keep = np.flatnonzero(visible)
    keep = np.sort(rng.choice(keep, size=min(num_points, len(keep)), replace=False))
    points = points[keep] + rng.normal(0, position_noise, (len(keep), 3))
    colors = np.clip(rgb[keep] + rng.normal(0, color_noise, (len(keep), 3)), 0, 255)
    return LabelledCloud(
        points.astype(np.float32),
        colors.astype(np.uint8),
        normals[keep].astype(np.float32),
        labels[keep].astype(np.int64),
    )


# --- the benchmarks' plain box room ----------------------------------------------------------

#: (x, y, z) size of :func:`box_room_mesh`'s room, metres.
BOX_ROOM = (6.0, 5.0, 3.0)
#: Its furniture: (lower corner, upper corner) of boxes standing on the floor, metres.
BOX_ROOM_BOXES = (((1.0, 1.0, 0.0), (2.2, 1.8, 0.8)), ((3.8, 2.8, 0.0), (4.6, 4.2, 1.6)))


def box_room_mesh(num_triangles: int = 100_000) -> tuple[np.ndarray, np.ndarray]:
    """A SYNTHETIC :data:`BOX_ROOM` room with the :data:`BOX_ROOM_BOXES`, tessellated uniformly.

    Args:
        num_triangles: about how many triangles F to make (the walls, floor, ceiling and both
            boxes, all six sides of each, split into a grid of equal quads).

    Returns:
        ``(vertices (V, 3) float64 metres, faces (F, 3) int64)``.
    """
    if num_triangles < 1:
        raise ConfigError(f"num_triangles must be >= 1, got {num_triangles}")
    boxes = (((0.0, 0.0, 0.0), BOX_ROOM), *BOX_ROOM_BOXES)
    area = sum(2 * (x * y + y * z + z * x) for x, y, z in (np.subtract(hi, lo) for lo, hi in boxes))
    mb = MeshBuilder()
    grey = np.full(3, 0.5)
    for i, (lo, hi) in enumerate(boxes):
        mb.box(lo, hi, i, grey, i, spacing=float(np.sqrt(2 * area / num_triangles)))
    vertices, faces, *_ = mb.build()
    return vertices.astype(np.float64), faces


# uint8 RGB per surface of the box room's cloud: floor, the four walls, ceiling, the two boxes.
_RGB = tuple[int, int, int]
_BOX_ROOM_FLOOR: _RGB = (150, 130, 100)
_BOX_ROOM_WALLS: tuple[_RGB, ...] = (
    (225, 220, 210),
    (210, 225, 220),
    (220, 210, 225),
    (215, 215, 200),
)
_BOX_ROOM_CEILING: _RGB = (240, 240, 235)
_BOX_ROOM_BOX_COLORS: tuple[_RGB, ...] = ((60, 80, 200), (200, 90, 60))


def _box_room_surfaces(
    size: tuple[float, float, float], ceiling: bool
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, _RGB]]:
    """(origin, u, v, inward/outward normal, label, rgb) of every sampled rectangle."""
    w, d, h = (float(v) for v in size)
    if not min(w, d, h) > 0:
        raise ConfigError(f"size must be positive, got {size}")
    x, y, z = np.eye(3)
    walls = _BOX_ROOM_WALLS
    surfaces = [
        (np.zeros(3), w * x, d * y, z, FLOOR, _BOX_ROOM_FLOOR),
        (np.zeros(3), w * x, h * z, y, WALL, walls[0]),
        (d * y, w * x, h * z, -y, WALL, walls[1]),
        (np.zeros(3), d * y, h * z, x, WALL, walls[2]),
        (w * x, d * y, h * z, -x, WALL, walls[3]),
    ]
    if ceiling:
        surfaces.append((h * z, w * x, d * y, -z, CEILING, _BOX_ROOM_CEILING))
    scale = np.array([w, d, h]) / np.array(BOX_ROOM)
    for (lo, hi), rgb in zip(BOX_ROOM_BOXES, _BOX_ROOM_BOX_COLORS):
        for origin, u, v, normal in _box_faces(np.multiply(lo, scale), np.multiply(hi, scale)):
            surfaces.append((origin, u, v, normal, BOX, rgb))
    return surfaces


def box_room_area(size: tuple[float, float, float] = BOX_ROOM, *, ceiling: bool = False) -> float:
    """Surface area, m², that :func:`box_room_cloud` samples for a room of ``size`` metres."""
    return float(_rectangle_areas(_box_room_surfaces(size, ceiling)).sum())


def box_room_cloud(
    num_points: int,
    *,
    size: tuple[float, float, float] = BOX_ROOM,
    seed: int = 0,
    ceiling: bool = False,
    color_noise: float = 5.0,
) -> LabelledCloud:
    """The box room as a point cloud: ``num_points`` area-uniform surface points (SYNTHETIC).

    Floor, four walls (and the ceiling with ``ceiling``) of a ``size`` room and the
    :data:`BOX_ROOM_BOXES` scaled with it (top and sides; the floor under them is sampled too),
    one colour per surface. The network tests' and benchmark's room: a plain surface cloud of a
    chosen size and point count (:func:`box_room_area` gives its area, for a chosen density).

    Args:
        num_points: N, exactly this many points.
        size: (x, y, z) room size, metres.
        seed: the generator's seed.
        ceiling: also sample the ceiling.
        color_noise: σ of the RGB noise, in uint8 units.

    Returns:
        Colours uint8, face normals (walls face inwards, boxes outwards), NYU40 ids as labels
        (floor, wall, ceiling, box).
    """
    if num_points < 1:
        raise ConfigError(f"num_points must be >= 1, got {num_points}")
    rng = np.random.default_rng(seed)
    points, normals, labels, rgb = _sample_rectangles(
        _box_room_surfaces(size, ceiling), num_points, rng
    )
    colors = rgb + rng.normal(0.0, color_noise, (num_points, 3))
    return LabelledCloud(
        points.astype(np.float32),
        np.clip(np.rint(colors), 0, 255).astype(np.uint8),
        normals.astype(np.float32),
        labels.astype(np.int64),
    )


def room_cameras(n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` (4, 4) float64 camera-to-world poses in :func:`box_room_mesh`'s room (SYNTHETIC).

    Cameras stand 1.2–1.8 m high, at least 0.3 m from the boxes' footprints, looking roughly
    horizontally (pitch −0.5…0.1 rad); x right, y down, z ahead.
    """
    rng = np.random.default_rng(seed)
    poses: list[np.ndarray] = []
    while len(poses) < n:
        position = rng.uniform([0.6, 0.6, 1.2], [BOX_ROOM[0] - 0.6, BOX_ROOM[1] - 0.6, 1.8])
        if any(
            np.all(position[:2] > np.array(lo[:2]) - 0.3)
            and np.all(position[:2] < np.array(hi[:2]) + 0.3)
            for lo, hi in BOX_ROOM_BOXES
        ):
            continue
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.5, 0.1)
        forward = np.array(
            [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)]
        )
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, down, forward], axis=1)
        pose[:3, 3] = position
        poses.append(pose)
    return poses


__all__ = [
    "BOX_ROOM",
    "BOX_ROOM_BOXES",
    "box_room_area",
    "box_room_cloud",
    "box_room_mesh",
    "furnished_room_cloud",
    "generate_indoor_scene",
    "room_cameras",
    "scanner_eyes",
]
